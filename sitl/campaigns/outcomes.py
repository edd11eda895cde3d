"""What happened in a run, in words: recovered, yaw-spin, survived, lost (or failed: the run itself raised).

The criteria (docs/campaigns.md says the same, with the reasons):

- **survived**: the state stayed finite; the altitude loss stayed within ``SURVIVE_MAX_ALT_LOSS_M`` (the runs
  start in hover with no ground below, so this bound stands in for ground contact from a hover at that height);
  the tilt within ``SURVIVE_MAX_TILT_DEG``; the horizontal position within ``SURVIVE_MAX_DRIFT_M`` of where the
  failure found it; and over the last ``FINAL_WINDOW_S`` of the run the vertical speed stayed within
  ``SURVIVE_MAX_FINAL_VZ_M_S`` (not still falling or climbing away).
- **recovered**: survived and settled as ``sitl.metrics`` defines ``recovered`` (every body velocity and rate
  inside the settling band from some time <= 10 s on, altitude loss <= 1 m, tilt <= 15 deg).
- **yaw-spin**: survived, not recovered, but everything except the yaw settled as for *recovered* (the three
  velocities and the pitch and roll rates inside the band by 10 s, altitude loss <= 1 m, tilt <= 15 deg) while
  the yaw rate at the end is outside the band: the aircraft is saved and the yaw given up, as after a total
  loss of a motor of this layout (DESIGN.md section 4).
- **lost**: not survived.

``outcome`` is the first that holds of: recovered, yaw-spin, survived, lost. ``SEVERITY`` orders them (and
``failed``) from the worst.
"""

from __future__ import annotations

import math

import numpy as np

from evtol.frames import X_DX, X_DY, X_DZ, X_PITCH, X_PITCH_RATE, X_ROLL, X_ROLL_RATE, X_VX, X_VZ, X_YAW_RATE
from sitl.metrics import (
    RECOVERY_MAX_ALT_LOSS_M,
    RECOVERY_MAX_SETTLE_S,
    RECOVERY_MAX_TILT_DEG,
    SETTLE_RATE_DEG_S,
    SETTLE_SPEED_M_S,
)

SURVIVE_MAX_ALT_LOSS_M = 5.0
SURVIVE_MAX_TILT_DEG = 30.0
SURVIVE_MAX_DRIFT_M = 5.0
SURVIVE_MAX_FINAL_VZ_M_S = 0.5
FINAL_WINDOW_S = 1.0

OUTCOMES = ("recovered", "yaw-spin", "survived", "lost", "failed")
#: Worst first: a failed run, then lost, survived, yaw-spin, recovered.
SEVERITY = {"failed": 0, "lost": 1, "survived": 2, "yaw-spin": 3, "recovered": 4}


def settle_time_without_yaw_s(t_s: np.ndarray, x: np.ndarray) -> float:
    """Time from which the three body velocities and the pitch and roll rates stay inside the settling band
    (``sitl.metrics``' band), s; inf when they are outside it at the end. Shapes: t_s (K,), x (K, 18)."""
    speed_ok = np.all(np.abs(x[:, X_VX:X_VZ + 1]) <= SETTLE_SPEED_M_S, axis=1)
    rate_ok = np.all(np.abs(np.degrees(x[:, X_PITCH_RATE:X_ROLL_RATE + 1])) <= SETTLE_RATE_DEG_S, axis=1)
    ok = speed_ok & rate_ok
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return 0.0 if bad.size == 0 else float(t_s[bad[-1] + 1])


def outcome_metrics(t_s: np.ndarray, x: np.ndarray) -> dict:
    """The figures the outcome is decided on, beyond ``sitl.metrics``: horizontal drift, the vertical speed
    over the final window, the settling time without yaw and the final yaw rate. JSON-able."""
    finite = bool(np.all(np.isfinite(x)))
    drift = np.hypot(x[:, X_DX] - x[0, X_DX], x[:, X_DY] - x[0, X_DY])
    dt = float(t_s[1] - t_s[0]) if t_s.size > 1 else 1.0
    k = max(1, int(round(FINAL_WINDOW_S / dt)))
    settle = settle_time_without_yaw_s(t_s, x) if finite else math.inf
    return {
        "finite": finite,
        "max_drift_m": float(np.max(drift)) if finite else math.inf,
        "final_max_abs_vz_m_s": float(np.max(np.abs(x[-k:, X_VZ]))) if finite else math.inf,
        "settle_time_without_yaw_s": settle if math.isfinite(settle) else None,
        "final_yaw_rate_deg_s": float(np.degrees(-x[-1, X_YAW_RATE])) if finite else math.nan,
        "altitude_loss_check_m": float(max(0.0, x[0, X_DZ] - np.min(x[:, X_DZ]))) if finite else math.inf,
        "max_tilt_check_deg": float(np.degrees(np.max(np.abs(x[:, X_ROLL:X_PITCH + 1])))) if finite else math.inf,
    }


def classify(om: dict, recovered: bool) -> str:
    """The outcome (``OUTCOMES``) from ``outcome_metrics`` and ``sitl.metrics``' ``recovered``."""
    survived = (om["finite"] and om["altitude_loss_check_m"] <= SURVIVE_MAX_ALT_LOSS_M
                and om["max_tilt_check_deg"] <= SURVIVE_MAX_TILT_DEG and om["max_drift_m"] <= SURVIVE_MAX_DRIFT_M
                and om["final_max_abs_vz_m_s"] <= SURVIVE_MAX_FINAL_VZ_M_S)
    if not survived:
        return "lost"
    if recovered:
        return "recovered"
    settle = om["settle_time_without_yaw_s"]
    settled_but_yaw = (settle is not None and settle <= RECOVERY_MAX_SETTLE_S
                       and om["altitude_loss_check_m"] <= RECOVERY_MAX_ALT_LOSS_M
                       and om["max_tilt_check_deg"] <= RECOVERY_MAX_TILT_DEG
                       and abs(om["final_yaw_rate_deg_s"]) > SETTLE_RATE_DEG_S)
    return "yaw-spin" if settled_but_yaw else "survived"
