"""The adaptive LPV-MPC hover controller (paper Fig. 4): scheduler -> LPV model -> reference
compensation -> condensed MPC -> u = u0(rho) + du, clipped to the time-varying limits.

Inputs (every control step, period MpcConfig.dt_s):
    x (18,)        measured Table 3 state (all states measured, as the paper assumes)
    status         FailureStatus (scenario-given, or from the fault detector)
Outputs:
    ControlOutput  u (6,) rad/s^2 propeller-acceleration commands, finite and inside [0, u_max],
                   plus rho, the references and solver diagnostics.
State:
    the current du plan (N, 6) and the index of the next move; the reference filter; the model
    rho at which the condensed QP was built; counters.

The control horizon Nc (Table 4: 4) is applied as the paper says: the first Nc moves of a plan are
used on Nc consecutive steps, then the QP is solved again. A change of failure status forces an
immediate re-solve. In conventional mode (Fig. 9) the prediction model stays at rho = 1 while
x0(rho) and u0(rho) are still scheduled.

Safe fallback: a failed or non-finite solve keeps the rest of the previous plan (shifted), or du = 0
(the scheduled trim input) once it runs out; a non-finite measurement gives u = u0 clipped. Both
are counted and reported in ControlOutput; the output is never NaN.

Implementation. The per-step arithmetic runs in one numba kernel (``_control_step``: explicit
signature, cached on disk, called once at import): the finite check, rho of eq. (3) capped at the
failure's equilibrium, u_max of eq. (14) (``evtol.dynamics.input_limit``), x0(rho) and u0(rho) of
eq. (4), the hold point, dx, eq. (15) with its saturations and filter (the filter state stays in
``ReferenceCompensator``), the QP bounds, and on a step that applies the plan, u = u0 + du clipped.
It writes one fresh buffer whose slices are the step's ControlOutput arrays. Python keeps what is
rare or bookkeeping: the status-change test, re-condensing, the QP solve (``CondensedMpc.solve``,
itself one kernel), the fallbacks and the counters. The kernel mirrors the numpy formulation
operation by operation (``math.pow`` for Python's ``** 3``, numpy's clip for ties), so the step is
bit-identical to it; ``HoverController(..., compiled=False)`` runs that formulation (RhoScheduler,
LPVFamily.operating_point, ReferenceCompensator.step and CondensedMpc's reference solve), which the
tests keep as the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, types

from autopilot.mpc import CondensedMpc, MpcConfig
from autopilot.reference import ReferenceCompensator, ReferenceConfig
from autopilot.scheduler import RhoScheduler
from evtol.airframe import Airframe
from evtol.dynamics import input_limit
from evtol.frames import N_DESIGN_STATES, N_INPUTS, X_DX, X_DY, X_DZ, X_YAW
from evtol.lpv import RHO_MAX, RHO_MIN, LPVFamily, LPVPoint, build_all_families
from evtol.messages import HEALTHY, FailureStatus


@dataclass(frozen=True)
class ControllerConfig:
    """Everything tunable in the hover controller."""

    mpc: MpcConfig = MpcConfig()
    reference: ReferenceConfig = ReferenceConfig()
    #: Re-condense the QP only when the model's rho moved more than this since the last build
    #: (0 = every solve, the paper's behaviour; 1e-3 changes A, B by well under 0.1% of their spread).
    rho_rebuild_tol: float = 1e-3


@dataclass(frozen=True)
class ControlOutput:
    """One control step's result. Shapes: u, u_max, u0 (6,); dx_ref (18,)."""

    u: np.ndarray
    u_max: np.ndarray
    u0: np.ndarray
    rho: float
    rho_clamped: bool
    dx_ref: np.ndarray
    solved: bool
    fallback: bool
    qp_status: str


@dataclass
class ControllerCounters:
    steps: int = 0
    solves: int = 0
    qp_failures: int = 0
    fallback_steps: int = 0
    bad_measurements: int = 0
    rebuilds: int = 0


# ---- the compiled step ----------------------------------------------------------------------------
# Layout of the kernel's output buffer (one fresh float64 array per step; ControlOutput holds slices).
_O_U, _O_UMAX, _O_U0, _O_REF, _O_DX, _O_LB, _O_UB = 0, 6, 12, 18, 36, 54, 60
_O_SIZE = 66
# Layout of the controller's constants vector: hover speed, the eq. (15) constants (Table 4), the hold
# point (written by set_hold), then the packed airframe parameters (evtol.dynamics.pack_params).
(_C_NH, _C_A16, _C_A22, _C_A24, _C_A31, _C_A33, _C_A45, _C_ALPHA, _C_SPEED, _C_ANGLE, _C_RATE, _C_VZ, _C_HOLD,
 _C_P) = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 16)
# Layout of the per-status vector: failed motor index (-1 healthy), its r, the grid size G, the
# available powers (6,) W, then the family's rho grid (G,), x0 (G, 18) and u0 (G, 6), row-major.
_S_MOTOR, _S_R, _S_G, _S_AVAIL, _S_GRID = 0, 1, 2, 3, 9
# Return codes of _control_step.
_STEP_PLAN = 0  # u = u0 + plan[nxt] clipped is in the buffer
_STEP_PLAN_NONFINITE = 1  # u0 + plan[nxt] was not finite: u = u0 clipped is in the buffer (a fallback step)
_STEP_BAD_MEASUREMENT = 2  # x not finite: u = u0 clipped, dx_ref = 0; nothing else was computed or advanced
_STEP_SOLVE = 3  # a solve is due: dx, dx_ref, u0, u_max and the QP bounds are in the buffer, u is not

_ANY_F64_VECTOR = types.Array(types.float64, 1, "A", readonly=True, aligned=False)
_ANY_F64_MATRIX = types.Array(types.float64, 2, "A", readonly=True, aligned=False)
_F64_VECTOR = types.float64[::1]
_STEP_SIG = types.Tuple((types.int64, types.float64, types.boolean))(
    _ANY_F64_VECTOR, _F64_VECTOR, _F64_VECTOR, _F64_VECTOR, _ANY_F64_MATRIX, types.int64, types.boolean, _F64_VECTOR)
_COMMAND_SIG = types.int64(_ANY_F64_MATRIX, types.int64, _F64_VECTOR)


@njit(cache=True)
def _clip(v, lo, hi):
    """np.clip for one float: numpy's minimum(maximum(v, lo), hi), ties and NaN included."""
    v = v if (v >= lo or v != v) else lo
    return v if (v <= hi or v != v) else hi


@njit(_COMMAND_SIG, cache=True)
def _command(plan, nxt, out):
    """u = u0 + plan[nxt] (du = 0 past the plan's end), or u0 if that is not finite; clipped to [0, u_max].

    Reads u0 and u_max from ``out``, writes u; returns _STEP_PLAN or _STEP_PLAN_NONFINITE."""
    finite = True
    for j in range(6):
        du = plan[nxt, j] if nxt < plan.shape[0] else 0.0
        u = out[_O_U0 + j] + du
        out[_O_U + j] = u
        if not math.isfinite(u):
            finite = False
    if not finite:
        for j in range(6):
            out[_O_U + j] = out[_O_U0 + j]
    for j in range(6):
        out[_O_U + j] = _clip(out[_O_U + j], 0.0, out[_O_UMAX + j])
    return _STEP_PLAN if finite else _STEP_PLAN_NONFINITE


@njit(_STEP_SIG, cache=True)
def _control_step(x, sv, cv, filt, plan, nxt, solve_due, out):
    """One control step up to the command (module docstring); returns (code, rho, rho_clamped).

    x (18,) measured state; sv the per-status vector (_S_* layout), cv the constants (_C_* layout); filt
    (4,) the reference filter state, advanced in place; plan (N, 6) and nxt the move to apply unless
    ``solve_due``; out (_O_SIZE,) receives the results (_O_* layout).
    """
    finite = True
    n = np.empty(6)
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            finite = False
    for i in range(6):
        v = x[12 + i]
        n[i] = v if math.isfinite(v) else 0.0  # np.where(np.isfinite(n), n, 0.0)
    # rho, eq. (3) (evtol.lpv.rho_from_speed), capped at the failure's own equilibrium (RhoScheduler).
    motor = int(sv[_S_MOTOR])
    rho = 1.0
    clamped = False
    if motor >= 0:
        rho = 1.0 + 3.0 * (1.0 - math.pow(n[motor] / cv[_C_NH], 3.0))  # math.pow: Python's (n / n_h) ** 3
        if not math.isfinite(rho):
            rho, clamped = RHO_MIN, True
        elif rho < RHO_MIN:
            rho, clamped = RHO_MIN, True
        elif rho > RHO_MAX:
            rho, clamped = RHO_MAX, True
        rho_eq = 1.0 + 3.0 * (1.0 - sv[_S_R])
        if rho > rho_eq:
            rho, clamped = rho_eq, True
    # u_max, eq. (14).
    for i in range(6):
        n[i] = n[i] if n[i] >= 0.0 else 0.0  # np.maximum(n, 0.0)
    u_max = input_limit(n, sv[_S_AVAIL:_S_AVAIL + 6], cv[_C_P:])
    for i in range(6):
        out[_O_UMAX + i] = u_max[i]
    # x0(rho), u0(rho), eq. (4) (LPVFamily._weight and operating_point).
    G = int(sv[_S_G])
    ox = _S_GRID + G
    ou = ox + G * N_DESIGN_STATES
    grid = sv[_S_GRID:_S_GRID + G]
    r = rho
    if not math.isfinite(r) or r < grid[0]:
        r = grid[0]
    elif r > grid[G - 1]:
        r = grid[G - 1]
    k = 0
    while k < G and grid[k] <= r:  # np.searchsorted(grid, r, side="right")
        k += 1
    k = min(max(k - 1, 0), G - 2)
    w = (r - grid[k]) / (grid[k + 1] - grid[k])
    for j in range(6):
        out[_O_U0 + j] = (1.0 - w) * sv[ou + k * 6 + j] + w * sv[ou + (k + 1) * 6 + j]
    if not finite:
        for j in range(6):
            out[_O_U + j] = _clip(out[_O_U0 + j], 0.0, out[_O_UMAX + j])
        for j in range(N_DESIGN_STATES):
            out[_O_REF + j] = 0.0
        return _STEP_BAD_MEASUREMENT, rho, clamped
    for j in range(N_DESIGN_STATES):
        if j == X_DX:
            x0j = cv[_C_HOLD]
        elif j == X_DY:
            x0j = cv[_C_HOLD + 1]
        elif j == X_DZ:
            x0j = cv[_C_HOLD + 2]
        elif j == X_YAW:
            x0j = cv[_C_HOLD + 3]
        else:
            x0j = (1.0 - w) * sv[ox + k * N_DESIGN_STATES + j] + w * sv[ox + (k + 1) * N_DESIGN_STATES + j]
        out[_O_DX + j] = x[j] - x0j
    # Eq. (15) with the Table 4 saturations (ReferenceCompensator.raw), then the filter (.step).
    dx = out[_O_DX:_O_DX + N_DESIGN_STATES]
    sm, am, rm, vm = cv[_C_SPEED], cv[_C_ANGLE], cv[_C_RATE], cv[_C_VZ]
    v1 = min(max(dx[0], -sm), sm)
    v2 = min(max(dx[1], -sm), sm)
    a7 = min(max(dx[6], -am), am)
    a8 = min(max(dx[7], -am), am)
    r0 = cv[_C_A16] * dx[11]
    r1 = cv[_C_A22] * v2 + cv[_C_A24] * a8
    r2 = cv[_C_A31] * v1 + cv[_C_A33] * a7
    r3 = cv[_C_A45] * dx[8]
    r0 = min(max(r0, -vm), vm)
    r1 = _clip(r1, -rm, rm)
    r2 = _clip(r2, -rm, rm)
    r3 = _clip(r3, -rm, rm)
    alpha = cv[_C_ALPHA]
    beta = 1.0 - alpha
    filt[0] = alpha * filt[0] + beta * r0
    filt[1] = alpha * filt[1] + beta * r1
    filt[2] = alpha * filt[2] + beta * r2
    filt[3] = alpha * filt[3] + beta * r3
    for j in range(N_DESIGN_STATES):
        out[_O_REF + j] = 0.0
    for j in range(4):
        out[_O_REF + 2 + j] = filt[j]
    # The QP's box, -u0 <= du <= u_max - u0 (eq. 14).
    for j in range(6):
        out[_O_LB + j] = -out[_O_U0 + j]
        out[_O_UB + j] = out[_O_UMAX + j] - out[_O_U0 + j]
    if solve_due:
        return _STEP_SOLVE, rho, clamped
    return _command(plan, nxt, out), rho, clamped


_new_object = object.__new__
_object_setattr = object.__setattr__


def _control_output(u, u_max, u0, rho, rho_clamped, dx_ref, solved, fallback, qp_status) -> ControlOutput:
    """ControlOutput(...) without the frozen dataclass __init__ (nine object.__setattr__ calls, about 1 us
    of a 4 us step): the same instance, its __dict__ set in one call (ControlOutput has no __post_init__)."""
    out = _new_object(ControlOutput)
    _object_setattr(out, "__dict__", {"u": u, "u_max": u_max, "u0": u0, "rho": rho, "rho_clamped": rho_clamped,
                                      "dx_ref": dx_ref, "solved": solved, "fallback": fallback,
                                      "qp_status": qp_status})
    return out


class HoverController:
    """Adaptive (or conventional) LPV-MPC hover controller. See the module docstring.

    ``compiled=False`` runs the reference numpy formulation of the same step (and the MPC's reference
    solve); results agree to floating-point rounding of the QP's optimum.
    """

    def __init__(
        self,
        airframe: Airframe,
        config: ControllerConfig | None = None,
        families: dict[int, LPVFamily] | None = None,
        *,
        compiled: bool = True,
    ) -> None:
        self.config = config or ControllerConfig()
        self.airframe = airframe
        self.compiled = bool(compiled)
        dt = self.config.mpc.dt_s
        self.families = families if families is not None else build_all_families(airframe, dt)
        if any(abs(f.dt_s - dt) > 1e-15 for f in self.families.values()):
            raise ValueError("LPV families must be discretized at the MPC step")
        self.scheduler = RhoScheduler(airframe)
        self.reference = ReferenceCompensator(self.config.reference, dt)
        self.mpc = CondensedMpc(self.config.mpc, compiled=self.compiled)
        self.counters = ControllerCounters()
        self._hold_pos = np.zeros(3)  # x10..x12 hold point (east, north, up), m
        self._hold_yaw = 0.0  # x9 hold heading, rad
        self._hold_args: tuple | None = None  # set_hold's last accepted arguments
        rc = self.config.reference
        params = np.asarray(self.scheduler._p, dtype=float)
        cv = np.empty(_C_P + params.size)
        cv[_C_NH] = self.scheduler._n_h
        cv[_C_A16:_C_HOLD] = (rc.a16, rc.a22, rc.a24, rc.a31, rc.a33, rc.a45, self.reference._alpha,
                              rc.dx_speed_max_m_s, rc.dx_angle_max_rad, rc.rate_ref_max_rad_s, rc.vz_ref_max_m_s)
        cv[_C_HOLD:_C_P] = 0.0  # the hold point, as _hold_pos and _hold_yaw (set_hold writes both)
        cv[_C_P:] = params
        self._consts = cv
        # Per-status kernel input: (status, its family, the _S_* vector), rebuilt when the status changes.
        self._status_inputs: tuple | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the plan and the reference filter (e.g. on arming)."""
        self.reference.reset()
        self._plan = np.zeros((self.config.mpc.horizon, N_INPUTS))
        self._plan_valid = False
        self._next = self.config.mpc.control_horizon  # forces a solve at the first step
        self._built_rho: float | None = None
        self._built_motor: int | None = None
        self._last_status: FailureStatus | None = None

    def set_hold(self, east_m: float, north_m: float, up_m: float, yaw_rad: float) -> None:
        """Hold point: the position and heading that x0 carries (Table 3 x9..x12).

        The commander calls this before every step, mostly with the point already held: that call
        returns after one tuple comparison."""
        args = (east_m, north_m, up_m, yaw_rad)
        if args == self._hold_args:
            return
        vals = np.array(args, dtype=float)
        if not np.all(np.isfinite(vals)):
            raise ValueError("hold point must be finite")
        self._hold_pos = vals[:3]
        self._hold_yaw = float(vals[3])
        self._consts[_C_HOLD:_C_P] = vals
        self._hold_args = args

    def _family(self, status: FailureStatus) -> LPVFamily:
        return self.families[status.motor if status.motor is not None else 1]

    def model_at(self, status: FailureStatus, rho: float) -> LPVPoint:
        return self._family(status).evaluate(rho)

    def _inputs_for(self, status: FailureStatus) -> tuple:
        """(status, family, the kernel's _S_* vector) for ``status``; built when the status changes."""
        fam = self._family(status)
        grid = np.asarray(fam.rho_grid, dtype=float)
        G = grid.size
        if G < 2 or fam.x0.shape != (G, N_DESIGN_STATES) or fam.u0.shape != (G, N_INPUTS):
            raise ValueError(f"LPV family of motor {fam.motor}: needs two or more grid points, x0 (G, 18), u0 (G, 6)")
        sv = np.concatenate([[-1.0 if status.motor is None else float(status.motor - 1), status.power_fraction,
                              float(G)], self.scheduler._available(status), grid, np.ravel(fam.x0),
                             np.ravel(fam.u0)]).astype(float)
        si = (status, fam, sv)
        self._status_inputs = si
        return si

    def update(self, x: np.ndarray, status: FailureStatus = HEALTHY) -> ControlOutput:
        """One control step: measured state x (18,) -> command (see module docstring)."""
        if not self.compiled:
            return self._update_reference(x, status)
        counters = self.counters
        counters.steps += 1
        x = np.asarray(x, dtype=float)
        if x.shape != (N_DESIGN_STATES,):
            raise ValueError(f"state x must have shape ({N_DESIGN_STATES},), got {x.shape}")
        last = self._last_status
        status_changed = status is not last and status != last
        si = self._status_inputs
        if si is None or not (status is si[0] or (not status_changed and last is si[0]) or status == si[0]):
            si = self._inputs_for(status)
        cfg = self.config.mpc
        out = np.empty(_O_SIZE)
        code, rho, clamped = _control_step(x, si[2], self._consts, self.reference._filtered, self._plan, self._next,
                                           self._next >= cfg.control_horizon or status_changed, out)
        u, u_max, u0 = out[_O_U:_O_U + 6], out[_O_UMAX:_O_UMAX + 6], out[_O_U0:_O_U0 + 6]
        dx_ref = out[_O_REF:_O_REF + N_DESIGN_STATES]
        if code == _STEP_PLAN:
            self._last_status = status
            self._next += 1
            return _control_output(u, u_max, u0, rho, clamped, dx_ref, False, False, "plan")
        if code == _STEP_BAD_MEASUREMENT:
            counters.bad_measurements += 1
            counters.fallback_steps += 1
            self._plan_valid = False
            return _control_output(u, u_max, u0, rho, clamped, dx_ref, False, True, "bad measurement")
        self._last_status = status
        solved = False
        fallback = False
        qp_status = "plan"
        if code == _STEP_SOLVE:
            model_rho = rho if cfg.adaptive else 1.0
            if (
                self._built_rho is None
                or self._built_motor != status.motor
                or abs(model_rho - self._built_rho) > self.config.rho_rebuild_tol
            ):
                model = si[1].evaluate(model_rho)
                self.mpc.set_model(model.A, model.B)
                self._built_rho = model_rho
                self._built_motor = status.motor
                counters.rebuilds += 1
            sol = self.mpc._solve_compiled(out[_O_DX:_O_DX + N_DESIGN_STATES], dx_ref, out[_O_LB:_O_LB + 6],
                                           out[_O_UB:_O_UB + 6])
            counters.solves += 1
            qp_status = sol.status
            if sol.ok:
                self._plan = sol.du
                self._plan_valid = True
                self._next = 0
                solved = True
            else:
                counters.qp_failures += 1
                fallback = True
                self._shift_plan_after_failure()
            code = _command(self._plan, self._next, out)
        self._next += 1
        if fallback:
            counters.fallback_steps += 1
        if code == _STEP_PLAN_NONFINITE:
            counters.fallback_steps += 1
            fallback = True
        return _control_output(u, u_max, u0, rho, clamped, dx_ref, solved, fallback, qp_status)

    def _shift_plan_after_failure(self) -> None:
        """Keep the rest of the previous plan (shifted); zeros once it has run out."""
        cfg = self.config.mpc
        if self._plan_valid and self._next < cfg.horizon:
            self._plan = np.vstack([self._plan[self._next :], np.zeros((self._next, N_INPUTS))])
        else:
            self._plan = np.zeros((cfg.horizon, N_INPUTS))
        self._plan_valid = True
        self._next = 0

    def _update_reference(self, x: np.ndarray, status: FailureStatus = HEALTHY) -> ControlOutput:
        """``update`` in numpy (the reference implementation of the kernel path)."""
        self.counters.steps += 1
        x = np.asarray(x, dtype=float)
        n = x[12:18]
        finite = bool(np.all(np.isfinite(x)))
        sched = self.scheduler.schedule(status, np.where(np.isfinite(n), n, 0.0))
        family = self._family(status)
        x0, u0 = family.operating_point(sched.rho)
        if not finite:
            self.counters.bad_measurements += 1
            self.counters.fallback_steps += 1
            self._plan_valid = False
            u = np.clip(u0, 0.0, sched.u_max)
            return ControlOutput(u, sched.u_max, u0, sched.rho, sched.rho_clamped, np.zeros(N_DESIGN_STATES),
                                 False, True, "bad measurement")
        x0[X_DX], x0[X_DY], x0[X_DZ] = self._hold_pos
        x0[X_YAW] = self._hold_yaw
        dx = x - x0
        dx_ref = self.reference.step(dx)

        cfg = self.config.mpc
        status_changed = status != self._last_status
        self._last_status = status
        solved = False
        fallback = False
        qp_status = "plan"
        if self._next >= cfg.control_horizon or status_changed:
            model_rho = sched.rho if cfg.adaptive else 1.0
            if (
                self._built_rho is None
                or self._built_motor != status.motor
                or abs(model_rho - self._built_rho) > self.config.rho_rebuild_tol
            ):
                model = family.evaluate(model_rho)
                self.mpc.set_model(model.A, model.B)
                self._built_rho = model_rho
                self._built_motor = status.motor
                self.counters.rebuilds += 1
            sol = self.mpc.solve(dx, dx_ref, -u0, sched.u_max - u0)
            self.counters.solves += 1
            qp_status = sol.status
            if sol.ok:
                self._plan = sol.du
                self._plan_valid = True
                self._next = 0
                solved = True
            else:
                self.counters.qp_failures += 1
                fallback = True
                self._shift_plan_after_failure()
        du = self._plan[self._next] if self._next < cfg.horizon else np.zeros(N_INPUTS)
        self._next += 1
        if fallback:
            self.counters.fallback_steps += 1
        u = u0 + du
        if not np.all(np.isfinite(u)):
            self.counters.fallback_steps += 1
            fallback = True
            u = u0.copy()
        u = np.clip(u, 0.0, sched.u_max)
        return ControlOutput(u, sched.u_max, u0, sched.rho, sched.rho_clamped, dx_ref, solved, fallback, qp_status)


def _warm_up() -> None:
    """Both kernels once, at import: loads them from the cache (or compiles them) and lets numba match
    plain writable arrays to their signatures, so that no control step pays for it."""
    G = 2
    sv = np.zeros(_S_GRID + G * (1 + N_DESIGN_STATES + N_INPUTS))
    sv[_S_MOTOR], sv[_S_G], sv[_S_GRID:_S_GRID + G] = 0.0, G, (1.0, 2.0)
    cv = np.ones(_C_P + 128)  # any packed-parameter-sized tail: input_limit reads a few entries
    plan = np.zeros((2, N_INPUTS))
    for due in (False, True):
        _control_step(np.zeros(N_DESIGN_STATES), sv, cv, np.zeros(4), plan, 0, due, np.empty(_O_SIZE))
    _command(plan, 0, np.zeros(_O_SIZE))


_warm_up()
