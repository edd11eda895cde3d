"""The paper's published results as targets, and the same quantities measured from our runs.

One place for what the paper publishes (Table 5, the peak powers and their rotors, fig5's vertical-speed drop
and settling, the case 1-3 maximum forward speeds, rotors 1 and 6 together in fig5, the adaptive MPC's margin
over the conventional one) and for how each is read from a run. ``gcs_tools report`` prints them side by side;
``sitl.fit`` fits the parameters the paper does not publish to them (docs/results.md, "Fitted to the paper").

A run is keyed ``(case, controller, plant)`` as in ``gcs_tools.paper_report``; ``observe`` takes the metrics
dicts of ``sitl.metrics.metrics`` and fig5's ``RunResult`` and returns ``{target name: value}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evtol.frames import X_ROTOR

# Paper Table 5 (RMSE with zero references; rates in deg/s) and its peak-power rows.
PAPER_TABLE5 = {
    "case1": {"failed": "N/A", "power": "N/A", "peak_rotor": "FL/FR", "peak_pct": 108.9, "vx": 0.0, "vy": 0.0913,
              "vz": 0.0, "pitch": 0.5800, "roll": 0.0, "yaw": 0.0, "sum": 0.6720},
    "case2": {"failed": "FR", "power": "66%", "peak_rotor": "FL", "peak_pct": 131.4, "vx": 0.0010, "vy": 0.0933,
              "vz": 0.0124, "pitch": 0.5870, "roll": 0.0044, "yaw": 0.2031, "sum": 0.9013},
    "case3": {"failed": "FR", "power": "33%", "peak_rotor": "FL", "peak_pct": 158.1, "vx": 0.0015, "vy": 0.0968,
              "vz": 0.0283, "pitch": 0.5962, "roll": 0.0063, "yaw": 0.3041, "sum": 1.0333},
    "case3_mpc": {"failed": "FR", "power": "33%", "peak_rotor": "FL", "peak_pct": 158.1, "vx": 0.0108,
                  "vy": 0.1003, "vz": 0.0301, "pitch": 0.5814, "roll": 0.1308, "yaw": 0.2791, "sum": 1.1325},
    "case4": {"failed": "ML", "power": "33%", "peak_rotor": "FL/FR", "peak_pct": 154.0, "vx": 0.0, "vy": 0.0937,
              "vz": 0.0228, "pitch": 0.5873, "roll": 0.0, "yaw": 0.0, "sum": 0.7038},
    "case5": {"failed": "ML", "power": "33%", "peak_rotor": "FR/RL", "peak_pct": 154.4, "vx": 0.0, "vy": 0.3170,
              "vz": 0.0233, "pitch": 1.0650, "roll": 0.0, "yaw": 0.0, "sum": 1.4054},
    "case6": {"failed": "ML", "power": "33%", "peak_rotor": "FL", "peak_pct": 156.0, "vx": 0.0917, "vy": 0.0952,
              "vz": 0.0237, "pitch": 0.5902, "roll": 0.5903, "yaw": 0.1609, "sum": 1.5520},
}
PAPER_MAX_VY = {"case1": 0.208, "case2": 0.213, "case3": 0.22}  # m/s, the paper's text on Fig. 6
PAPER_FIG5_PEAK_VZ = {"nonlinear": 0.127, "lpv": 0.119}  # m/s, the paper's text on Fig. 5
PAPER_FIG5_SETTLE_S = 5.0  # "V_z and its acceleration converge to stable condition in 5 s"
#: "the overall RMSE ... can be significantly reduced using the adaptive MPC by 8.77%" (the conclusion; Table 5's
#: rounded sums give 8.76%)
PAPER_AMPC_LOWER_SUM_PCT = 8.77
ROTOR16_GAP_RAD_S = 2.0  # fig5: "the rear-left propeller speed is synchronized with the failed front right"
TAGS = ("FR", "FL", "MR", "ML", "RR", "RL")

#: Table 5's channels: (label, key in PAPER_TABLE5, key in sitl.metrics' rmse dict).
CHANNELS = (("V_x", "vx", "vx_m_s"), ("V_y", "vy", "vy_m_s"), ("V_z", "vz", "vz_m_s"),
            ("pitch rate", "pitch", "pitch_rate_deg_s"), ("roll rate", "roll", "roll_rate_deg_s"),
            ("yaw rate", "yaw", "yaw_rate_deg_s"))
#: The channels a motor failure drives (Table 5's x1..x3 and the roll rate); the gust drives the pitch rate.
FAILURE_CHANNELS = ("vx_m_s", "vy_m_s", "vz_m_s", "roll_rate_deg_s")
#: Table 5's columns: column name -> the run (case, controller, plant).
COLUMNS = {"case1": ("case1", "ampc", "nonlinear"), "case2": ("case2", "ampc", "nonlinear"),
           "case3": ("case3", "ampc", "nonlinear"), "case3_mpc": ("case3", "mpc", "nonlinear"),
           "case4": ("case4", "ampc", "nonlinear"), "case5": ("case5", "ampc", "nonlinear"),
           "case6": ("case6", "ampc", "nonlinear")}
FIG5 = ("fig5", "ampc", "nonlinear")
FIG5_LPV = ("fig5", "ampc", "lpv")
#: Every run the targets need.
TARGET_RUNS = (FIG5, FIG5_LPV, *COLUMNS.values())

#: Residual denominators where the paper's value is zero or tiny (the RMSE's resolution that matters).
SPEED_FLOOR_M_S = 0.01
RATE_FLOOR_DEG_S = 0.05
#: Soft cap on one residual (r -> CAP tanh(r / CAP)), so one diverged run cannot swamp the fit.
RESIDUAL_CAP = 10.0


def paper_rmse(column: str) -> dict:
    """Table 5's column as an RMSE dict keyed as ``sitl.metrics`` (vx_m_s, ..., sum)."""
    p = PAPER_TABLE5[column]
    return {k: p[pk] for _, pk, k in CHANNELS} | {"sum": p["sum"]}


def adaptive_gain(a: dict, c: dict) -> dict:
    """How much the adaptive MPC lowers case 3's RMSE against the conventional one, per channel and summed.
    ``a``, ``c``: Table 5 RMSE dicts keyed as ``sitl.metrics`` (vx_m_s, ..., sum). Returns, per key and for
    ``failure_sum`` (the sum over FAILURE_CHANNELS), ``(ampc, mpc, lower_pct)`` with lower_pct = 100 (mpc -
    ampc) / mpc (positive: the adaptive one is better; None when the MPC's value is 0)."""
    out = {}
    for key in [k for _, _, k in CHANNELS] + ["sum", "failure_sum"]:
        va = sum(a[k] for k in FAILURE_CHANNELS) if key == "failure_sum" else a[key]
        vc = sum(c[k] for k in FAILURE_CHANNELS) if key == "failure_sum" else c[key]
        out[key] = (va, vc, 100.0 * (vc - va) / vc if vc else None)
    return out


def peak_rotor_matches(column: str, motor: int | None) -> bool:
    """The paper's peak-power rotor (one tag, or two as "FL/FR": either) is motor ``motor`` (1..6)."""
    return motor is not None and TAGS[motor - 1] in PAPER_TABLE5[column]["peak_rotor"].split("/")


@dataclass(frozen=True)
class Target:
    """One published number. ``kind``: "equal" (residual (ours - paper) / scale), "at_most" / "at_least" (zero
    on the right side of ``paper``). ``column``: the Table 5 column or run it is read from (a held-out case's
    targets are left out of a fit). ``bound``: the issue's acceptance distance, in the same units as
    ``paper`` (relative when ``relative``), None for one-sided targets (met when on the right side)."""

    name: str
    label: str
    paper: float
    unit: str
    scale: float
    weight: float = 1.0
    kind: str = "equal"
    column: str = ""
    bound: float | None = None
    relative: bool = False

    def __post_init__(self) -> None:
        if self.kind not in ("equal", "at_most", "at_least"):
            raise ValueError(f"{self.name}: kind {self.kind!r}")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ValueError(f"{self.name}: scale must be > 0, got {self.scale}")

    def residual(self, ours: float) -> float:
        """Weighted, soft-capped residual of our value (non-finite -> the cap)."""
        if ours is None or not math.isfinite(ours):
            return self.weight * RESIDUAL_CAP
        d = (ours - self.paper) / self.scale
        if self.kind == "at_most":
            d = max(d, 0.0)
        elif self.kind == "at_least":
            d = min(d, 0.0)
        return self.weight * RESIDUAL_CAP * math.tanh(d / RESIDUAL_CAP)

    def met(self, ours: float | None) -> bool | None:
        """The issue's acceptance test for this number; None where the issue sets no bound on it."""
        if self.kind == "equal" and self.bound is None:
            return None
        if ours is None or not math.isfinite(ours):
            return False
        if self.kind == "at_most":
            return ours <= self.paper
        if self.kind == "at_least":
            return ours >= self.paper
        dist = abs(ours - self.paper) / (abs(self.paper) if self.relative else 1.0)
        return dist <= self.bound


def targets() -> list[Target]:
    """Every published number we compare with, in report order."""
    out: list[Target] = []
    for col in COLUMNS:
        p = PAPER_TABLE5[col]
        for label, pk, _ in CHANNELS:
            floor = RATE_FLOOR_DEG_S if "rate" in label else SPEED_FLOOR_M_S
            unit = "deg/s" if "rate" in label else "m/s"
            out.append(Target(f"t5.{col}.{pk}", f"{col} {label} RMSE", p[pk], unit, max(abs(p[pk]), floor),
                              column=col))
        out.append(Target(f"t5.{col}.sum", f"{col} Table 5 sum", p["sum"], "1", p["sum"], weight=2.0, column=col,
                          bound=0.2, relative=True))
        out.append(Target(f"peak.{col}", f"{col} peak motor power, eq. (10)", p["peak_pct"], "%", 10.0, column=col,
                          bound=10.0))
    for case, v in PAPER_MAX_VY.items():
        out.append(Target(f"max_vy.{case}", f"{case} max forward speed V_y", v, "m/s", v, column=case))
    for plant, v in PAPER_FIG5_PEAK_VZ.items():
        out.append(Target(f"fig5.vz_drop.{plant}", f"fig5 max V_z drop ({plant} plant)", v, "m/s", v, weight=2.0,
                          column="fig5", bound=0.2, relative=True))
    out.append(Target("fig5.settle_s", "fig5 settles within", PAPER_FIG5_SETTLE_S, "s", PAPER_FIG5_SETTLE_S,
                      kind="at_most", column="fig5"))
    out.append(Target("fig5.rotor16_gap", "fig5 max |n1 - n6|", ROTOR16_GAP_RAD_S, "rad/s", ROTOR16_GAP_RAD_S,
                      kind="at_most", column="fig5"))
    gp = adaptive_gain(paper_rmse("case3"), paper_rmse("case3_mpc"))["failure_sum"][2]
    out.append(Target("gain.failure_pct", "case 3 AMPC below MPC, failure-driven channels", gp, "%", gp,
                      kind="at_least", column="case3_mpc"))
    return out


def observe(metrics: dict, fig5: object | None = None) -> dict[str, float]:
    """Our value of every target present in ``metrics`` ({(case, controller, plant): metrics dict}); fig5's
    rotor gap needs fig5's RunResult (``fig5``). A run that is missing leaves its targets out; a run that
    did not settle gives settle inf. Peak rotors (discrete) come as ``peak_motor.{col}`` (1..6)."""
    obs: dict[str, float] = {}
    for col, key in COLUMNS.items():
        m = metrics.get(key)
        if m is None:
            continue
        for _, pk, mk in CHANNELS:
            obs[f"t5.{col}.{pk}"] = float(m["rmse"][mk])
        obs[f"t5.{col}.sum"] = float(m["rmse"]["sum"])
        pct = m.get("peak_motor_power_eq10_pct")
        obs[f"peak.{col}"] = math.nan if pct is None else float(pct)
        obs[f"peak_motor.{col}"] = m.get("peak_power_eq10_motor")
    for case in PAPER_MAX_VY:
        m = metrics.get(COLUMNS[case])
        if m is not None:
            obs[f"max_vy.{case}"] = float(m["max_abs_vy_m_s"])
    for plant, key in (("nonlinear", FIG5), ("lpv", FIG5_LPV)):
        if key in metrics:
            obs[f"fig5.vz_drop.{plant}"] = float(metrics[key]["max_abs_vz_m_s"])
    if FIG5 in metrics:
        st = metrics[FIG5]["settle_time_s"]
        obs["fig5.settle_s"] = math.inf if st is None else float(st)
    if fig5 is not None:
        obs["fig5.rotor16_gap"] = rotor16_gap_rad_s(fig5)
    if COLUMNS["case3"] in metrics and COLUMNS["case3_mpc"] in metrics:
        g = adaptive_gain(metrics[COLUMNS["case3"]]["rmse"], metrics[COLUMNS["case3_mpc"]]["rmse"])
        obs["gain.failure_pct"] = math.nan if g["failure_sum"][2] is None else float(g["failure_sum"][2])
    return obs


def rotor16_gap_rad_s(result) -> float:
    """Largest |n1 - n6| over a run (RunResult), rad/s; inf if a rotor speed is not finite. Rotor 6 is the
    failed rotor 1's counter-rotating partner: the paper's fig5 has them on one trajectory."""
    n = np.asarray(result.x[:, X_ROTOR], dtype=float)
    return float(np.max(np.abs(n[:, 0] - n[:, 5]))) if np.all(np.isfinite(n)) else math.inf


def residual_vector(obs: dict[str, float], chosen: list[Target]) -> np.ndarray:
    """The weighted residuals of ``chosen`` targets (a target without an observation counts as the cap)."""
    return np.array([t.residual(obs.get(t.name, math.nan)) for t in chosen])
