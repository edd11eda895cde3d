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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot.mpc import CondensedMpc, MpcConfig
from autopilot.reference import ReferenceCompensator, ReferenceConfig
from autopilot.scheduler import HEALTHY, FailureStatus, RhoScheduler
from evtol.airframe import Airframe
from evtol.frames import N_DESIGN_STATES, N_INPUTS, X_DX, X_DY, X_DZ, X_YAW
from evtol.lpv import LPVFamily, LPVPoint, build_all_families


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


class HoverController:
    """Adaptive (or conventional) LPV-MPC hover controller. See the module docstring."""

    def __init__(
        self,
        airframe: Airframe,
        config: ControllerConfig | None = None,
        families: dict[int, LPVFamily] | None = None,
    ) -> None:
        self.config = config or ControllerConfig()
        self.airframe = airframe
        dt = self.config.mpc.dt_s
        self.families = families if families is not None else build_all_families(airframe, dt)
        if any(abs(f.dt_s - dt) > 1e-15 for f in self.families.values()):
            raise ValueError("LPV families must be discretized at the MPC step")
        self.scheduler = RhoScheduler(airframe)
        self.reference = ReferenceCompensator(self.config.reference, dt)
        self.mpc = CondensedMpc(self.config.mpc)
        self.counters = ControllerCounters()
        self._hold_pos = np.zeros(3)  # x10..x12 hold point (east, north, up), m
        self._hold_yaw = 0.0  # x9 hold heading, rad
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
        """Hold point: the position and heading that x0 carries (Table 3 x9..x12)."""
        vals = np.array([east_m, north_m, up_m, yaw_rad], dtype=float)
        if not np.all(np.isfinite(vals)):
            raise ValueError("hold point must be finite")
        self._hold_pos = vals[:3]
        self._hold_yaw = float(vals[3])

    def _family(self, status: FailureStatus) -> LPVFamily:
        return self.families[status.motor if status.motor is not None else 1]

    def model_at(self, status: FailureStatus, rho: float) -> LPVPoint:
        return self._family(status).evaluate(rho)

    def update(self, x: np.ndarray, status: FailureStatus = HEALTHY) -> ControlOutput:
        """One control step: measured state x (18,) -> command (see module docstring)."""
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
                # Keep the rest of the previous plan (shifted); zeros once it has run out.
                if self._plan_valid and self._next < cfg.horizon:
                    self._plan = np.vstack([self._plan[self._next :], np.zeros((self._next, N_INPUTS))])
                else:
                    self._plan = np.zeros((cfg.horizon, N_INPUTS))
                self._plan_valid = True
                self._next = 0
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
