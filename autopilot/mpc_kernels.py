"""The compiled kernels of the condensed MPC (eq. 7-9) and, beside each, its numpy/scipy reference.

Each pair has one signature and one contract: the reference writes the same output arrays and returns
the same value or code, so ``CondensedMpc`` runs either through the same Python (``MpcKernels``:
``COMPILED`` or ``REFERENCE``) and the tests compare them step by step.

- ``condense_kernel`` / ``condense_reference`` ``(A, B, rows, q_rows, r_hat, N, H, Ft, Gsum_t) -> None``:
  A (n, n), B (n, m) C-contiguous float64; rows (ns,) int64 the weighted states S, q_rows (ns,) their Q
  weights, r_hat (N m,) the stacked R diagonal. Writes H (N m, N m) exactly symmetric, Ft = F' (n, N m)
  and Gsum_t = Gsum' (ns, N m), the gradient being c = F dx - Gsum dx_ref[S]. The kernel sums the
  blocks from the block-Toeplitz structure of Phi without forming it; the reference forms Phi and
  multiplies it out.
- ``active_set_kernel`` / ``active_set_reference`` ``(H, c, xl, xu, m, Nc, max_iter, guess_lower,
  guess_upper, pool, pool_masks, pool_state, U) -> bool``: the primal-dual active-set iteration for
  min 1/2 U'HU + c'U, xl <= U <= xu, accepted only when its KKT conditions hold. H (n, n) row-major,
  c, xl, xu (n,); guess_lower/guess_upper (n,) bool the warm start (read, and on success overwritten
  with the next one: the active bounds shifted by Nc moves of m inputs); pool (S, n, n), pool_masks
  (S, n) and pool_state = [valid slots, insertions] (2,) int64 the FIFO pool of Cholesky factors of
  H[free, free], one per free set. True with U (n,) the optimum clipped onto the box, else False.
  The kernel factors with numba's np.linalg.cholesky (LAPACK potrf) and sweeps rows; the reference
  with scipy's dpotrf/dpotrs on fancy-indexed blocks.
- ``qp_kernel`` / ``qp_reference`` ``(H, maps, ints, dx, dx_ref, du_lb, du_ub, guess_lower, guess_upper,
  pool, pool_masks, work, U) -> int``: one QP: c from maps = [F'; Gsum'] (n + ns, N m), the bounds
  tiled from du_lb, du_ub (m,), the finite and feasibility checks, then (if on) the active set. ints
  is the I_* layout below; work (3, N m) receives [c; xl; xu] (PIQP's data). Returns a QP_* code.

The hot loops are written over 1-D row views (H[j], M[j, a:b]) indexed by range variables, which LLVM
vectorizes; H is symmetric, so its rows are its columns, and the kernels take the row-major view (the
transpose of the column-major H that PIQP gets: the same memory, no copy). The kernels have explicit
signatures, are cached on disk (``autopilot/__pycache__``) and are called once at import
(``_warm_up``), so that no compile or signature matching lands in a control step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit, types
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dpotrs as _dpotrs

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
I_N, I_NC, I_USE_AS, I_MAX_ITER, I_NX, I_NS, I_POOL, I_ROWS = 0, 1, 2, 3, 4, 5, 6, 8
# Rows of the QP kernel's work matrix (3, N m): c, xl, xu.
W_C, W_XL, W_XU = 0, 1, 2
_CONDENSE_SIG = types.void(_F64_CMATRIX, _F64_CMATRIX, _I64_VECTOR, _F64_VECTOR, _F64_VECTOR, types.int64,
                           _F64_CMATRIX, _F64_CMATRIX, _F64_CMATRIX)


# ---- condensing (eq. 7-9) ------------------------------------------------------------------------

@njit(_CONDENSE_SIG, cache=True)
def condense_kernel(A, B, rows, q_rows, r_hat, N, H, Ft, Gsum_t):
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



def condense_reference(A, B, rows, q_rows, r_hat, N, H, Ft, Gsum_t):
    """``condense_kernel`` the dense way: Phi (N ns, N m) gathered from the blocks G_d = (A^(d-1) B)[S]
    with a block-Toeplitz index and multiplied out (same arguments, same outputs)."""
    n, m = B.shape
    ns = rows.shape[0]
    G = np.zeros((N + 1, ns, m))
    Psi = np.empty((N, ns, n))
    Rw = np.eye(n)[rows]  # rows S of A^0
    for d in range(N):
        G[d + 1] = Rw @ B  # (A^d B)[S]
        Rw = Rw @ A
        Psi[d] = Rw  # (A^(d+1))[S]
    i = np.arange(N)[:, None]
    j = np.arange(N)[None, :]
    toeplitz = np.where(j <= i, i - j + 1, 0)  # block (i, j) -> G[i - j + 1] or zeros
    Phi = G[toeplitz].transpose(0, 2, 1, 3).reshape(N * ns, N * m)
    WPhi = np.tile(q_rows, N)[:, None] * Phi
    Hd = Phi.T @ WPhi
    Hd[np.diag_indices_from(Hd)] += r_hat
    H[:] = 0.5 * (Hd + Hd.T)
    Ft[:] = (WPhi.T @ Psi.reshape(N * ns, n)).T
    # dx_ref is held over the horizon: the N column blocks of Phi' W summed.
    Gsum_t[:] = WPhi.T.reshape(N * m, N, ns).sum(axis=1).T


# ---- the active-set iteration and its factor pool ----------------------------------------------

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
def active_set_kernel(H, c, xl, xu, m, Nc, max_iter, guess_lower, guess_upper, pool, pool_masks, pool_state, U):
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
            # last move's pattern repeats into the tail (as CondensedMpc does after PIQP).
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



def _reference_factor(H, free, pool, pool_masks, pool_state):
    """The upper Cholesky factor of H[free, free] from the pool, or a new one from scipy's dpotrf stored
    into it (the kernel's FIFO bookkeeping); None if H[free, free] is not positive definite."""
    nf = int(np.count_nonzero(free))
    hit = np.flatnonzero(np.all(pool_masks[:pool_state[0]] == free, axis=1))
    if hit.size:
        return pool[hit[0], :nf, :nf]
    factor, info = _dpotrf(H[np.ix_(free, free)], lower=0, clean=0)
    if info != 0:
        return None
    slots = pool.shape[0]
    s = pool_state[1] % slots
    pool_state[1] += 1
    if pool_state[0] < slots:
        pool_state[0] += 1
    pool[s, :nf, :nf] = factor
    pool_masks[s] = free
    return factor


def active_set_reference(H, c, xl, xu, m, Nc, max_iter, guess_lower, guess_upper, pool, pool_masks, pool_state,
                         U):
    """``active_set_kernel`` in numpy/scipy (same arguments, same outputs): each iteration fixes the
    active variables at their bounds, solves for the free ones with dpotrs, and moves the variables that
    violate their box or whose multiplier has the wrong sign (tolerance 1e-9 (1 + |.|))."""
    lower = guess_lower.copy()
    upper = guess_upper.copy()
    ptol = 1e-9 * (1.0 + np.abs(xu - xl))
    gtol = 1e-9 * (1.0 + np.abs(c))
    for _ in range(max_iter):
        free = ~(lower | upper)
        X = np.where(lower, xl, np.where(upper, xu, 0.0))
        if np.any(free):
            fixed = ~free
            rhs = -c[free]
            if np.any(fixed):
                rhs = rhs - H[np.ix_(free, fixed)] @ X[fixed]
            factor = _reference_factor(H, free, pool, pool_masks, pool_state)
            if factor is None:
                return False
            y, info = _dpotrs(factor, rhs, lower=0)
            if info != 0:
                return False
            X[free] = y
        g = H @ X + c
        new_lower = (free & (X < xl - ptol)) | (lower & (g > -gtol))
        new_upper = ((free & (X > xu + ptol)) | (upper & (g < gtol))) & ~new_lower
        if np.array_equal(new_lower, lower) and np.array_equal(new_upper, upper):
            if not np.all(np.isfinite(X)):
                return False
            lo = X <= xl + ptol
            up = (X >= xu - ptol) & ~lo
            shift = Nc * m
            guess_lower[:] = np.concatenate([lo[shift:], np.tile(lo[-m:], Nc)])
            guess_upper[:] = np.concatenate([up[shift:], np.tile(up[-m:], Nc)])
            U[:] = np.clip(X, xl, xu)
            return True
        lower, upper = new_lower, new_upper
    return False


# ---- one QP: gradient, bounds, checks, active set -----------------------------------------------

@njit(_QP_SIG, cache=True)
def qp_kernel(H, maps, ints, dx, dx_ref, du_lb, du_ub, guess_lower, guess_upper, pool, pool_masks, work, U):
    """One QP of eq. (7)-(9): gradient c = F dx - Gsum dx_ref[S] (N m,) from maps = [F'; Gsum'] (n + ns, N m),
    bounds xl, xu (N m,) tiled from du_lb, du_ub (m,), the checks, then (if the active set is on)
    ``active_set_kernel``. ints: the I_* layout. Returns a QP_* code; work = [c; xl; xu] is filled
    whenever the checks pass (PIQP's data when the code is QP_NEEDS_PIQP)."""
    c = work[W_C]
    xl = work[W_XL]
    xu = work[W_XU]
    n = c.shape[0]
    m = du_lb.shape[0]
    N = ints[I_N]
    nx = ints[I_NX]
    ns = ints[I_NS]
    Ft = maps[:nx]
    Gsum_t = maps[nx:nx + ns]
    rows = ints[I_ROWS:I_ROWS + ns]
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
    if ints[I_USE_AS] != 0 and active_set_kernel(H, c, xl, xu, m, ints[I_NC], ints[I_MAX_ITER], guess_lower,
                                                  guess_upper, pool, pool_masks, ints[I_POOL:I_POOL + 2], U):
        return QP_ACTIVE_SET_OK
    return QP_NEEDS_PIQP



def qp_reference(H, maps, ints, dx, dx_ref, du_lb, du_ub, guess_lower, guess_upper, pool, pool_masks, work, U):
    """``qp_kernel`` in numpy (same arguments, same return code, same work and U)."""
    N, nx, ns = int(ints[I_N]), int(ints[I_NX]), int(ints[I_NS])
    rows = ints[I_ROWS:I_ROWS + ns]
    c, xl, xu = work[W_C], work[W_XL], work[W_XU]
    c[:] = maps[:nx].T @ dx - maps[nx:nx + ns].T @ dx_ref[rows]
    xl[:] = np.tile(du_lb, N)
    xu[:] = np.tile(du_ub, N)
    if not np.all(np.isfinite(work)):
        return QP_NON_FINITE
    if np.any(xl > xu):
        return QP_INFEASIBLE
    if ints[I_USE_AS] != 0 and active_set_reference(H, c, xl, xu, du_lb.shape[0], int(ints[I_NC]),
                                                    int(ints[I_MAX_ITER]), guess_lower, guess_upper, pool,
                                                    pool_masks, ints[I_POOL:I_POOL + 2], U):
        return QP_ACTIVE_SET_OK
    return QP_NEEDS_PIQP


# ---- the two implementations -------------------------------------------------------------------

@dataclass(frozen=True)
class MpcKernels:
    """One implementation of the MPC's three kernels (signatures in the module docstring)."""

    name: str
    condense: Callable[..., None]
    qp: Callable[..., int]
    active_set: Callable[..., bool]


#: The numba kernels (the flight code's default).
COMPILED = MpcKernels("compiled", condense_kernel, qp_kernel, active_set_kernel)
#: The numpy/scipy references: the same results to floating-point rounding of the QP optimum.
REFERENCE = MpcKernels("reference", condense_reference, qp_reference, active_set_reference)


def _warm_up() -> None:
    """The kernels once on a tiny QP, at import: loads them from the cache (or compiles them) and lets
    numba match plain writable arrays to their signatures, so that no step pays for it."""
    n, m = 2 * 6, 6
    H = np.eye(n)
    v3, lb, ub = np.zeros(3), -np.ones(m), np.ones(m)
    maps = np.ones((4, n))
    condense_kernel(np.eye(3), np.ones((3, m)), np.zeros(1, dtype=np.int64), np.ones(1), np.ones(n), 2,
                    np.empty((n, n)), maps[:3], maps[3:])
    for use in (1, 0):
        ints = np.array([2, 1, use, 4, 3, 1, 0, 0, 0], dtype=np.int64)
        qp_kernel(H, maps, ints, v3, v3, lb, ub, np.zeros(n, dtype=bool), np.zeros(n, dtype=bool),
                  np.empty((1, n, n)), np.zeros((1, n), dtype=bool), np.empty((3, n)), np.empty(n))


_warm_up()
