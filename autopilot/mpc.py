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
the N blocks G_d = (A^(d-1) B)[S, :]; the condensing kernel sums H, F and the reference map block by
block from them with shared partial sums, without forming Phi (its reference gathers Phi with an
index and multiplies it out).

Shapes: A (n, n), B (n, m), dx (n,), dx_ref (n,), du_lb/du_ub (m,), solution U (N, m).

Implementation. The numerical work is in ``autopilot.mpc_kernels``: ``set_model`` is one call of
``kernels.condense`` (H, F' and Gsum', the gradient being c = F dx - Gsum dx_ref[S]: the reference is
constant over the horizon, so the N column blocks of the reference map are summed once per model),
``solve`` one call of ``kernels.qp`` (gradient, bounds, finite and feasibility checks, the primal-dual
active-set iteration with a FIFO pool of CHOL_CACHE_SIZE Cholesky factors of H[free, free], cleared
by ``set_model``). ``kernels`` is ``COMPILED`` (numba, the default) or ``REFERENCE`` (numpy/scipy, the
same signatures and return codes), and ``CondensedMpc`` runs either through the same Python: shape
checks, counters, the MpcSolution, the PIQP fallback and the warm start after PIQP. Both accept an
active-set plan only when its KKT conditions hold, so with H positive definite both return the QP's
unique optimum and differ by floating-point rounding only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import piqp

from autopilot.mpc_kernels import (
    COMPILED,
    I_MAX_ITER,
    I_N,
    I_NC,
    I_NS,
    I_NX,
    I_POOL,
    I_ROWS,
    I_USE_AS,
    QP_ACTIVE_SET_OK,
    QP_INFEASIBLE,
    QP_NON_FINITE,
    W_C,
    W_XL,
    W_XU,
    MpcKernels,
)
from autopilot.params import check_tunables, tunable
from evtol.frames import N_DESIGN_STATES, N_INPUTS
from evtol.messages import STEP_S

#: Cholesky factors kept per condensed H (one per distinct set of free variables; ~115 kB each).
CHOL_CACHE_SIZE = 32
#: Upper bound on the factor pool (slots are n x n float64; long horizons get fewer).
CHOL_POOL_MAX_BYTES = 64 * 2**20

_Q_MAX = 1e12


@dataclass(frozen=True)
class MpcWeights:
    """Table 4's weights as MAVLink parameters (MPC_Q_*, MPC_R), declared here once: Q on the Table 3 states
    (one value per group of states), R = MPC_R I6 on the inputs. ``q_diag`` (18,) / ``r_diag`` (6,) are the
    diagonals ``MpcConfig`` takes."""

    q_vx: float = tunable(1.0, "MPC_Q_VX", "1/(m/s)^2", 0.0, _Q_MAX,
                          "Q[1,1]: weight on x1 lateral speed Vx (Table 4: 1)")
    q_vy: float = tunable(1.0, "MPC_Q_VY", "1/(m/s)^2", 0.0, _Q_MAX,
                          "Q[2,2]: weight on x2 longitudinal speed Vy (Table 4: 1)")
    q_vz: float = tunable(1000.0**2, "MPC_Q_VZ", "1/(m/s)^2", 0.0, _Q_MAX,
                          "Q[3,3]: weight on x3 vertical speed Vz (Table 4: 1000^2)")
    q_pitch_rate: float = tunable(20000.0**2, "MPC_Q_PITCHRT", "1/(rad/s)^2", 0.0, _Q_MAX,
                                  "Q[4,4]: weight on x4 pitch rate (Table 4: 20000^2)")
    q_roll_rate: float = tunable(20000.0**2, "MPC_Q_ROLLRT", "1/(rad/s)^2", 0.0, _Q_MAX,
                                 "Q[5,5]: weight on x5 roll rate (Table 4: 20000^2)")
    q_yaw_rate: float = tunable(1000.0**2, "MPC_Q_YAWRT", "1/(rad/s)^2", 0.0, _Q_MAX,
                                "Q[6,6]: weight on x6 minus yaw rate (Table 4: 1000^2)")
    q_att: float = tunable(0.0, "MPC_Q_ATT", "1/rad^2", 0.0, _Q_MAX,
                           "Q[7..9]: weight on x7..x9 Euler angles (Table 4: 0)")
    q_pos: float = tunable(0.0, "MPC_Q_POS", "1/m^2", 0.0, _Q_MAX,
                           "Q[10..12]: weight on x10..x12 positions (Table 4: 0)")
    q_rotor: float = tunable(0.0, "MPC_Q_ROTOR", "1/(rad/s)^2", 0.0, _Q_MAX,
                             "Q[13..18]: weight on x13..x18 rotor speeds (Table 4: 0)")
    r: float = tunable(0.01, "MPC_R", "1/(rad/s^2)^2", 1e-6, 1e6,
                       "R = MPC_R * I6 on the propeller accelerations u1..u6, must be > 0 (Table 4: 0.1^2)")

    def __post_init__(self) -> None:
        check_tunables(self)

    @property
    def q_diag(self) -> tuple[float, ...]:
        """Q's diagonal (18,) in Table 3 order."""
        return (self.q_vx, self.q_vy, self.q_vz, self.q_pitch_rate, self.q_roll_rate, self.q_yaw_rate,
                *(self.q_att,) * 3, *(self.q_pos,) * 3, *(self.q_rotor,) * N_INPUTS)

    @property
    def r_diag(self) -> tuple[float, ...]:
        """R's diagonal (6,)."""
        return (self.r,) * N_INPUTS

    @classmethod
    def from_diagonals(cls, q_diag, r_diag) -> MpcWeights:
        """The parameter view of general diagonals (the first entry of each group, the first of R)."""
        q = [float(v) for v in q_diag]
        return cls(q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[9], q[12], float(r_diag[0]))


TABLE4 = MpcWeights()


@dataclass(frozen=True)
class MpcConfig:
    """MPC settings: horizons, mode and solver are MAVLink parameters (declared here); q_diag (18,) on the
    Table 3 states and r_diag (6,) on the inputs are general diagonals (their parameters are ``MpcWeights``;
    the defaults are Table 4's). The horizon accepts research values up to 2000 here; the parameter protocol
    limits MPC_N to what runs in real time."""

    horizon: int = tunable(20, "MPC_N", "steps", 1, 100,
                           "Prediction horizon N of the condensed QP, steps of 1 ms (Table 4: 20)", kind="int")
    control_horizon: int = tunable(4, "MPC_NC", "steps", 1, 100,
                                   "Control horizon: moves applied before re-solving, must be <= MPC_N (Table 4: 4)",
                                   kind="int")
    adaptive: bool = tunable(True, "MPC_MODE", "enum", 0, 1,
                             "0 adaptive LPV-MPC (model scheduled by rho, eq. 2-4), 1 conventional MPC with the model "
                             "fixed at rho = 1 (u0 still scheduled, Fig. 9)", choices=(True, False))
    #: "piqp": every QP goes to PIQP. "active_set": a primal-dual active-set iteration warm-started
    #: from the previous plan's active bounds, accepted only when its KKT conditions hold exactly
    #: (then it is the QP's unique optimum, H being positive definite); otherwise PIQP solves it.
    solver: str = tunable("active_set", "MPC_SOLVER", "enum", 0, 1,
                          "QP solver: 0 PIQP for every solve, 1 KKT-checked active-set fast path with PIQP fallback",
                          choices=("piqp", "active_set"))
    q_diag: tuple[float, ...] = TABLE4.q_diag
    r_diag: tuple[float, ...] = TABLE4.r_diag
    dt_s: float = STEP_S
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    max_iter: int = 60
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
        if not isinstance(self.adaptive, bool):
            raise ValueError(f"MpcConfig.adaptive must be a bool, got {self.adaptive!r}")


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


@dataclass(frozen=True)
class FactorPoolUsage:
    """The Cholesky factor pool of the current H: slots, factors held, factorizations since set_model."""

    slots: int
    cached: int
    factorizations: int


class CondensedMpc:
    """Condensed QP builder and solver (active set with a KKT check, PIQP dense as the fallback).

    Call ``set_model(A, B)`` whenever the prediction model changes (~50 us for the paper's sizes),
    then ``solve(dx, dx_ref, du_lb, du_ub)``. ``kernels=REFERENCE`` runs the numpy/scipy reference
    kernels (same algorithm, same answers up to rounding) through the same Python. Also public:
    ``hessian``, ``gradient(dx, dx_ref)``, ``n_variables``, ``stats``, ``warm_start``, ``factor_pool``;
    ``solve_unchecked`` (``solve`` without the shape checks); ``set_hessian``, ``active_set`` and
    ``solve_piqp`` for a QP given as (H, c, xl, xu) (benchmarks).
    """

    def __init__(self, config: MpcConfig, kernels: MpcKernels = COMPILED) -> None:
        self.config = config
        self.kernels = kernels
        self._condense = kernels.condense
        self._qp = kernels.qp
        self.stats = MpcStats()
        N, m = config.horizon, N_INPUTS
        q = np.asarray(config.q_diag, dtype=float)
        self._rows = np.flatnonzero(q > 0).astype(np.int64)
        self._q_rows = q[self._rows]
        ns = self._rows.size
        self._r_hat = np.tile(np.asarray(config.r_diag, dtype=float), N)  # (N m,)
        self._ns = ns
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.eps_abs = config.eps_abs
        s.eps_rel = config.eps_rel
        s.max_iter = config.max_iter
        s.verbose = False
        self._is_setup = False
        self._H: np.ndarray | None = None  # column-major (PIQP's); the kernels take its row-major view H.T
        self._h_changed = True
        self._nvar = n = N * m
        # Warm start of the active-set iteration: the previous plan's active bounds, shifted by Nc moves.
        self._guess_lower = np.zeros(n, dtype=bool)
        self._guess_upper = np.zeros(n, dtype=bool)
        # Cholesky factors of H[free, free], one per free set, for the current H only (in steady flight the
        # active set repeats, so most solves skip the factorization): a pool of slots (allocated untouched;
        # a slot's pages are written only when it is used), their masks and [valid slots, insertions] in
        # the kernel's integer vector.
        slots = max(1, min(CHOL_CACHE_SIZE, CHOL_POOL_MAX_BYTES // (8 * n * n)))
        self._pool = np.empty((slots, n, n))
        self._pool_masks = np.zeros((slots, n), dtype=bool)
        ints = np.zeros(I_ROWS + ns, dtype=np.int64)
        ints[[I_N, I_NC, I_USE_AS, I_MAX_ITER, I_NS]] = (N, config.control_horizon,
                                                         int(config.solver == "active_set"),
                                                         config.active_set_max_iter, ns)
        ints[I_ROWS:] = self._rows
        self._ints = ints
        self._rows_i64 = ints[I_ROWS:]
        self._pool_state = ints[I_POOL:I_POOL + 2]
        self._maps: np.ndarray | None = None  # [F'; Gsum'] (n + ns, N m), from set_model
        self._work = np.empty((3, n))  # [c; xl; xu] of the last QP (PIQP's data)

    @property
    def n_variables(self) -> int:
        """N m, the number of decision variables."""
        return self._nvar

    @property
    def hessian(self) -> np.ndarray:
        """H (N m, N m), column-major, exactly symmetric."""
        assert self._H is not None, "set_model first"
        return self._H

    @property
    def warm_start(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the bounds guessed active for the next solve: (lower, upper), bool (N m,) each."""
        return self._guess_lower.copy(), self._guess_upper.copy()

    @property
    def factor_pool(self) -> FactorPoolUsage:
        return FactorPoolUsage(self._pool.shape[0], int(self._pool_state[0]), int(self._pool_state[1]))

    def set_model(self, A: np.ndarray, B: np.ndarray) -> None:
        """Condense the prediction model A (n, n), B (n, m) into H, F and the reference map."""
        A = np.ascontiguousarray(A, dtype=float)
        B = np.ascontiguousarray(B, dtype=float)
        n = A.shape[0]
        if A.shape != (n, n) or B.shape != (n, N_INPUTS) or n < 2 or self._rows[-1] >= n:
            raise ValueError(f"set_model: A must be (n, n) and B (n, {N_INPUTS}) with n > {self._rows[-1]}, got "
                             f"{A.shape}, {B.shape}")
        nv = self._nvar
        H = np.empty((nv, nv))
        maps = np.empty((n + self._ns, nv))
        self._condense(A, B, self._rows_i64, self._q_rows, self._r_hat, self.config.horizon, H, maps[:n], maps[n:])
        self._install_hessian(H.T)  # exactly symmetric: the transpose is the same matrix, column-major
        self._maps = maps
        self._ints[I_NX] = n

    def set_hessian(self, H: np.ndarray) -> None:
        """Install a Hessian H (N m, N m) (symmetric positive definite) alone, for ``active_set`` and
        ``solve_piqp`` on a recorded QP; ``solve`` needs ``set_model`` again."""
        H = np.asarray(H, dtype=float)
        if H.shape != (self._nvar, self._nvar):
            raise ValueError(f"set_hessian: H must be ({self._nvar}, {self._nvar}), got {H.shape}")
        self._install_hessian(H)
        self._maps = None

    def _install_hessian(self, H: np.ndarray) -> None:
        """Install H and forget every factor of the previous one."""
        self._H = np.asfortranarray(H, dtype=float)
        self._h_changed = True
        self._pool_state[:] = 0

    def gradient(self, dx: np.ndarray, dx_ref: np.ndarray) -> np.ndarray:
        """Linear cost term c = F dx - Gsum dx_ref[S] (N m,) for deviation dx (n,) and constant reference
        dx_ref (n,)."""
        assert self._maps is not None, "set_model first"
        nx = int(self._ints[I_NX])
        ref = np.asarray(dx_ref, dtype=float)[self._rows]
        return self._maps[:nx].T @ np.asarray(dx, dtype=float) - self._maps[nx:].T @ ref

    def solve(self, dx: np.ndarray, dx_ref: np.ndarray, du_lb: np.ndarray, du_ub: np.ndarray) -> MpcSolution:
        """Solve the box-constrained QP. du_lb, du_ub (m,) hold for every step of the horizon."""
        assert self._maps is not None and self._H is not None, "set_model first"
        nx, m = int(self._ints[I_NX]), N_INPUTS
        dx = np.asarray(dx, dtype=float)
        dx_ref = np.asarray(dx_ref, dtype=float)
        du_lb = np.asarray(du_lb, dtype=float)
        du_ub = np.asarray(du_ub, dtype=float)
        if dx.shape != (nx,) or dx_ref.shape != (nx,) or du_lb.shape != (m,) or du_ub.shape != (m,):
            raise ValueError(f"solve: dx, dx_ref must have shape ({nx},) and du_lb, du_ub ({m},); got "
                             f"{dx.shape}, {dx_ref.shape}, {du_lb.shape}, {du_ub.shape}")
        return self.solve_unchecked(dx, dx_ref, du_lb, du_ub)

    def solve_unchecked(self, dx: np.ndarray, dx_ref: np.ndarray, du_lb: np.ndarray,
                        du_ub: np.ndarray) -> MpcSolution:
        """``solve`` for float64 vectors known to have the right shapes (the kernel does not check them:
        ``solve`` does; the controller's are slices of its step buffer)."""
        self.stats.solves += 1
        U = np.empty(self._nvar)
        work = self._work
        code = self._qp(self._H.T, self._maps, self._ints, dx, dx_ref, du_lb, du_ub, self._guess_lower,
                        self._guess_upper, self._pool, self._pool_masks, work, U)
        if code == QP_ACTIVE_SET_OK:
            stats = self.stats
            stats.active_set_solves += 1
            stats.last_status = "ACTIVE_SET_KKT"
            return _mpc_solution(U.reshape(self.config.horizon, N_INPUTS), True, "ACTIVE_SET_KKT", 0)
        if code == QP_NON_FINITE:
            return self._fail("non-finite problem data")
        if code == QP_INFEASIBLE:
            return self._fail("infeasible bounds")
        return self.solve_piqp(work[W_C].copy(), work[W_XL].copy(), work[W_XU].copy())

    def active_set(self, c: np.ndarray, xl: np.ndarray, xu: np.ndarray) -> np.ndarray | None:
        """The active-set iteration alone on min 1/2 U'HU + c'U, xl <= U <= xu with c, xl, xu (N m,) given
        (benchmarks): the optimum (N m,) when its KKT conditions hold, else None. Updates the warm start
        and the factor pool as ``solve`` does, not the counters."""
        assert self._H is not None, "set_model or set_hessian first"
        U = np.empty(self._nvar)
        ok = self.kernels.active_set(self._H.T, np.ascontiguousarray(c, dtype=float),
                                     np.ascontiguousarray(xl, dtype=float), np.ascontiguousarray(xu, dtype=float),
                                     N_INPUTS, self.config.control_horizon, self.config.active_set_max_iter,
                                     self._guess_lower, self._guess_upper, self._pool, self._pool_masks,
                                     self._pool_state, U)
        return U if ok else None

    def solve_piqp(self, c: np.ndarray, xl: np.ndarray, xu: np.ndarray) -> MpcSolution:
        """PIQP dense on min 1/2 U'HU + c'U, xl <= U <= xu (c, xl, xu (N m,), float64): the fallback of
        ``solve``, set up once and updated per call (P only after a new H)."""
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
        """Store the active bounds of a solution, shifted by Nc moves, as the next warm start (what the
        active-set kernels do on success)."""
        tol = 1e-9 * (1.0 + np.abs(xu - xl))
        lower = U <= xl + tol
        upper = (U >= xu - tol) & ~lower
        m, Nc = N_INPUTS, self.config.control_horizon
        shift = Nc * m
        self._guess_lower[:] = np.concatenate([lower[shift:], np.tile(lower[-m:], Nc)])
        self._guess_upper[:] = np.concatenate([upper[shift:], np.tile(upper[-m:], Nc)])

    def _fail(self, status: str, iters: int = 0) -> MpcSolution:
        self._guess_lower[:] = False
        self._guess_upper[:] = False
        self.stats.failures += 1
        self.stats.last_status = status
        self.stats.statuses[status] = self.stats.statuses.get(status, 0) + 1
        N, m = self.config.horizon, N_INPUTS
        return MpcSolution(du=np.zeros((N, m)), ok=False, status=status, iterations=iters)
