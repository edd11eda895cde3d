"""In-process closed loop: plant core and autopilot core wired directly, no sockets.

Same physics code and same flight-control code as the two processes; only the transport differs.
The failure status is the scenario's (the paper assumes the failure known) unless a detector is
given. Time series are recorded every step; ``metrics`` computes the paper's Table 5 numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from autopilot.controller import HoverController
from autopilot.scheduler import HEALTHY, FailureStatus
from evtol.airframe import Airframe
from evtol.lpv import LPVFamily
from sitl.plant_core import EscTelemetry, LpvPlant, NonlinearPlant, PlantConfig
from sitl.scenario import Scenario

# Settling band for settle_time_s: every rigid-body velocity inside it from then on.
SETTLE_SPEED_M_S = 0.02
SETTLE_RATE_DEG_S = 0.2
RECOVERY_MAX_SETTLE_S = 10.0
RECOVERY_MAX_ALT_LOSS_M = 1.0
RECOVERY_MAX_TILT_DEG = 15.0


@dataclass(frozen=True)
class RunResult:
    """Recorded time series of a closed-loop run. Row k is the state at t_s[k] and the command
    applied from t_s[k] to t_s[k+1]. Shapes: t_s (K,), x (K, 18), u (K, 6), u_max_true (K, 6),
    u_max_ctrl (K, 6), power_pct (K, 6), rho (K,), ref (K, 4) for x3..x6, solve_s (S,) wall time
    of each step that solved a QP.
    """

    case: str
    controller: str
    plant: str
    dt_s: float
    t_s: np.ndarray
    x: np.ndarray
    u: np.ndarray
    u_max_true: np.ndarray
    u_max_ctrl: np.ndarray
    power_pct: np.ndarray
    rho: np.ndarray
    ref: np.ndarray
    solve_s: np.ndarray
    step_s: np.ndarray
    wall_s: float
    qp_failures: int
    fallback_steps: int
    statuses: tuple[FailureStatus, ...] = ()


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


def _settle_time(t: np.ndarray, x: np.ndarray) -> float:
    speed_ok = np.all(np.abs(x[:, 0:3]) <= SETTLE_SPEED_M_S, axis=1)
    rate_ok = np.all(np.abs(np.degrees(x[:, 3:6])) <= SETTLE_RATE_DEG_S, axis=1)
    ok = speed_ok & rate_ok
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return 0.0 if bad.size == 0 else float(t[bad[-1] + 1])


def metrics(r: RunResult) -> dict:
    """The paper's Table 5 metrics plus recovery figures (JSON-able)."""
    x = r.x
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    rmse = {
        "vx_m_s": rms(x[:, 0]),
        "vy_m_s": rms(x[:, 1]),
        "vz_m_s": rms(x[:, 2]),
        "pitch_rate_deg_s": rms(np.degrees(x[:, 3])),
        "roll_rate_deg_s": rms(np.degrees(x[:, 4])),
        "yaw_rate_deg_s": rms(np.degrees(x[:, 5])),
    }
    rmse["sum"] = float(sum(rmse.values()))
    peak_idx = np.unravel_index(np.argmax(r.power_pct), r.power_pct.shape)
    alt = x[:, 11]
    settle = _settle_time(r.t_s, x)
    alt_loss = float(max(0.0, alt[0] - alt.min()))
    max_tilt = float(np.degrees(np.max(np.abs(x[:, 6:8]))))
    violation = float(max(np.max(-r.u), np.max(r.u - r.u_max_true), 0.0))
    finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(r.u)))
    recovered = bool(
        finite
        and settle <= RECOVERY_MAX_SETTLE_S
        and alt_loss <= RECOVERY_MAX_ALT_LOSS_M
        and max_tilt <= RECOVERY_MAX_TILT_DEG
    )
    solve_ms = 1e3 * r.solve_s if r.solve_s.size else np.array([math.nan])
    sim_s = float(r.t_s[-1])
    return {
        "case": r.case,
        "controller": r.controller,
        "plant": r.plant,
        "sim_s": sim_s,
        "wall_s": r.wall_s,
        "realtime_factor": sim_s / r.wall_s if r.wall_s > 0 else math.inf,
        "rmse": rmse,
        "peak_motor_power_pct": float(r.power_pct[peak_idx]),
        "peak_power_motor": int(peak_idx[1]) + 1,
        "max_abs_vx_m_s": float(np.max(np.abs(x[:, 0]))),
        "max_abs_vy_m_s": float(np.max(np.abs(x[:, 1]))),
        "max_abs_vz_m_s": float(np.max(np.abs(x[:, 2]))),
        "max_abs_yaw_deg": float(np.degrees(np.max(np.abs(x[:, 8])))),
        "max_tilt_deg": max_tilt,
        "altitude_loss_m": alt_loss,
        "final_altitude_error_m": float(alt[-1] - alt[0]),
        "settle_time_s": settle if math.isfinite(settle) else None,
        "settle_band": {"speed_m_s": SETTLE_SPEED_M_S, "rate_deg_s": SETTLE_RATE_DEG_S},
        "recovered": recovered,
        "input_limit_violation_rad_s2": violation,
        "qp_failures": r.qp_failures,
        "fallback_steps": r.fallback_steps,
        "solve_ms": {
            "median": float(np.median(solve_ms)),
            "p99": float(np.percentile(solve_ms, 99)),
            "count": int(r.solve_s.size),
        },
        "final_rotor_speeds_rad_s": x[-1, 12:18].tolist(),
    }
