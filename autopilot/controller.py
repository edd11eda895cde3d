"""The adaptive LPV-MPC hover controller (paper Fig. 4): scheduler -> LPV model -> reference
compensation -> condensed MPC -> u = u0(rho) + du, clipped to the time-varying limits.

Implements the controller seam (``autopilot.control.Controller``): ``update(t_s, x, status, u_max)``.

Inputs (every control step, period MpcConfig.dt_s):
    x (18,)        measured Table 3 state (all states measured, as the paper assumes)
    status         FailureStatus (scenario-given, or from the fault detector)
    u_max (6,)     the eq. (14) input limits for that status at the measured rotor speeds, rad/s^2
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

Implementation. The per-step arithmetic is ``autopilot.controller_kernel``'s ``control_step`` and
``command`` (rho of eq. 3 capped at the failure's equilibrium, x0(rho) and u0(rho) of eq. 4, the hold
point, dx, eq. 15 with its saturations and filter, the QP bounds, u = u0 + du clipped): numba kernels by
default, or their numpy reference (``kernels=REFERENCE``, the tests' comparison), one code path here.
This class keeps what is rare or bookkeeping: the status-change test, re-condensing, the QP solve
(``CondensedMpc``), the fallbacks and the counters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot import controller_kernel as ck
from autopilot.control import ControlOutput, HoldPoint
from autopilot.controller_kernel import ControllerKernels
from autopilot.mpc import CondensedMpc, MpcConfig
from autopilot.mpc_kernels import COMPILED as MPC_COMPILED
from autopilot.mpc_kernels import MpcKernels
from autopilot.params import check_tunables, tunable
from autopilot.reference import ReferenceCompensator, ReferenceConfig
from evtol.airframe import Airframe
from evtol.frames import N_DESIGN_STATES, N_INPUTS
from evtol.lpv import LPVFamily, LPVPoint, build_all_families
from evtol.messages import FailureStatus


@dataclass(frozen=True)
class ControllerConfig:
    """Everything tunable in the hover controller: the MPC's settings, eq. (15)'s, and the rebuild tolerance."""

    mpc: MpcConfig = MpcConfig()
    reference: ReferenceConfig = ReferenceConfig()
    #: 0 = every solve, the paper's behaviour; 1e-3 changes A, B by well under 0.1% of their spread.
    rho_rebuild_tol: float = tunable(1e-3, "MPC_RHO_TOL", "", 0.0, 3.0, "Re-condense the QP only when the model's "
                                     "rho moved more than this since the last build (0 = every solve)")

    def __post_init__(self) -> None:
        check_tunables(self)


@dataclass
class ControllerCounters:
    steps: int = 0
    solves: int = 0
    qp_failures: int = 0
    fallback_steps: int = 0
    bad_measurements: int = 0
    rebuilds: int = 0


_new_object = object.__new__
_object_setattr = object.__setattr__


def _control_output(u, u_max, u0, rho, rho_clamped, dx_ref, solved, fallback, qp_status,
                    solve_failed=False) -> ControlOutput:
    """ControlOutput(...) without the frozen dataclass __init__ (ten object.__setattr__ calls, about 1 us
    of a 4 us step): the same instance, its __dict__ set in one call (ControlOutput has no __post_init__)."""
    out = _new_object(ControlOutput)
    _object_setattr(out, "__dict__", {"u": u, "u_max": u_max, "u0": u0, "rho": rho, "rho_clamped": rho_clamped,
                                      "dx_ref": dx_ref, "solved": solved, "fallback": fallback,
                                      "qp_status": qp_status, "solve_failed": solve_failed})
    return out


class HoverController:
    """Adaptive (or conventional) LPV-MPC hover controller; an ``autopilot.control.Controller``.

    ``kernels``: the per-step arithmetic, ``controller_kernel.COMPILED`` (default) or ``REFERENCE`` (numpy);
    the MPC's QP kernels are chosen with ``mpc_kernels`` the same way.
    """

    def __init__(
        self,
        airframe: Airframe,
        config: ControllerConfig | None = None,
        families: dict[int, LPVFamily] | None = None,
        *,
        kernels: ControllerKernels = ck.COMPILED,
        mpc_kernels: MpcKernels = MPC_COMPILED,
    ) -> None:
        self.config = config or ControllerConfig()
        self.airframe = airframe
        self.kernels = kernels
        dt = self.config.mpc.dt_s
        self.families = families if families is not None else build_all_families(airframe, dt)
        if any(abs(f.dt_s - dt) > 1e-15 for f in self.families.values()):
            raise ValueError("LPV families must be discretized at the MPC step")
        self.reference = ReferenceCompensator(self.config.reference, dt)
        self.mpc = CondensedMpc(self.config.mpc, kernels=mpc_kernels)
        self.counters = ControllerCounters()
        self._hold: HoldPoint | None = None  # set_hold's last accepted point
        rc = self.config.reference
        cv = np.empty(ck.C_SIZE)
        cv[ck.C_NH] = airframe.hover_speed_rad_s
        cv[ck.C_A16:ck.C_HOLD] = (rc.a16, rc.a22, rc.a24, rc.a31, rc.a33, rc.a45, self.reference.alpha,
                                  rc.dx_speed_max_m_s, rc.dx_angle_max_rad, rc.rate_ref_max_rad_s, rc.vz_ref_max_m_s)
        cv[ck.C_HOLD:] = 0.0  # the hold point (set_hold writes it)
        self._consts = cv
        # Per-status kernel input: (status, its family, the S_* vector), rebuilt when the status changes.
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

    def set_hold(self, hold: HoldPoint) -> None:
        """Hold point: the position and heading that x0 carries (Table 3 x10..x12, x9).

        The commander calls this before every step, mostly with the point already held: that call
        returns after one tuple comparison."""
        if hold == self._hold:
            return
        vals = np.array(hold, dtype=float)
        if vals.shape != (4,) or not np.all(np.isfinite(vals)):
            raise ValueError(f"hold point must be 4 finite numbers (east, north, up, yaw), got {hold!r}")
        self._consts[ck.C_HOLD:] = vals
        self._hold = HoldPoint(*hold)

    @property
    def hold(self) -> HoldPoint:
        """The point held now (zeros until ``set_hold``)."""
        return self._hold if self._hold is not None else HoldPoint(0.0, 0.0, 0.0, 0.0)

    def parameter_values(self) -> dict[str, float]:
        """The MAVLink parameters this controller uses, name -> the value it uses (its configuration)."""
        return controller_parameter_values(self.config)

    def _family(self, status: FailureStatus) -> LPVFamily:
        return self.families[status.motor if status.motor is not None else 1]

    def model_at(self, status: FailureStatus, rho: float) -> LPVPoint:
        return self._family(status).evaluate(rho)

    def _inputs_for(self, status: FailureStatus) -> tuple:
        """(status, family, the kernel's S_* vector) for ``status``; built when the status changes."""
        fam = self._family(status)
        grid = np.asarray(fam.rho_grid, dtype=float)
        G = grid.size
        if G < 2 or fam.x0.shape != (G, N_DESIGN_STATES) or fam.u0.shape != (G, N_INPUTS):
            raise ValueError(f"LPV family of motor {fam.motor}: needs two or more grid points, x0 (G, 18), u0 (G, 6)")
        sv = np.concatenate([[-1.0 if status.motor is None else float(status.motor - 1), status.power_fraction,
                              float(G)], grid, np.ravel(fam.x0), np.ravel(fam.u0)]).astype(float)
        si = (status, fam, sv)
        self._status_inputs = si
        return si

    def update(self, t_s: float, x: np.ndarray, status: FailureStatus, u_max: np.ndarray) -> ControlOutput:
        """One control step: measured state x (18,), status, limits u_max (6,) -> command (module docstring)."""
        counters = self.counters
        counters.steps += 1
        x = np.asarray(x, dtype=float)
        if x.shape != (N_DESIGN_STATES,):
            raise ValueError(f"state x must have shape ({N_DESIGN_STATES},), got {x.shape}")
        u_max = np.asarray(u_max, dtype=float)
        if u_max.shape != (N_INPUTS,):
            raise ValueError(f"u_max must have shape ({N_INPUTS},), got {u_max.shape}")
        last = self._last_status
        status_changed = status is not last and status != last
        si = self._status_inputs
        if si is None or not (status is si[0] or (not status_changed and last is si[0]) or status == si[0]):
            si = self._inputs_for(status)
        cfg = self.config.mpc
        kern = self.kernels
        out = np.empty(ck.O_SIZE)
        code, rho, clamped = kern.control_step(x, u_max, si[2], self._consts, self.reference.state, self._plan,
                                               self._next, self._next >= cfg.control_horizon or status_changed, out)
        u, u_max, u0 = out[ck.O_U:ck.O_U + 6], out[ck.O_UMAX:ck.O_UMAX + 6], out[ck.O_U0:ck.O_U0 + 6]
        dx_ref = out[ck.O_REF:ck.O_REF + N_DESIGN_STATES]
        if code == ck.STEP_PLAN:
            self._last_status = status
            self._next += 1
            return _control_output(u, u_max, u0, rho, clamped, dx_ref, False, False, "plan")
        if code == ck.STEP_BAD_MEASUREMENT:
            counters.bad_measurements += 1
            counters.fallback_steps += 1
            self._plan_valid = False
            return _control_output(u, u_max, u0, rho, clamped, dx_ref, False, True, "bad measurement")
        self._last_status = status
        solved = False
        fallback = False
        failed = False
        qp_status = "plan"
        if code == ck.STEP_SOLVE:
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
            sol = self.mpc.solve(out[ck.O_DX:ck.O_DX + N_DESIGN_STATES], dx_ref, out[ck.O_LB:ck.O_LB + 6],
                                 out[ck.O_UB:ck.O_UB + 6])
            counters.solves += 1
            qp_status = sol.status
            if sol.ok:
                self._plan = sol.du
                self._plan_valid = True
                self._next = 0
                solved = True
            else:
                counters.qp_failures += 1
                fallback = failed = True
                self._shift_plan_after_failure()
            code = kern.command(self._plan, self._next, out)
        self._next += 1
        if fallback:
            counters.fallback_steps += 1
        if code == ck.STEP_PLAN_NONFINITE:
            counters.fallback_steps += 1
            fallback = True
        return _control_output(u, u_max, u0, rho, clamped, dx_ref, solved, fallback, qp_status, failed)

    def _shift_plan_after_failure(self) -> None:
        """Keep the rest of the previous plan (shifted); zeros once it has run out."""
        cfg = self.config.mpc
        if self._plan_valid and self._next < cfg.horizon:
            self._plan = np.vstack([self._plan[self._next :], np.zeros((self._next, N_INPUTS))])
        else:
            self._plan = np.zeros((cfg.horizon, N_INPUTS))
        self._plan_valid = True
        self._next = 0


def controller_parameter_values(config: ControllerConfig) -> dict[str, float]:
    """Parameter name -> value that a ControllerConfig carries (MPC_*, RC_*)."""
    from autopilot.config import controller_values

    return controller_values(config)
