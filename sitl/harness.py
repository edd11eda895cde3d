"""In-process closed loop: plant core and autopilot core wired directly, no sockets.

Same physics code and same flight-control code as the two processes; only the transport differs.
The failure status is the scenario's (the paper assumes the failure known) unless a detector is
given. Time series are recorded every step; ``metrics`` computes the paper's Table 5 numbers.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

import numpy as np

from autopilot.controller import HoverController
from evtol.airframe import Airframe
from evtol.lpv import LPVFamily
from evtol.messages import HEALTHY, FailureStatus
from sitl.metrics import RunResult, metrics  # noqa: F401  (re-exported)
from sitl.plant_core import EscTelemetry, LpvPlant, NonlinearPlant, PlantConfig
from sitl.scenario import Scenario


def scenario_status(scenario: Scenario, t_s: float) -> FailureStatus:
    """The known failure status at t_s (the paper's assumption, before fault detection)."""
    active = [f for f in scenario.failures if f.at_s <= t_s]
    if not active:
        return HEALTHY
    f = active[-1]
    return FailureStatus(f.motor, f.power)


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


class StatusSource(Protocol):
    """Where the controller's FailureStatus comes from (the fault detector implements this).

    ``update`` is called once per step, before the controller, with the simulated time, the command
    sent on the previous step (6,) and the ESC telemetry of the step just taken (None at k = 0).
    """

    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry: EscTelemetry | None) -> FailureStatus: ...


def run_closed_loop(
    scenario: Scenario,
    controller: HoverController,
    plant_airframe: Airframe,
    *,
    plant: str = "nonlinear",
    duration_s: float | None = None,
    controller_name: str = "ampc",
    status_source: StatusSource | None = None,
    plant_config: dict | None = None,
) -> RunResult:
    """Run the scenario for duration_s (default: the scenario's) and record everything.

    ``status_source`` None uses the scenario's known failure (the paper's assumption); otherwise
    it is asked every step (a fault detector). ``plant_config`` adds PlantConfig fields (noise, seed).
    """
    dur = scenario.duration_s if duration_s is None else duration_s
    fam = controller.families.get(scenario.failures[0].motor) if (plant == "lpv" and scenario.failures) else None
    if plant == "lpv" and plant_airframe is not controller.airframe:
        fam = None
    pl = make_plant(scenario, plant_airframe, plant, fam, **(plant_config or {}))
    dt = pl.config.dt_s
    K = int(round(dur / dt))
    t = np.arange(K + 1) * dt
    X = np.empty((K + 1, 18))
    U = np.empty((K + 1, 6))
    UMT = np.empty((K + 1, 6))
    UMC = np.empty((K + 1, 6))
    P = np.empty((K + 1, 6))
    RHO = np.empty(K + 1)
    REF = np.empty((K + 1, 4))
    solve_s = []
    step_s = np.empty(K + 1)
    ph = plant_airframe.hover_power_W
    Ip = plant_airframe.rotor_spin_kg_m2
    perf = time.perf_counter
    statuses = []
    wall0 = perf()
    u_prev = np.full(6, plant_airframe.hover_input_rad_s2)
    telem = None
    for k in range(K + 1):
        x = pl.design_state()
        if status_source is None:
            status = scenario_status(scenario, k * dt)
        else:
            status = status_source.update(k * dt, u_prev, telem)
        statuses.append(status)
        t0 = perf()
        out = controller.update(x, status)
        t1 = perf()
        step_s[k] = t1 - t0
        if out.solved or out.qp_status not in ("plan",):
            solve_s.append(t1 - t0)
        X[k] = x
        U[k] = out.u
        UMT[k] = pl.input_limit()
        UMC[k] = out.u_max
        RHO[k] = out.rho
        REF[k] = out.dx_ref[2:6]
        if k < K:
            pl.step(out.u)
            u_prev = out.u
            telem = pl.telemetry()
            P[k] = 100.0 * Ip * telem.u_applied_rad_s2 * x[12:18] / ph
        else:
            P[k] = P[k - 1] if k > 0 else 100.0
    wall = perf() - wall0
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
        qp_failures=controller.counters.qp_failures,
        fallback_steps=controller.counters.fallback_steps,
        statuses=tuple(statuses),
    )


