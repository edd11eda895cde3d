"""Run results and the paper's metrics (Table 5 RMSE, recovery), shared by the harness and the plant process.

No autopilot import here: the plant process computes its metrics with this module alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evtol.frames import X_DZ, X_PITCH, X_PITCH_RATE, X_ROLL, X_ROTOR, X_VX, X_VY, X_VZ, X_YAW, X_YAW_RATE
from evtol.metrics import table5_rmse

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
    statuses: tuple = ()  # FailureStatus per step (harness runs)
    #: Electrical power the battery delivered over each step, W (K,), and the pack at the start and the end.
    electrical_power_W: np.ndarray | None = None
    battery: dict | None = None  # sitl.battery.run_summary
    #: The airframe's hover speed n_h, rad/s: motor power by the paper's eq. (10), 100 (n / n_h)^3 % of hover.
    hover_speed_rad_s: float | None = None


def _settle_time(t: np.ndarray, x: np.ndarray) -> float:
    speed_ok = np.all(np.abs(x[:, X_VX:X_VZ + 1]) <= SETTLE_SPEED_M_S, axis=1)
    rate_ok = np.all(np.abs(np.degrees(x[:, X_PITCH_RATE:X_YAW_RATE + 1])) <= SETTLE_RATE_DEG_S, axis=1)
    ok = speed_ok & rate_ok
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return 0.0 if bad.size == 0 else float(t[bad[-1] + 1])


#: The window at the end of a run over which the hover power "after the failure" is averaged, s.
ENERGY_AFTER_WINDOW_S = 2.0


HOVERING_MIN_FRACTION = 0.5  # end power below half the healthy hover power: not hovering (landed)


def energy_metrics(r: RunResult) -> dict | None:
    """Energy and hover endurance of a run (docs/results.md): the pack's energy used; the electrical hover
    power before the failure (the healthy trim: six rotors at hover power / motor efficiency) and after it
    (the mean over the run's last ``ENERGY_AFTER_WINDOW_S``); the hover endurance each leaves (energy left /
    power drawn from the cells, to an empty pack, no reserve), and the endurance the failure cost (what a
    healthy hover would have left at the end of the run minus what is left). A run that ends below
    ``HOVERING_MIN_FRACTION`` of the hover power (landed) has None for the after-figures."""
    if r.electrical_power_W is None or r.battery is None:
        return None
    p = np.asarray(r.electrical_power_W, dtype=float)
    b = r.battery
    k = max(1, int(round(ENERGY_AFTER_WINDOW_S / r.dt_s)))
    before = float(b["hover_power_W"])
    after = float(np.mean(p[-k:]))
    left0 = float(b["energy_left_start_Wh"])
    left1 = float(b["energy_left_end_Wh"])
    t_run = float(r.t_s[-1])
    # Not hovering at the end (landed, disarmed): no hover power, so no endurance to compare (None, not inf).
    hovering = before > 0 and after > HOVERING_MIN_FRACTION * before
    # Endurance: the energy the cells hold over the power drawn from them (the terminal power x OCV / V).
    cells0 = float(b["hover_cell_power_W"])
    cells1 = after * float(b["cell_to_terminal_end"])
    end0 = 60.0 * left0 / cells0 if before > 0 else None  # min
    end1 = 60.0 * left1 / cells1 if hovering else None
    lost = end0 - t_run / 60.0 - end1 if (end0 is not None and end1 is not None) else None
    return {"energy_used_Wh": float(b["energy_used_Wh"]), "battery_energy_Wh": float(b["energy_Wh"]),
            "soc_start": float(b["soc_start"]), "soc_end": float(b["soc_end"]),
            "hover_power_before_kW": before / 1e3, "hover_power_after_kW": after / 1e3,
            "hover_power_increase_pct": 100.0 * (after / before - 1.0) if hovering else None,
            "endurance_before_min": end0, "endurance_after_min": end1,
            "endurance_lost_min": lost}


def _eq10_peak(r: RunResult) -> dict:
    """Peak motor power as the paper defines it, eq. (10): P = C_p rho_p n^3 D^5, i.e. the power the rotor absorbs
    at its speed, 100 (n / n_h)^3 % of hover power (our shaft power I_p u n differs from it while a rotor
    accelerates, and reads the assumed 200% cap whenever a rotor saturates at or above hover speed)."""
    if not r.hover_speed_rad_s:
        return {"peak_motor_power_eq10_pct": None, "peak_power_eq10_motor": None}
    pct = 100.0 * (np.asarray(r.x[:, X_ROTOR], dtype=float) / r.hover_speed_rad_s) ** 3
    k, i = np.unravel_index(np.argmax(pct), pct.shape)
    return {"peak_motor_power_eq10_pct": float(pct[k, i]), "peak_power_eq10_motor": int(i) + 1}


def metrics(r: RunResult) -> dict:
    """The paper's Table 5 metrics plus recovery figures (JSON-able)."""
    x = r.x
    rmse = table5_rmse(x)
    peak_idx = np.unravel_index(np.argmax(r.power_pct), r.power_pct.shape)
    alt = x[:, X_DZ]
    settle = _settle_time(r.t_s, x)
    alt_loss = float(max(0.0, alt[0] - alt.min()))
    max_tilt = float(np.degrees(np.max(np.abs(x[:, X_ROLL:X_PITCH + 1]))))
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
        **_eq10_peak(r),
        "max_abs_vx_m_s": float(np.max(np.abs(x[:, X_VX]))),
        "max_abs_vy_m_s": float(np.max(np.abs(x[:, X_VY]))),
        "max_abs_vz_m_s": float(np.max(np.abs(x[:, X_VZ]))),
        "max_abs_yaw_deg": float(np.degrees(np.max(np.abs(x[:, X_YAW])))),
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
        "final_rotor_speeds_rad_s": x[-1, X_ROTOR].tolist(),
        "energy": energy_metrics(r),
    }
