"""Condensed linear MPC of eq. (5)-(9), solved with PIQP's dense interior-point solver.

Prediction model (eq. 5): dx(k+1) = A dx(k) + B du(k), dx = x - x0(rho), du = u - u0(rho).
Cost (eq. 6): 1/2 sum_{m=1..N} e(k+m)' Q e(k+m) + 1/2 sum_{m=0..N-1} du(k+m)' R du(k+m) with
e = dx_ref - dx (the m = 0 term of eq. 6 does not depend on the decision and is dropped).
Condensed (eq. 7-9): with the stacked predictions dX = Psi dx(k) + Phi U,

    min_U 1/2 U' (R_hat + Phi' Q_hat Phi) U + (Psi dx(k) - dX_ref)' Q_hat Phi U
    s.t.  du_lb <= du(k+m) <= du_ub,  m = 0..N-1      (box constraints G = I, eq. 6, 14)

Only the rows of the prediction whose Q weight is non-zero enter the cost, so Phi and Psi are
built for those rows alone (Q is diagonal): the paper's Table 4 weights six of eighteen states.
Rows of A^m are advanced by the recursion R_m = R_{m-1} A (rows only), and the block-Toeplitz Phi
is gathered from the N blocks (A^d B)[S, :] with a precomputed index.

Shapes: A (n, n), B (n, m), dx (n,), dx_ref (n,), du_lb/du_ub (m,), solution U (N, m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import piqp
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dpotrs as _dpotrs

from evtol.frames import N_DESIGN_STATES, N_INPUTS

#: Cholesky factors kept per condensed H (one per distinct set of free variables; ~115 kB each).
CHOL_CACHE_SIZE = 32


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


class CondensedMpc:
    """Condensed QP builder and PIQP dense solver, set up once and updated on every solve.

    Call ``set_model(A, B)`` whenever the prediction model changes (cheap: ~0.1 ms for the
    paper's sizes), then ``solve(dx, dx_ref, du_lb, du_ub)``.
    """

    def __init__(self, config: MpcConfig) -> None:
        self.config = config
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
        self._nvar = N * m
        # Cholesky factors of H[free, free] keyed by the free mask (bytes), for the current H only:
        # in steady flight the active set repeats, so most solves skip the factorization.
        self._chol_cache: dict[bytes, np.ndarray] = {}

    @property
    def n_variables(self) -> int:
        return self._nvar

    def set_model(self, A: np.ndarray, B: np.ndarray) -> None:
        """Condense the prediction model A (n, n), B (n, m) into H, F and the reference map."""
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
        self._H = np.asfortranarray(0.5 * (H + H.T))
        self._F = WPhi.T @ Psi  # (N m, n): gradient = F dx - Gref ref_rows
        self._Gref = WPhi.T  # (N m, N ns)
        self._h_changed = True
        self._chol_cache = {}

    def gradient(self, dx: np.ndarray, dx_ref: np.ndarray) -> np.ndarray:
        """Linear cost term c (N m,) for deviation dx (n,) and constant reference dx_ref (n,)."""
        assert self._F is not None and self._Gref is not None, "set_model first"
        ref_rows = np.tile(np.asarray(dx_ref, dtype=float)[self._rows], self.config.horizon)
        return self._F @ dx - self._Gref @ ref_rows

    @property
    def hessian(self) -> np.ndarray:
        assert self._H is not None, "set_model first"
        return self._H

    def solve(self, dx: np.ndarray, dx_ref: np.ndarray, du_lb: np.ndarray, du_ub: np.ndarray) -> MpcSolution:
        """Solve the box-constrained QP. du_lb, du_ub (m,) hold for every step of the horizon."""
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
            du = self._active_set(c, xl, xu)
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
        """Primal-dual active-set iteration for min 1/2 U'HU + c'U, xl <= U <= xu.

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

