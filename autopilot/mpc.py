"""Condensed linear MPC of eq. (5)-(9): an exact active-set fast path with a KKT check, and PIQP's
dense interior-point solver as the fallback.

Prediction model (eq. 5): dx(k+1) = A dx(k) + B du(k), dx = x - x0(rho), du = u - u0(rho).
Cost (eq. 6): 1/2 sum_{m=1..N} e(k+m)' Q e(k+m) + 1/2 sum_{m=0..N-1} du(k+m)' R du(k+m) with
e = dx_ref - dx (the m = 0 term of eq. 6 does not depend on the decision and is dropped).
Condensed (eq. 7-9): with the stacked predictions dX = Psi dx(k) + Phi U,

    min_U 1/2 U' (R_hat + Phi' Q_hat Phi) U + (Psi dx(k) - dX_ref)' Q_hat Phi U
    s.t.  du_lb <= du(k+m) <= du_ub,  m = 0..N-1      (box constraints G = I, eq. 6, 14)

Only the rows of the prediction whose Q weight is non-zero enter the cost, so Phi and Psi are
built for those rows alone (Q is diagonal): the paper's Table 4 weights six of eighteen states.
Rows of A^m are advanced by the recursion R_m = R_{m-1} A (rows only). The block-Toeplitz Phi has
the N blocks G_d = (A^(d-1) B)[S, :]; the condensing kernel (``_condense_kernel``) sums H, F and the
reference map block by block from them with shared partial sums, without forming Phi (the reference
implementation gathers Phi with a precomputed index and multiplies it out).

Shapes: A (n, n), B (n, m), dx (n,), dx_ref (n,), du_lb/du_ub (m,), solution U (N, m).

Implementation. A solve is one numba kernel (``_qp_kernel``: explicit signature, cached on disk,
called once at import so that no compile or signature matching lands in a control step): the
gradient c = F dx - Gsum dx_ref[S] (the reference is constant over the horizon, so the N column
blocks of the reference map are summed once per ``set_model``), the bounds, the finite and
feasibility checks, and the whole primal-dual active-set iteration. The Cholesky factor of
H[free, free] is kept per free set in a fixed pool of CHOL_CACHE_SIZE slots (FIFO, cleared by
``set_model``); a new one comes from LAPACK potrf through numba's np.linalg.cholesky (the routine
scipy's dpotrf calls: the same factor, bit for bit), the triangular solves and H U are written as
sweeps over contiguous rows. Python keeps the counters, the MpcSolution and the PIQP fallback.

``CondensedMpc(config, compiled=False)`` runs the previous numpy/scipy formulation of the same
algorithm (scipy dpotrf/dpotrs, a dict of factors), kept as the reference that the tests compare the
kernel with. Both accept an active-set plan only when its KKT conditions hold, so with H positive
definite both return the QP's unique optimum and differ by floating-point rounding only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import piqp
from numba import njit, types
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dpotrs as _dpotrs

from evtol.frames import N_DESIGN_STATES, N_INPUTS

#: Cholesky factors kept per condensed H (one per distinct set of free variables; ~115 kB each).
CHOL_CACHE_SIZE = 32
#: Upper bound on the compiled path's factor pool (slots are n x n float64; long horizons get fewer).
CHOL_POOL_MAX_BYTES = 64 * 2**20

@dataclass(frozen=True)
class MpcConfig:
    """MPC tunables (Table 4 defaults). q_diag (18,) on Table 3 states, r_diag (6,) on inputs."""

    q_diag: tuple[float, ...] = (1.0, 1.0, 1000.0**2, 20000.0**2, 20000.0**2, 1000.0**2) + (0.0,) * 12
    r_diag: tuple[float, ...] = (0.1**2,) * 6
    horizon: int = 20
    control_horizon: int = 4
    dt_s: float = 1e-3
    adaptive: bool = True
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    max_iter: int = 60
    #: "piqp": every QP goes to PIQP. "active_set": a primal-dual active-set iteration warm-started
    #: from the previous plan's active bounds, accepted only when its KKT conditions hold exactly
    #: (then it is the QP's unique optimum, H being positive definite); otherwise PIQP solves it.
    solver: str = "active_set"
    active_set_max_iter: int = 6

    def __post_init__(self) -> None:
        q = np.asarray(self.q_diag, dtype=float)
        r = np.asarray(self.r_diag, dtype=float)
        if q.shape != (N_DESIGN_STATES,) or not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ValueError(f"MpcConfig.q_diag must be 18 finite values >= 0, got {self.q_diag!r}")
        if not np.any(q > 0):
            raise ValueError("MpcConfig.q_diag must weight at least one state")
        if r.shape != (N_INPUTS,) or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"MpcConfig.r_diag must be 6 finite values > 0, got {self.r_diag!r}")
        if not (isinstance(self.horizon, int) and 1 <= self.horizon <= 2000):
            raise ValueError(f"MpcConfig.horizon must be an integer 1..2000, got {self.horizon!r}")
        if not (isinstance(self.control_horizon, int) and 1 <= self.control_horizon <= self.horizon):
            raise ValueError(
                f"MpcConfig.control_horizon must be 1..horizon ({self.horizon}), got {self.control_horizon!r}"
            )
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"MpcConfig.dt_s must be > 0, got {self.dt_s!r}")
        if self.solver not in ("piqp", "active_set"):
            raise ValueError(f"MpcConfig.solver must be 'piqp' or 'active_set', got {self.solver!r}")


@dataclass
class MpcStats:
    """Counters of the solver (mutable, owned by the MPC)."""

    solves: int = 0
    failures: int = 0
    piqp_solves: int = 0
    active_set_solves: int = 0
    iterations_total: int = 0
    last_status: str = "none"
    statuses: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class MpcSolution:
    """A solve result: du plan (N, m), whether it is usable, PIQP's status and iterations."""

    du: np.ndarray
    ok: bool
    status: str
    iterations: int



_new_object = object.__new__
_object_setattr = object.__setattr__


def _mpc_solution(du: np.ndarray, ok: bool, status: str, iterations: int) -> MpcSolution:
    """MpcSolution(...) without the frozen dataclass __init__ (its object.__setattr__ per field): the same
    instance, its __dict__ set in one call (MpcSolution has no __post_init__)."""
    sol = _new_object(MpcSolution)
    _object_setattr(sol, "__dict__", {"du": du, "ok": ok, "status": status, "iterations": iterations})
    return sol


# ---- compiled kernels ---------------------------------------------------------------------------
# The hot loops are written over 1-D row views (H[j], M[j, a:b]) indexed by range variables, which
# LLVM vectorizes; H is symmetric, so its rows are its columns, and the kernels take the row-major view
# (CondensedMpc._H.T of the column-major H that PIQP gets: the same memory, no copy).

# Return codes of _qp_kernel.
QP_ACTIVE_SET_OK = 0  # the active-set plan satisfies the KKT conditions: U holds it (clipped onto the box)
QP_NON_FINITE = 1  # c, xl or xu has a non-finite entry
QP_INFEASIBLE = 2  # some xl > xu
QP_NEEDS_PIQP = 3  # active set off, or not settled / not KKT: c, xl, xu are filled for PIQP

_ANY_F64_VECTOR = types.Array(types.float64, 1, "A", readonly=True, aligned=False)
_F64_VECTOR = types.float64[::1]
_F64_CMATRIX = types.float64[:, ::1]
_BOOL_VECTOR = types.boolean[::1]
_POOL = types.float64[:, :, ::1]
_POOL_MASKS = types.boolean[:, ::1]
_I64_VECTOR = types.int64[::1]

_ACTIVE_SET_SIG = types.boolean(_F64_CMATRIX, _F64_VECTOR, _F64_VECTOR, _F64_VECTOR, types.int64, types.int64,
                                types.int64, _BOOL_VECTOR, _BOOL_VECTOR, _POOL, _POOL_MASKS, _I64_VECTOR, _F64_VECTOR)
_QP_SIG = types.int64(_F64_CMATRIX, _F64_CMATRIX, _I64_VECTOR, _ANY_F64_VECTOR, _ANY_F64_VECTOR, _ANY_F64_VECTOR,
                      _ANY_F64_VECTOR, _BOOL_VECTOR, _BOOL_VECTOR, _POOL, _POOL_MASKS, _F64_CMATRIX, _F64_VECTOR)
# Layout of the QP kernel's integer vector: horizon N, control horizon Nc, active set on (1/0), its
# iteration limit, the model's state count n, the weighted-row count ns, the factor pool's state
# [valid slots, insertions], then the ns weighted rows S.
_I_N, _I_NC, _I_USE_AS, _I_MAX_ITER, _I_NX, _I_NS, _I_POOL, _I_ROWS = 0, 1, 2, 3, 4, 5, 6, 8
# Rows of the QP kernel's work matrix (3, N m): c, xl, xu.
_W_C, _W_XL, _W_XU = 0, 1, 2
_CONDENSE_SIG = types.void(_F64_CMATRIX, _F64_CMATRIX, _I64_VECTOR, _F64_VECTOR, _F64_VECTOR, types.int64,
                           _F64_CMATRIX, _F64_CMATRIX, _F64_CMATRIX)


@njit(cache=True)
def _pool_lookup(free, pool_masks, pool_state):
    """Slot holding the factor of H[free, free], or -1. pool_state = [valid slots, insertions]."""
    n = free.shape[0]
    for s in range(pool_state[0]):
        mask = pool_masks[s]
        hit = True
        for i in range(n):
            if mask[i] != free[i]:
                hit = False
                break
        if hit:
            return s
    return -1


@njit(cache=True)
def _pool_factor(H, free, fidx, nf, pool, pool_masks, pool_state):
    """Factor H[free, free] = L L' into a new pool slot (FIFO eviction); the slot, or -1 if not PD.

    The slot stores L mirrored into a full matrix, M[i, j] = M[j, i] = L[i, j] (j <= i): row j of M
    past the diagonal is column j of L (forward sweep), row i before it is row i of L (backward sweep).
    """
    Hff = np.empty((nf, nf))
    for a in range(nf):
        hr = H[fidx[a]]
        fr = Hff[a]
        for b in range(nf):
            fr[b] = hr[fidx[b]]
    try:
        L = np.linalg.cholesky(Hff)  # LAPACK potrf, as scipy's dpotrf
    except Exception:  # not positive definite (potrf info > 0)
        return -1
    S = pool.shape[0]
    s = pool_state[1] % S
    pool_state[1] += 1
    if pool_state[0] < S:
        pool_state[0] += 1
    M = pool[s]
    for i in range(nf):
        mr = M[i]
        lr = L[i]
        for j in range(i + 1):
            mr[j] = lr[j]
            M[j, i] = lr[j]
    mask = pool_masks[s]
    for i in range(free.shape[0]):
        mask[i] = free[i]
    return s


@njit(_ACTIVE_SET_SIG, cache=True)
def _active_set_kernel(H, c, xl, xu, m, Nc, max_iter, guess_lower, guess_upper, pool, pool_masks, pool_state, U):
    """Primal-dual active-set iteration for min 1/2 U'HU + c'U, xl <= U <= xu (H (n, n) symmetric PD).

    Starts from the guessed active bounds; each iteration fixes the active variables at their bounds,
    solves for the free ones with the pooled Cholesky factor, and moves a free variable that left its
    box to the bound, and an active one whose multiplier has the wrong sign back to the free set
    (tolerance 1e-9 (1 + |.|)). Returns True with U = the KKT point clipped onto the box, and the next
    warm start (active bounds shifted by Nc moves of m inputs) written into guess_lower/upper, when the
    sets repeat within max_iter iterations and U is finite; False otherwise (guesses untouched).
    """
    n = c.shape[0]
    lower = guess_lower.copy()
    upper = guess_upper.copy()
    new_lower = np.empty(n, dtype=np.bool_)
    new_upper = np.empty(n, dtype=np.bool_)
    free = np.empty(n, dtype=np.bool_)
    fidx = np.empty(n, dtype=np.int64)
    ptol = np.empty(n)
    gtol = np.empty(n)
    t = np.empty(n)
    b = np.empty(n)
    g = np.empty(n)
    for i in range(n):
        ptol[i] = 1e-9 * (1.0 + abs(xu[i] - xl[i]))
        gtol[i] = 1e-9 * (1.0 + abs(c[i]))
    for _ in range(max_iter):
        nf = 0
        for i in range(n):
            if lower[i]:
                U[i] = xl[i]
                free[i] = False
            elif upper[i]:
                U[i] = xu[i]
                free[i] = False
            else:
                U[i] = 0.0
                free[i] = True
                fidx[nf] = i
                nf += 1
        if nf > 0:
            # rhs = -c[free] - H[free, fixed] U[fixed], from t = H[:, fixed] U[fixed] (rows = columns).
            if nf < n:
                for i in range(n):
                    t[i] = 0.0
                for j in range(n):
                    if not free[j]:
                        uj = U[j]
                        hr = H[j]
                        for i in range(n):
                            t[i] += hr[i] * uj
                for k in range(nf):
                    b[k] = -c[fidx[k]] - t[fidx[k]]
            else:
                for k in range(nf):
                    b[k] = -c[fidx[k]]
            s = _pool_lookup(free, pool_masks, pool_state)
            if s < 0:
                s = _pool_factor(H, free, fidx, nf, pool, pool_masks, pool_state)
                if s < 0:
                    return False
            M = pool[s]
            for j in range(nf):  # L y = rhs: column j of L is M[j, j+1:]
                yj = b[j] / M[j, j]
                b[j] = yj
                mr = M[j, j + 1:nf]
                bt = b[j + 1:nf]
                for i in range(nf - j - 1):
                    bt[i] -= mr[i] * yj
            for i in range(nf - 1, -1, -1):  # L' x = y: column i of L' is row i of L, M[i, :i]
                xi = b[i] / M[i, i]
                b[i] = xi
                mr = M[i, :i]
                bh = b[:i]
                for j in range(i):
                    bh[j] -= mr[j] * xi
            for k in range(nf):
                U[fidx[k]] = b[k]
        # g = H U + c, needed only where a bound is active (the multipliers): on the free variables it is
        # zero by construction and the test below does not read it. Each entry is a row dot product
        # with four partial sums (independent chains).
        for i in range(n):
            if free[i]:
                continue
            hr = H[i]
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            k = 0
            while k + 4 <= n:
                s0 += hr[k] * U[k]
                s1 += hr[k + 1] * U[k + 1]
                s2 += hr[k + 2] * U[k + 2]
                s3 += hr[k + 3] * U[k + 3]
                k += 4
            while k < n:
                s0 += hr[k] * U[k]
                k += 1
            g[i] = ((s0 + s1) + (s2 + s3)) + c[i]
        same = True
        for i in range(n):
            nl = (free[i] and U[i] < xl[i] - ptol[i]) or (lower[i] and g[i] > -gtol[i])
            nu = ((free[i] and U[i] > xu[i] + ptol[i]) or (upper[i] and g[i] < gtol[i])) and not nl
            new_lower[i] = nl
            new_upper[i] = nu
            if nl != lower[i] or nu != upper[i]:
                same = False
        if same:
            for i in range(n):
                if not math.isfinite(U[i]):
                    return False
            # Next warm start: the active bounds of U (tolerance ptol), shifted by Nc moves; the
            # last move's pattern repeats into the tail (CondensedMpc._remember_active).
            shift = Nc * m
            for i in range(n):
                lo = U[i] <= xl[i] + ptol[i]
                new_lower[i] = lo
                new_upper[i] = (U[i] >= xu[i] - ptol[i]) and not lo
            for i in range(n - shift):
                guess_lower[i] = new_lower[i + shift]
                guess_upper[i] = new_upper[i + shift]
            for k in range(Nc):
                for j in range(m):
                    guess_lower[n - shift + k * m + j] = new_lower[n - m + j]
                    guess_upper[n - shift + k * m + j] = new_upper[n - m + j]
            for i in range(n):  # np.clip(U, xl, xu)
                v = U[i]
                if not v >= xl[i]:
                    v = xl[i]
                if not v <= xu[i]:
                    v = xu[i]
                U[i] = v
            return True
        lower, new_lower = new_lower, lower
        upper, new_upper = new_upper, upper
    return False


@njit(_QP_SIG, cache=True)
def _qp_kernel(H, maps, ints, dx, dx_ref, du_lb, du_ub, guess_lower, guess_upper, pool, pool_masks, work, U):
    """One QP of eq. (7)-(9): gradient c = F dx - Gsum dx_ref[S] (N m,) from maps = [F'; Gsum'] (n + ns, N m),
    bounds xl, xu (N m,) tiled from du_lb, du_ub (m,), the checks, then (if the active set is on)
    ``_active_set_kernel``. ints: the _I_* layout. Returns a QP_* code; work = [c; xl; xu] is filled
    whenever the checks pass (PIQP's data when the code is QP_NEEDS_PIQP)."""
    c = work[_W_C]
    xl = work[_W_XL]
    xu = work[_W_XU]
    n = c.shape[0]
    m = du_lb.shape[0]
    N = ints[_I_N]
    nx = ints[_I_NX]
    ns = ints[_I_NS]
    Ft = maps[:nx]
    Gsum_t = maps[nx:nx + ns]
    rows = ints[_I_ROWS:_I_ROWS + ns]
    r = np.zeros(n)
    for i in range(n):
        c[i] = 0.0
    for j in range(nx):  # F dx and Gsum dx_ref[S] as sweeps over their columns
        dj = dx[j]
        fr = Ft[j]
        for i in range(n):
            c[i] += fr[i] * dj
    for k in range(ns):
        rk = dx_ref[rows[k]]
        gr = Gsum_t[k]
        for i in range(n):
            r[i] += gr[i] * rk
    for i in range(n):
        c[i] -= r[i]
    for blk in range(N):
        for j in range(m):
            xl[blk * m + j] = du_lb[j]
            xu[blk * m + j] = du_ub[j]
    for i in range(n):
        if not (math.isfinite(c[i]) and math.isfinite(xl[i]) and math.isfinite(xu[i])):
            return QP_NON_FINITE
    for i in range(n):
        if xl[i] > xu[i]:
            return QP_INFEASIBLE
    if ints[_I_USE_AS] != 0 and _active_set_kernel(H, c, xl, xu, m, ints[_I_NC], ints[_I_MAX_ITER], guess_lower,
                                                   guess_upper, pool, pool_masks, ints[_I_POOL:_I_POOL + 2], U):
        return QP_ACTIVE_SET_OK
    return QP_NEEDS_PIQP


@njit(_CONDENSE_SIG, cache=True)
def _condense_kernel(A, B, rows, q_rows, r_hat, N, H, Ft, Gsum_t):
    """Eq. (7)-(9) condensed from the block-Toeplitz structure of Phi, without forming Phi.

    A (n, n), B (n, m); rows (ns,) the weighted states S, q_rows (ns,) their Q weights, r_hat (N m,) the
    stacked R diagonal. With G_d = (A^(d-1) B)[S] (ns, m) and Psi_r = (A^(r+1))[S] (ns, n), Phi's block
    (r, c) is G_(r-c+1) for c <= r, so (block rows and columns c, c2 = c + a, a >= 0):

        H_(c, c2)  = sum_{t=0}^{N-1-c2} G_(t+a+1)' W G_(t+1)       (+ R on the diagonal)
        F_c        = sum_{r=c}^{N-1} G_(r-c+1)' W Psi_r             (gradient = F dx - Gsum dx_ref[S])
        Gsum_c     = sum_{t=0}^{N-1-c} G_(t+1)' W                   (the N column blocks of Phi' W summed)

    The partial sums over t are shared by every block with the same offset a, so H costs N (N + 1) / 2
    products of (m, ns) by (ns, m) instead of the dense (N m)^3. Writes H (N m, N m) (row-major, exactly
    symmetric), Ft = F' (n, N m) and Gsum_t = Gsum' (ns, N m).
    """
    n = A.shape[0]
    m = B.shape[1]
    ns = rows.shape[0]
    Gb = np.zeros((N + 1, ns, m))  # Gb[d] = (A^(d-1) B)[S]
    GW = np.zeros((N + 1, m, ns))  # GW[d] = Gb[d]' W
    Ps = np.empty((ns, N * n))  # Ps[s, r n + k] = Psi_r[s, k]: the run Psi_0..Psi_(N-1) of row s, contiguous
    Rw = np.zeros((ns, n))  # rows S of A^d
    for s in range(ns):
        Rw[s, rows[s]] = 1.0
    for d in range(N):
        nxt = np.zeros((ns, n))
        for s in range(ns):
            rr = Rw[s]
            gr = Gb[d + 1, s]
            nr = nxt[s]
            for k in range(n):
                rk = rr[k]
                br = B[k]
                for j in range(m):
                    gr[j] += rk * br[j]
                ar = A[k]
                for j in range(n):
                    nr[j] += rk * ar[j]
            for j in range(m):
                GW[d + 1, j, s] = gr[j] * q_rows[s]
            pr = Ps[s, d * n:(d + 1) * n]
            for j in range(n):
                pr[j] = nr[j]
        Rw = nxt
    # H: upper triangle from the shared partial sums, then mirrored. acc[j, a m + i] = T_a[i, j] for every
    # offset a at once: adding term t is, per (s, j), one sweep over the stacked GW_(t+1)..GW_N of row s.
    GWt = np.empty((ns, (N + 1) * m))  # GWt[s, d m + i] = GW[d, i, s]
    for d in range(N + 1):
        for i in range(m):
            for s in range(ns):
                GWt[s, d * m + i] = GW[d, i, s]
    acc = np.zeros((m, N * m))
    for t in range(N):
        run = (N - t) * m  # offsets a = 0..N-1-t
        for s in range(ns):
            src = GWt[s, (t + 1) * m:(t + 1) * m + run]
            for j in range(m):
                w = Gb[t + 1, s, j]
                ar = acc[j, :run]
                for idx in range(run):
                    ar[idx] += w * src[idx]
        c2 = N - 1 - t
        for a in range(N - t):
            c1 = c2 - a
            for i in range(m):
                hr = H[c1 * m + i]
                for j in range(i if a == 0 else 0, m):
                    hr[c2 * m + j] = acc[j, a * m + i]
    nv = N * m
    for i in range(nv):
        hr = H[i]
        for j in range(i):
            hr[j] = H[j, i]
        hr[i] += r_hat[i]
    # Gsum: cumulative sums of GW.
    gacc = np.zeros((m, ns))
    for t in range(N):
        c = N - 1 - t
        for i in range(m):
            for s in range(ns):
                gacc[i, s] += GW[t + 1, i, s]
                Gsum_t[s, c * m + i] = gacc[i, s]
    # F: block c sums GW[d] Psi_(c+d-1) over d = 1..N-c; for one d every block takes the same GW[d] times
    # the run Psi_(d-1)..Psi_(N-1), so each term is one contiguous sweep.
    Fb = np.zeros((m, N * n))  # Fb[i, c n + k] = F[c m + i, k]
    for d in range(1, N + 1):
        run = (N - d + 1) * n
        off = (d - 1) * n
        for i in range(m):
            fr = Fb[i]
            for s in range(ns):
                w = GW[d, i, s]
                pr = Ps[s, off:off + run]
                for idx in range(run):
                    fr[idx] += w * pr[idx]
    for c in range(N):
        for i in range(m):
            fr = Fb[i, c * n:(c + 1) * n]
            for k in range(n):
                Ft[k, c * m + i] = fr[k]


class CondensedMpc:
    """Condensed QP builder and solver (active set with a KKT check, PIQP dense as the fallback).

    Call ``set_model(A, B)`` whenever the prediction model changes (~50 us for the paper's sizes),
    then ``solve(dx, dx_ref, du_lb, du_ub)``. ``compiled=False`` selects the reference
    numpy/scipy implementation of the solve (same algorithm, same answers up to rounding).
    """

    def __init__(self, config: MpcConfig, *, compiled: bool = True) -> None:
        self.config = config
        self.compiled = bool(compiled)
        self.stats = MpcStats()
        N, m = config.horizon, N_INPUTS
        q = np.asarray(config.q_diag, dtype=float)
        self._rows = np.flatnonzero(q > 0)
        self._q_rows = q[self._rows]
        ns = self._rows.size
        self._w = np.tile(self._q_rows, N)  # (N ns,)
        self._r_hat = np.tile(np.asarray(config.r_diag, dtype=float), N)  # (N m,)
        i = np.arange(N)[:, None]
        j = np.arange(N)[None, :]
        self._toeplitz = np.where(j <= i, i - j + 1, 0)  # block (i, j) -> G[i - j + 1] or zeros
        self._ns = ns
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.eps_abs = config.eps_abs
        s.eps_rel = config.eps_rel
        s.max_iter = config.max_iter
        s.verbose = False
        self._is_setup = False
        self._H: np.ndarray | None = None
        self._F: np.ndarray | None = None
        self._Gref: np.ndarray | None = None
        self._h_changed = True
        self._nvar = n = N * m
        # Warm start of the active-set iteration: the previous plan's active bounds, shifted by Nc moves.
        self._guess_lower = np.zeros(n, dtype=bool)
        self._guess_upper = np.zeros(n, dtype=bool)
        # Reference path: Cholesky factors of H[free, free] keyed by the free mask (bytes), for the current
        # H only: in steady flight the active set repeats, so most solves skip the factorization.
        self._chol_cache: dict[bytes, np.ndarray] = {}
        # Compiled path: the same cache as a pool of slots (allocated untouched; a slot's pages are
        # written only when it is used), its masks and [valid slots, insertions]; plus the kernel's
        # column-major copies of F and of the summed reference map, and scratch for PIQP's data.
        slots = max(1, min(CHOL_CACHE_SIZE, CHOL_POOL_MAX_BYTES // (8 * n * n)))
        self._pool = np.empty((slots, n, n))
        self._pool_masks = np.zeros((slots, n), dtype=bool)
        ints = np.zeros(_I_ROWS + ns, dtype=np.int64)
        ints[[_I_N, _I_NC, _I_USE_AS, _I_MAX_ITER, _I_NS]] = (N, config.control_horizon,
                                                              int(config.solver == "active_set"),
                                                              config.active_set_max_iter, ns)
        ints[_I_ROWS:] = self._rows
        self._ints = ints
        self._rows_i64 = ints[_I_ROWS:]
        self._maps: np.ndarray | None = None  # [F'; Gsum'] (n + ns, N m), from set_model
        self._work = np.empty((3, n))

    @property
    def n_variables(self) -> int:
        return self._nvar

    def set_model(self, A: np.ndarray, B: np.ndarray) -> None:
        """Condense the prediction model A (n, n), B (n, m) into H, F and the reference map."""
        if not self.compiled:
            self._set_model_reference(A, B)
            return
        A = np.ascontiguousarray(A, dtype=float)
        B = np.ascontiguousarray(B, dtype=float)
        n = A.shape[0]
        if A.shape != (n, n) or B.shape != (n, N_INPUTS) or n < 2 or self._rows[-1] >= n:
            raise ValueError(f"set_model: A must be (n, n) and B (n, {N_INPUTS}) with n > {self._rows[-1]}, got "
                             f"{A.shape}, {B.shape}")
        N = self.config.horizon
        nv = self._nvar
        H = np.empty((nv, nv))
        maps = np.empty((n + self._ns, nv))
        _condense_kernel(A, B, self._rows_i64, self._q_rows, self._r_hat, N, H, maps[:n], maps[n:])
        self._set_hessian(H.T)  # exactly symmetric: the transpose is the same matrix, column-major
        self._maps = maps
        self._ints[_I_NX] = n
        self._F = None
        self._Gref = None

    def _set_model_reference(self, A: np.ndarray, B: np.ndarray) -> None:
        """``set_model`` in numpy: Phi formed and multiplied out (the reference of the structured kernel)."""
        N = self.config.horizon
        n, m = B.shape
        ns = self._ns
        G = np.zeros((N + 1, ns, m))
        Psi = np.empty((N, ns, n))
        Rw = np.eye(n)[self._rows]  # rows S of A^0
        for d in range(N):
            G[d + 1] = Rw @ B  # (A^d B)[S]
            Rw = Rw @ A
            Psi[d] = Rw  # (A^(d+1))[S]
        Phi = G[self._toeplitz].transpose(0, 2, 1, 3).reshape(N * ns, N * m)
        Psi = Psi.reshape(N * ns, n)
        WPhi = self._w[:, None] * Phi
        H = Phi.T @ WPhi
        H[np.diag_indices_from(H)] += self._r_hat
        self._set_hessian(0.5 * (H + H.T))
        self._F = WPhi.T @ Psi  # (N m, n): gradient = F dx - Gref ref_rows
        self._Gref = WPhi.T  # (N m, N ns)
        # The kernel's form of the same maps (dx_ref is held over the horizon, so Gref ref_rows =
        # Gsum dx_ref[S]), stored transposed so that the kernel sweeps their columns contiguously.
        self._maps = np.ascontiguousarray(np.vstack([self._F.T, self._Gref.reshape(N * m, N, ns).sum(axis=1).T]))
        self._ints[_I_NX] = n

    def _set_hessian(self, H: np.ndarray) -> None:
        """Install H (N m, N m) (symmetric positive definite) and forget every factor of the previous one."""
        self._H = np.asfortranarray(H, dtype=float)
        self._h_changed = True
        self._chol_cache = {}
        self._ints[_I_POOL:_I_POOL + 2] = 0

    def gradient(self, dx: np.ndarray, dx_ref: np.ndarray) -> np.ndarray:
        """Linear cost term c (N m,) for deviation dx (n,) and constant reference dx_ref (n,)."""
        if self._F is None and self._maps is not None:  # condensed by the kernel: F and Gsum only
            nx = int(self._ints[_I_NX])
            ref = np.asarray(dx_ref, dtype=float)[self._rows]
            return self._maps[:nx].T @ np.asarray(dx, dtype=float) - self._maps[nx:].T @ ref
        assert self._F is not None and self._Gref is not None, "set_model first"
        ref_rows = np.tile(np.asarray(dx_ref, dtype=float)[self._rows], self.config.horizon)
        return self._F @ dx - self._Gref @ ref_rows

    @property
    def hessian(self) -> np.ndarray:
        assert self._H is not None, "set_model first"
        return self._H

    def solve(self, dx: np.ndarray, dx_ref: np.ndarray, du_lb: np.ndarray, du_ub: np.ndarray) -> MpcSolution:
        """Solve the box-constrained QP. du_lb, du_ub (m,) hold for every step of the horizon."""
        if not self.compiled:
            return self._solve_reference(dx, dx_ref, du_lb, du_ub)
        assert self._maps is not None and self._H is not None, "set_model first"
        nx, m = int(self._ints[_I_NX]), N_INPUTS
        dx = np.asarray(dx, dtype=float)
        dx_ref = np.asarray(dx_ref, dtype=float)
        du_lb = np.asarray(du_lb, dtype=float)
        du_ub = np.asarray(du_ub, dtype=float)
        if dx.shape != (nx,) or dx_ref.shape != (nx,) or du_lb.shape != (m,) or du_ub.shape != (m,):
            raise ValueError(f"solve: dx, dx_ref must have shape ({nx},) and du_lb, du_ub ({m},); got "
                             f"{dx.shape}, {dx_ref.shape}, {du_lb.shape}, {du_ub.shape}")
        return self._solve_compiled(dx, dx_ref, du_lb, du_ub)

    def _solve_compiled(self, dx: np.ndarray, dx_ref: np.ndarray, du_lb: np.ndarray,
                        du_ub: np.ndarray) -> MpcSolution:
        """``solve`` for float64 vectors of the right shapes (checked by ``solve``; the controller's are)."""
        self.stats.solves += 1
        U = np.empty(self._nvar)
        code = _qp_kernel(self._H.T, self._maps, self._ints, dx, dx_ref, du_lb, du_ub, self._guess_lower,
                          self._guess_upper, self._pool, self._pool_masks, self._work, U)
        if code == QP_ACTIVE_SET_OK:
            stats = self.stats
            stats.active_set_solves += 1
            stats.last_status = "ACTIVE_SET_KKT"
            return _mpc_solution(U.reshape(self.config.horizon, N_INPUTS), True, "ACTIVE_SET_KKT", 0)
        if code == QP_NON_FINITE:
            return self._fail("non-finite problem data")
        if code == QP_INFEASIBLE:
            return self._fail("infeasible bounds")
        w = self._work
        return self._solve_piqp(w[_W_C].copy(), w[_W_XL].copy(), w[_W_XU].copy())

    def _solve_reference(self, dx: np.ndarray, dx_ref: np.ndarray, du_lb: np.ndarray,
                         du_ub: np.ndarray) -> MpcSolution:
        """``solve`` in numpy/scipy (the reference implementation of the kernel path)."""
        N, m = self.config.horizon, N_INPUTS
        c = self.gradient(dx, dx_ref)
        xl = np.tile(np.asarray(du_lb, dtype=float), N)
        xu = np.tile(np.asarray(du_ub, dtype=float), N)
        self.stats.solves += 1
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(xl)) and np.all(np.isfinite(xu))):
            return self._fail("non-finite problem data")
        if np.any(xl > xu):
            return self._fail("infeasible bounds")
        if self.config.solver == "active_set":
            du = self._active_set_reference(c, xl, xu)
            if du is not None:
                self.stats.active_set_solves += 1
                self.stats.last_status = "ACTIVE_SET_KKT"
                return MpcSolution(du=du.reshape(N, m), ok=True, status="ACTIVE_SET_KKT", iterations=0)
        return self._solve_piqp(c, xl, xu)

    def _solve_piqp(self, c: np.ndarray, xl: np.ndarray, xu: np.ndarray) -> MpcSolution:
        N, m = self.config.horizon, N_INPUTS
        self.stats.piqp_solves += 1
        if not self._is_setup:
            self._solver.setup(self._H, c, None, None, None, None, None, xl, xu)
            self._is_setup = True
        elif self._h_changed:
            self._solver.update(P=self._H, c=c, x_l=xl, x_u=xu)
        else:
            self._solver.update(c=c, x_l=xl, x_u=xu)
        self._h_changed = False
        status = self._solver.solve()
        name = str(status).rsplit(".", 1)[-1]
        res = self._solver.result
        iters = int(res.info.iter)
        self.stats.iterations_total += iters
        self.stats.last_status = name
        self.stats.statuses[name] = self.stats.statuses.get(name, 0) + 1
        du = np.array(res.x, dtype=float).reshape(N, m)
        if name != "PIQP_SOLVED" or not np.all(np.isfinite(du)):
            return self._fail(name, iters)
        # Interior-point solutions sit within eps of the bounds: clip onto the box exactly.
        du = np.clip(du, xl.reshape(N, m), xu.reshape(N, m))
        self._remember_active(du.ravel(), xl, xu)
        return MpcSolution(du=du, ok=True, status=name, iterations=iters)

    def _remember_active(self, U: np.ndarray, xl: np.ndarray, xu: np.ndarray) -> None:
        """Store the active bounds of a solution, shifted by Nc moves, as the next warm start."""
        tol = 1e-9 * (1.0 + np.abs(xu - xl))
        lower = U <= xl + tol
        upper = (U >= xu - tol) & ~lower
        m = N_INPUTS
        shift = self.config.control_horizon * m
        self._guess_lower = np.concatenate([lower[shift:], np.tile(lower[-m:], self.config.control_horizon)])
        self._guess_upper = np.concatenate([upper[shift:], np.tile(upper[-m:], self.config.control_horizon)])

    def _active_set(self, c: np.ndarray, xl: np.ndarray, xu: np.ndarray) -> np.ndarray | None:
        """Active-set solve of min 1/2 U'HU + c'U, xl <= U <= xu for given c, xl, xu (N m,): the optimum
        (N m,) when its KKT conditions hold, else None. The kernel, or the reference if not compiled."""
        if not self.compiled:
            return self._active_set_reference(c, xl, xu)
        assert self._H is not None, "set_model first"
        U = np.empty(self._nvar)
        ok = _active_set_kernel(self._H.T, np.ascontiguousarray(c, dtype=float), np.ascontiguousarray(xl, dtype=float),
                                np.ascontiguousarray(xu, dtype=float), N_INPUTS, self.config.control_horizon,
                                self.config.active_set_max_iter, self._guess_lower, self._guess_upper, self._pool,
                                self._pool_masks, self._ints[_I_POOL:_I_POOL + 2], U)
        return U if ok else None

    def _active_set_reference(self, c: np.ndarray, xl: np.ndarray, xu: np.ndarray) -> np.ndarray | None:
        """Primal-dual active-set iteration for min 1/2 U'HU + c'U, xl <= U <= xu (numpy/scipy reference).

        Returns U only when the KKT conditions hold (U feasible, multipliers of the active bounds of
        the right sign): with H positive definite that U is the unique optimum. None otherwise.
        """
        H = self._H
        n = c.size
        lower = getattr(self, "_guess_lower", np.zeros(n, dtype=bool)).copy()
        upper = getattr(self, "_guess_upper", np.zeros(n, dtype=bool)).copy()
        span = np.abs(xu - xl)
        ptol = 1e-9 * (1.0 + span)
        gtol = 1e-9 * (1.0 + np.abs(c))
        for _ in range(self.config.active_set_max_iter):
            free = ~(lower | upper)
            U = np.where(lower, xl, np.where(upper, xu, 0.0))
            if np.any(free):
                fixed = ~free
                rhs = -c[free]
                if np.any(fixed):
                    rhs = rhs - H[np.ix_(free, fixed)] @ U[fixed]
                key = free.tobytes()
                factor = self._chol_cache.get(key)
                if factor is None:
                    factor, info = _dpotrf(H[np.ix_(free, free)], lower=0, clean=0)
                    if info != 0:
                        return None
                    if len(self._chol_cache) >= CHOL_CACHE_SIZE:
                        del self._chol_cache[next(iter(self._chol_cache))]
                    self._chol_cache[key] = factor
                y, info = _dpotrs(factor, rhs, lower=0)
                if info != 0:
                    return None
                U[free] = y
            g = H @ U + c
            new_lower = (free & (U < xl - ptol)) | (lower & (g > -gtol))
            new_upper = (free & (U > xu + ptol)) | (upper & (g < gtol))
            new_upper &= ~new_lower
            if np.array_equal(new_lower, lower) and np.array_equal(new_upper, upper):
                if np.all(np.isfinite(U)):
                    self._remember_active(U, xl, xu)
                    return np.clip(U, xl, xu)
                return None
            lower, upper = new_lower, new_upper
        return None

    def _fail(self, status: str, iters: int = 0) -> MpcSolution:
        n = self._nvar
        self._guess_lower = np.zeros(n, dtype=bool)
        self._guess_upper = np.zeros(n, dtype=bool)
        self.stats.failures += 1
        self.stats.last_status = status
        self.stats.statuses[status] = self.stats.statuses.get(status, 0) + 1
        N, m = self.config.horizon, N_INPUTS
        return MpcSolution(du=np.zeros((N, m)), ok=False, status=status, iterations=iters)


def _warm_up() -> None:
    """Both kernels once on a tiny QP, at import: loads them from the cache (or compiles them) and lets
    numba match plain writable arrays to their signatures, so that no step pays for it."""
    n, m = 2 * N_INPUTS, N_INPUTS
    H = np.eye(n)
    v3, lb, ub = np.zeros(3), -np.ones(m), np.ones(m)
    maps = np.ones((4, n))
    _condense_kernel(np.eye(3), np.ones((3, m)), np.zeros(1, dtype=np.int64), np.ones(1), np.ones(n), 2,
                     np.empty((n, n)), maps[:3], maps[3:])
    for use in (1, 0):
        ints = np.array([2, 1, use, 4, 3, 1, 0, 0, 0], dtype=np.int64)
        _qp_kernel(H, maps, ints, v3, v3, lb, ub, np.zeros(n, dtype=bool), np.zeros(n, dtype=bool),
                   np.empty((1, n, n)), np.zeros((1, n), dtype=bool), np.empty((3, n)), np.empty(n))


_warm_up()
