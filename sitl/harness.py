"""In-process closed loop: the plant core and the flight core (autopilot.core.FlightCore) wired directly.

Same physics code and the same flight software step as the two processes; only the transport differs:
each step the plant's ESC report (``NonlinearPlant.telemetry``) and its state, with the rotor speeds as the
ESCs report them, go into ``FlightCore.step``, and the commands it returns go into ``plant.step``. The
failure status is the scenario's (the paper assumes the failure known, ``KnownFailure``) unless a fault
detector is given. Time series are recorded every step; ``metrics`` computes the paper's Table 5 numbers.
"""

from __future__ import annotations

import math
import time

import numpy as np

from autopilot.control import Controller, ControllerContext, ControlOutput, make_controller
from autopilot.core import FlightCore, StatusSource
from evtol.airframe import Airframe
from evtol.frames import X_ROTOR
from evtol.lpv import LPVFamily
from evtol.messages import ELECTRICAL_EVERY, HEALTHY, STEP_S, EscTelemetry, FailureStatus
from sitl.battery import run_summary
from sitl.metrics import RunResult, metrics  # noqa: F401  (re-exported)
from sitl.plant_core import LpvPlant, NonlinearPlant, PlantConfig
from sitl.scenario import Scenario


def scenario_status(scenario: Scenario, t_s: float) -> FailureStatus:
    """The known failure status at t_s (the paper's assumption, before fault detection)."""
    active = [f for f in scenario.failures if f.at_s <= t_s]
    if not active:
        return HEALTHY
    f = active[-1]
    return FailureStatus(f.motor, f.power)


class KnownFailure:
    """The paper's assumption as a ``StatusSource``: the scenario's failure is known from its start time on.

    No events (nothing was detected); the estimate is the status itself."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.last_events: tuple = ()
        self._starts = sorted({f.at_s for f in scenario.failures})
        self.reset()

    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry: EscTelemetry | None) -> FailureStatus:
        if not (self._from_s <= t_s < self._until_s):  # the status changes only when a failure starts
            self._status = scenario_status(self.scenario, t_s)
            self._from_s = max((a for a in self._starts if a <= t_s), default=-math.inf)
            self._until_s = min((a for a in self._starts if a > t_s), default=math.inf)
        return self._status

    def reset(self) -> None:
        self._status = HEALTHY
        self._from_s, self._until_s = math.inf, -math.inf  # nothing cached

    @property
    def estimate(self) -> FailureStatus:
        return self._status


def make_plant(scenario: Scenario, airframe: Airframe, kind: str = "nonlinear", family: LPVFamily | None = None,
               **extra):
    """The plant of a scenario: its failures and initial body rates; ``extra`` adds PlantConfig fields."""
    cfg = PlantConfig(
        airframe=airframe,
        failures=scenario.failures,
        pitch_rate_rad_s=math.radians(scenario.pitch_rate_deg_s),
        roll_rate_rad_s=math.radians(scenario.roll_rate_deg_s),
        **extra,
    )
    if kind == "nonlinear":
        return NonlinearPlant(cfg)
    if kind == "lpv":
        return LpvPlant(cfg, family)
    raise ValueError(f"unknown plant {kind!r}; valid: nonlinear, lpv")


def flight_core(airframe: Airframe, controller: Controller | str, status_source: StatusSource | None = None,
                scenario: Scenario | None = None, params: dict | None = None) -> FlightCore:
    """A FlightCore for an in-process run: ``controller`` an instance or a spec (``autopilot.control``),
    ``status_source`` None = the scenario's known failure."""
    if isinstance(controller, str):
        controller = make_controller(controller, ControllerContext(airframe, params or {}))
    if status_source is None:
        if scenario is None:
            raise ValueError("give a status_source or the scenario whose failure is known")
        status_source = KnownFailure(scenario)
    return FlightCore(airframe, controller, status_source)


def run_closed_loop(
    scenario: Scenario,
    controller: Controller | FlightCore,
    plant_airframe: Airframe,
    *,
    plant: str = "nonlinear",
    duration_s: float | None = None,
    controller_name: str = "ampc",
    status_source: StatusSource | None = None,
    plant_config: dict | None = None,
    airframe: Airframe | None = None,
) -> RunResult:
    """Run the scenario for duration_s (default: the scenario's) and record everything.

    ``controller`` is a Controller (a FlightCore is built around it with the autopilot's ``airframe``,
    default the plant's, and ``status_source``: None uses the scenario's known failure, the paper's
    assumption, otherwise e.g. a fault detector) or a ready FlightCore. ``plant_config`` adds PlantConfig
    fields (noise, seed).
    """
    if isinstance(controller, FlightCore):
        core = controller
    else:
        core = FlightCore(airframe or plant_airframe, controller,
                          status_source if status_source is not None else KnownFailure(scenario))
    dur = scenario.duration_s if duration_s is None else duration_s
    fam = None
    families = getattr(core.controller, "families", None)
    if plant == "lpv" and scenario.failures and core.airframe is plant_airframe and isinstance(families, dict):
        fam = families.get(scenario.failures[0].motor)
    pl = make_plant(scenario, plant_airframe, plant, fam, **(plant_config or {}))
    dt = pl.config.dt_s
    if abs(dt - STEP_S) > 1e-15:
        raise ValueError(f"the flight core steps at {STEP_S} s; the plant at {dt} s")
    K = int(round(dur / dt))
    t = np.arange(K + 1) * dt
    X = np.empty((K + 1, 18))
    U = np.empty((K + 1, 6))
    UMT = np.empty((K + 1, 6))
    UMC = np.empty((K + 1, 6))
    P = np.empty((K + 1, 6))
    RHO = np.empty(K + 1)
    REF = np.empty((K + 1, 4))
    PEL = np.empty(K + 1)
    soc_start = pl.battery.soc
    solve_s = []
    step_s = np.empty(K + 1)
    ph = plant_airframe.hover_power_W
    Ip = plant_airframe.rotor_spin_kg_m2
    perf = time.perf_counter
    statuses = []
    nan4 = np.full(4, np.nan)
    wall0 = perf()
    step = core.step
    for k in range(K + 1):
        x = pl.design_state()
        X[k] = x  # the true state is recorded; the flight core gets the rotor speeds as the ESCs report them
        esc = pl.telemetry()
        x[X_ROTOR] = esc.rotor_speed_rad_s  # (the same values without noise)
        electrical = pl.electrical() if k % ELECTRICAL_EVERY == 0 else None  # the ESCs' 10 Hz supply report
        t0 = perf()
        out = step(k * dt, x, esc, electrical)
        t1 = perf()
        step_s[k] = t1 - t0
        statuses.append(out.status)
        ctrl: ControlOutput | None = out.control
        if ctrl is not None and (ctrl.solved or ctrl.qp_status not in ("plan",)):
            solve_s.append(t1 - t0)
        U[k] = out.u
        if ctrl is not None:
            UMC[k] = ctrl.u_max if ctrl.u_max is not None else out.u_max
            RHO[k] = ctrl.rho
            REF[k] = ctrl.dx_ref[2:6] if ctrl.dx_ref is not None else nan4
        else:
            UMC[k] = np.nan
            RHO[k] = np.nan
            REF[k] = nan4
        if k < K:
            pl.step(out.u)
            n_apply, u_max_true, u_applied = pl.applied()  # at the step's start: the true u_max then
            UMT[k] = u_max_true
            P[k] = 100.0 * Ip * u_applied * n_apply / ph
            PEL[k] = pl.electrical_power_W
        else:
            UMT[k] = pl.input_limit()
            P[k] = P[k - 1] if k > 0 else 100.0
            PEL[k] = PEL[k - 1] if k > 0 else 0.0
    wall = perf() - wall0
    c = core.counters
    return RunResult(
        case=scenario.name,
        controller=controller_name,
        plant=plant,
        dt_s=dt,
        t_s=t,
        x=X,
        u=U,
        u_max_true=UMT,
        u_max_ctrl=UMC,
        power_pct=P,
        rho=RHO,
        ref=REF,
        solve_s=np.asarray(solve_s),
        step_s=step_s,
        wall_s=wall,
        qp_failures=c.qp_failures,
        fallback_steps=c.fallback_steps,
        statuses=tuple(statuses),
        electrical_power_W=PEL,
        battery=run_summary(pl.battery, soc_start),
        hover_speed_rad_s=plant_airframe.hover_speed_rad_s,
    )
