"""What ``sitl.fit`` varies and how one candidate is flown: the fit parameters, the airframe and preset they
make, one evaluation (trims, LPV family, the paper's runs, the targets' observations), and the files written.

A candidate is a dict {FitParam.name: physical value}. ``configure`` turns it into an Airframe (the default
airframe with the unpublished quantities changed) and MPC parameter values (Table 4 with one scale per weight
group); ``evaluate`` flies the runs and returns the observations of ``sitl.paper_targets``. Pure of any
process pool: ``sitl.fit`` maps ``evaluate`` over candidates.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from autopilot.mpc import MpcWeights
from evtol.airframe import Airframe, load_airframe
from evtol.trim import TrimError, trim
from sitl.paper_targets import FIG5, observe

#: Table 2 trims and the mid-left failure of the text: (motor, remaining power, the paper's speeds 1..6, rad/s).
PAPER_TABLE2 = (
    (1, 0.66, (87.7, 106.7, 106.7, 106.7, 106.7, 87.7)),
    (1, 0.33, (69.6, 113.2, 113.2, 113.2, 113.2, 69.6)),
    (4, 0.33, (113.2, 113.2, 69.6, 69.6, 113.2, 113.2)),
)
#: The trims must stay within this of Table 2 (issue 11), %.
TRIM_BOUND_PCT = 0.5


@dataclass(frozen=True)
class FitParam:
    """One unpublished quantity: its range [lower, upper] (searched in log space when ``log``), today's
    value, and where it goes (``doc``). The optimizer sees z in [0, 1]."""

    name: str
    doc: str
    unit: str
    lower: float
    upper: float
    today: float
    log: bool = False

    def __post_init__(self) -> None:
        if not (self.lower < self.upper) or not (self.lower <= self.today <= self.upper):
            raise ValueError(f"{self.name}: need lower < upper and today in range")
        if self.log and self.lower <= 0:
            raise ValueError(f"{self.name}: a log-space range must be positive")

    def value(self, z: float) -> float:
        """Physical value at z in [0, 1] (clipped)."""
        z = min(max(float(z), 0.0), 1.0)
        if self.log:
            return float(math.exp(math.log(self.lower) + z * (math.log(self.upper) - math.log(self.lower))))
        return float(self.lower + z * (self.upper - self.lower))

    def z(self, value: float) -> float:
        """Inverse of ``value``."""
        if self.log:
            return (math.log(value) - math.log(self.lower)) / (math.log(self.upper) - math.log(self.lower))
        return (value - self.lower) / (self.upper - self.lower)


#: Everything the fit may change. Ranges: the yaw fraction over its whole meaning; K from a figure of merit
#: of 0.75 / 3 to 0.75 / 0.5 (it sets the failed rotor's decay, eq. 12; Table 2's trims do not depend on it);
#: hub positions +-30% of the Fig. 1 layout; motor caps up to 3x hover (the NASA study's 2x), the peak power at
#: least 1.85x (the LPV family's total-loss trim needs 183.7% on four motors);
#: Table 4's weight groups over decades (the paper's units are not stated), R fixed (only Q / R matters).
PARAMS: tuple[FitParam, ...] = (
    FitParam("yaw_reaction", "effects.torque_reaction: share f of the spin-up reaction (1 reaction, 0 drag)",
             "1", 0.0, 1.0, 1.0),
    FitParam("k_scale", "rotors.resistant_coefficient_1_rad: K / today's K", "1", 1.0 / 3.0, 3.0, 1.0, log=True),
    FitParam("arm_x_scale", "rotors.position_frd_m: x of rotors 1, 2, 5, 6 / 4.5 m", "1", 0.7, 1.3, 1.0),
    FitParam("arm_y_scale", "rotors.position_frd_m: y of rotors 1, 2, 5, 6 / 2.5 m", "1", 0.7, 1.3, 1.0),
    FitParam("mid_y_scale", "rotors.position_frd_m: y of rotors 3, 4 / 5.5 m", "1", 0.7, 1.3, 1.0),
    FitParam("peak_power_ratio", "motors.peak_power_ratio", "1", 1.85, 3.0, 2.0),
    FitParam("torque_cap_ratio", "motors.torque_cap_ratio", "1", 1.5, 3.0, 2.0),
    FitParam("q_vxy_scale", "MPC_Q_VX and MPC_Q_VY / Table 4", "1", 1e-2, 1e3, 1.0, log=True),
    FitParam("q_vz_scale", "MPC_Q_VZ / Table 4", "1", 1e-3, 1e1, 1.0, log=True),
    FitParam("q_rate_scale", "MPC_Q_PITCHRT and MPC_Q_ROLLRT / Table 4", "1", 1e-4, 1.0, 1.0, log=True),
    FitParam("q_yaw_scale", "MPC_Q_YAWRT / Table 4", "1", 1e-4, 1e2, 1.0, log=True),
)
PARAM_BY_NAME = {p.name: p for p in PARAMS}


def today_values() -> dict[str, float]:
    """Every parameter at today's value (the default airframe, preset paper)."""
    return {p.name: p.today for p in PARAMS}


def configure(values: dict[str, float], base: Airframe | None = None) -> tuple[Airframe, dict[str, float]]:
    """(airframe, MPC parameter values) of a candidate; names missing from ``values`` keep today's value."""
    v = today_values() | dict(values)
    unknown = set(values) - set(PARAM_BY_NAME)
    if unknown:
        raise ValueError(f"unknown fit parameters {sorted(unknown)}; valid: {', '.join(PARAM_BY_NAME)}")
    base = base or load_airframe()
    pos = np.array(base.position_frd_m, dtype=float)
    pos[[0, 1, 4, 5], 0] *= v["arm_x_scale"]
    pos[[0, 1, 4, 5], 1] *= v["arm_y_scale"]
    pos[[2, 3], 1] *= v["mid_y_scale"]
    af = base.replace(
        torque_reaction=float(v["yaw_reaction"]),
        resistant_coefficient_1_rad=base.resistant_coefficient_1_rad * v["k_scale"],
        position_frd_m=tuple(tuple(float(c) for c in row) for row in pos),
        peak_power_ratio=float(v["peak_power_ratio"]),
        torque_cap_ratio=float(v["torque_cap_ratio"]),
    )
    w = MpcWeights()
    params = {"MPC_Q_VX": w.q_vx * v["q_vxy_scale"], "MPC_Q_VY": w.q_vy * v["q_vxy_scale"],
              "MPC_Q_VZ": w.q_vz * v["q_vz_scale"], "MPC_Q_PITCHRT": w.q_pitch_rate * v["q_rate_scale"],
              "MPC_Q_ROLLRT": w.q_roll_rate * v["q_rate_scale"], "MPC_Q_YAWRT": w.q_yaw_rate * v["q_yaw_scale"]}
    return af, params


def trim_deviation_pct(af: Airframe) -> float:
    """Worst relative deviation of our trims from Table 2 (and the text's mid-left failure), %; inf if a trim
    fails."""
    worst = 0.0
    for motor, power, speeds in PAPER_TABLE2:
        try:
            n = trim(af, motor, power).rotor_speeds_rad_s
        except TrimError:
            return math.inf
        worst = max(worst, float(np.max(np.abs(n - np.array(speeds)) / np.array(speeds))) * 100.0)
    return worst


def evaluate(values: dict[str, float], runs: tuple[tuple[str, str, str], ...],
             duration_s: float | None = None) -> dict:
    """Fly ``runs`` ((case, controller, plant)) with the candidate ``values``. Returns {"obs": observations of
    sitl.paper_targets, "trim_dev_pct", "recovered": {run: bool}, "wall_s"}; a candidate whose airframe is
    refused or whose trims fail gets empty observations (the fit then counts every target at its cap)."""
    import time

    from evtol.lpv import build_all_families
    from sitl.harness import metrics, run_closed_loop
    from sitl.run import build_controller
    from sitl.scenario import load_scenario

    t0 = time.perf_counter()
    try:
        af, params = configure(values)
    except ValueError as exc:
        return {"obs": {}, "trim_dev_pct": math.inf, "recovered": {}, "wall_s": 0.0, "error": str(exc)}
    dev = trim_deviation_pct(af)
    if not math.isfinite(dev):
        return {"obs": {}, "trim_dev_pct": dev, "recovered": {}, "wall_s": time.perf_counter() - t0,
                "error": "a Table 2 trim failed"}
    try:
        fams = build_all_families(af)
    except (TrimError, ValueError, np.linalg.LinAlgError) as exc:
        return {"obs": {}, "trim_dev_pct": dev, "recovered": {}, "wall_s": time.perf_counter() - t0,
                "error": f"LPV family: {exc}"}
    mets, fig5 = {}, None
    for case, ctl, plant in runs:
        controller = build_controller(af, ctl, "paper", params, families=fams)
        res = run_closed_loop(load_scenario(case), controller, af, plant=plant, duration_s=duration_s,
                              controller_name=ctl, airframe=af)
        mets[(case, ctl, plant)] = metrics(res)
        if (case, ctl, plant) == FIG5:
            fig5 = res
    return {"obs": observe(mets, fig5), "trim_dev_pct": dev,
            "recovered": {"/".join(k): bool(m["recovered"]) for k, m in mets.items()},
            "wall_s": time.perf_counter() - t0}


# ---- the files a fit writes ---------------------------------------------------------------------------------

def _entry(key: str, value: str, unit: str, source: str) -> str:
    return f'{key} = {{ value = {value}, unit = "{unit}", source = "{source}" }}'


def airframe_toml(base_text: str, af: Airframe, source: str) -> str:
    """The default airframe file's text with the fitted entries replaced (value and source), the rest as is."""
    subs = {
        "torque_reaction": (repr(float(af.torque_reaction)), "1"),
        "resistant_coefficient_1_rad": (repr(af.resistant_coefficient_1_rad), "1/rad"),
        "peak_power_ratio": (repr(af.peak_power_ratio), "1"),
        "torque_cap_ratio": (repr(af.torque_cap_ratio), "1"),
    }
    text = base_text
    for key, (value, unit) in subs.items():
        pat = re.compile(rf"^{key} = \{{ value = [^,]+, unit = \"[^\"]*\", source = \"[^\"]*\" \}}$", re.M)
        text, n = pat.subn(_entry(key, value, unit, source).replace("\\", "\\\\"), text)
        if n != 1:
            raise ValueError(f"airframe template: {key} found {n} times")
    rows = ",\n".join(f"  [{r[0]!r}, {r[1]!r}, {r[2]!r}]" for r in af.position_frd_m)
    pat = re.compile(r"^position_frd_m = \{ value = \[\n.*?\n\], unit = \"m\", source = \"[^\"]*\" \}$", re.M | re.S)
    text, n = pat.subn(f'position_frd_m = {{ value = [\n{rows},\n], unit = "m", source = "{source}" }}'
                       .replace("\\", "\\\\"), text)
    if n != 1:
        raise ValueError(f"airframe template: position_frd_m found {n} times")
    head = ("# The paper's aircraft with the quantities the paper does not publish FITTED to its published results\n"
            "# (python -m sitl.fit; docs/fitting.md, docs/fit/fit.json). Entries whose source says \"fitted\"\n"
            "# differ from hexa_evtol.toml; every other entry is the same. Written by sitl.fit: do not edit by hand.\n")
    return head + text


def preset_toml(params: dict[str, float], values: dict[str, float], source: str) -> str:
    """The paper-fit preset: Table 4 with the fitted weight-group scales."""
    lines = ["# Table 4 with one fitted scale per weight group (the paper does not state its weights' units), fitted",
             "# to the paper's published results together with the paper-fit airframe (docs/fitting.md):",
             f"# {source}.",
             "# Scales: " + ", ".join(f"{k} {values[k]:.6g}" for k in ("q_vxy_scale", "q_vz_scale", "q_rate_scale",
                                                                       "q_yaw_scale")),
             'description = "Table 4 with fitted weight-group scales (use with the paper-fit airframe)"',
             "[params]"]
    lines += [f"{k} = {v!r}" for k, v in params.items()]
    return "\n".join(lines) + "\n"
