"""Reproduce the paper's experiments and write docs/results.md with figures (python -m gcs_tools report).

Runs fig5 (nonlinear and LPV plant), cases 1-6 with the adaptive MPC, the conventional MPC and the
gain-scheduled LQR baseline, for each report configuration (a name, an airframe and a controller preset:
``ReportConfig``), in process (sitl.run.run_case). Everything in results.md is measured by this run; the
paper's numbers are quoted from its Table 5 and text (sitl.paper_targets). The side-by-side section (the paper,
paper-fit and today's) is gcs_tools.paper_compare.
"""

from __future__ import annotations

import json
import platform
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evtol import plots
from evtol.airframe import DEFAULT_AIRFRAME
from evtol.frames import X_ROTOR
from gcs_tools import paper_compare

# The paper's published numbers and the adaptive-gain measure live in sitl.paper_targets (sitl.fit fits to them).
from sitl.paper_targets import CHANNELS as _CHANNELS
from sitl.paper_targets import (
    PAPER_AMPC_LOWER_SUM_PCT,
    PAPER_FIG5_PEAK_VZ,
    PAPER_FIG5_SETTLE_S,
    PAPER_MAX_VY,
    PAPER_TABLE5,
    ROTOR16_GAP_RAD_S,
    TAGS,
    adaptive_gain,
    rotor16_gap_rad_s,
)
from sitl.paper_targets import paper_rmse as _paper_rmse

RUNS = [("fig5", "ampc", "nonlinear"), ("fig5", "ampc", "lpv"), ("case1", "ampc", "nonlinear"),
        ("case2", "ampc", "nonlinear"), ("case3", "ampc", "nonlinear"), ("case3", "mpc", "nonlinear"),
        ("case4", "ampc", "nonlinear"), ("case5", "ampc", "nonlinear"), ("case6", "ampc", "nonlinear")]
#: The paper's cases with every shipped controller (autopilot.control): AMPC, MPC and the LQR baseline.
CASES = ("case1", "case2", "case3", "case4", "case5", "case6")
CONTROLLERS = ("ampc", "mpc", "lqr")
RUNS += [(c, k, "nonlinear") for c in CASES for k in CONTROLLERS if (c, k, "nonlinear") not in RUNS]


@dataclass(frozen=True)
class ReportConfig:
    """One configuration of the report: its name (section heading, figure names, results.json key), the
    airframe of the autopilot and the plant (a packaged name such as "paper-fit", a TOML path, or None for
    the default, evtol/data/hexa_evtol.toml) and the controller preset."""

    name: str
    airframe: str | None
    preset: str


#: A configuration's name: it goes into figure file names.
_NAME = re.compile(r"[A-Za-z0-9_.-]+")


def default_configs(fit_available: bool | None = None) -> list[ReportConfig]:
    """"paper" (Table 4 exactly) and "calibrated" on the default airframe, and "paper-fit" (airframe and preset
    "paper-fit", written by ``python -m sitl.fit``) when both packaged files exist."""
    out = [ReportConfig("paper", None, "paper"), ReportConfig("calibrated", None, "calibrated")]
    if paper_compare.paper_fit_available() if fit_available is None else fit_available:
        out.append(ReportConfig(paper_compare.PAPER_FIT, paper_compare.PAPER_FIT, paper_compare.PAPER_FIT))
    return out


def parse_config(text: str) -> ReportConfig:
    """``NAME=AIRFRAME:PRESET`` (AIRFRAME a packaged airframe name or a TOML path, empty for the default;
    split at the last colon). Raises ValueError saying what is wrong."""
    name, eq, rest = text.partition("=")
    airframe, colon, preset = rest.rpartition(":")
    if not eq or not colon:
        raise ValueError(f"expected NAME=AIRFRAME:PRESET (AIRFRAME may be empty for the default), got {text!r}")
    if not _NAME.fullmatch(name):
        raise ValueError(f"configuration name must be letters, digits, '_', '.' or '-', got {name!r} in {text!r}")
    if not preset:
        raise ValueError(f"no preset after the last ':' in {text!r}")
    return ReportConfig(name, airframe or None, preset)


def select_configs(names: list[str] | None = None, extra: list[ReportConfig] | None = None,
                   fit_available: bool | None = None) -> list[ReportConfig]:
    """The configurations to run: ``names`` picks default configurations by name (a name without one means the
    default airframe with the preset of that name), ``extra`` adds the user's; neither: the defaults. Raises
    ValueError on a name given twice."""
    if not names and not extra:
        return default_configs(fit_available)
    by = {c.name: c for c in default_configs(fit_available)}
    out = [by.get(n, ReportConfig(n, None, n)) for n in names or []] + list(extra or [])
    seen = [c.name for c in out]
    dup = sorted({n for n in seen if seen.count(n) > 1})
    if dup:
        raise ValueError(f"configuration {', '.join(dup)} given twice")
    return out


def check_config(c: ReportConfig) -> None:
    """Raises ValueError when the preset is unknown or the airframe does not load (before any run)."""
    from autopilot.config import preset_names
    from evtol.airframe import AirframeError, load_airframe

    if c.preset not in preset_names():
        raise ValueError(f"configuration {c.name}: unknown preset {c.preset!r}; valid: {', '.join(preset_names())}")
    try:
        load_airframe(c.airframe)
    except (AirframeError, OSError) as exc:
        raise ValueError(f"configuration {c.name}: airframe {c.airframe!r}: {exc}") from None


@dataclass
class Suite:
    name: str  # the configuration's
    airframe: str | None  # packaged name or path; None: the default
    preset: str
    results: dict  # key (case, controller, plant) -> RunResult
    metrics: dict  # same key -> metrics dict

    @property
    def airframe_label(self) -> str:
        return self.airframe or DEFAULT_AIRFRAME


def run_suite(preset: str | ReportConfig, duration_s: float | None = None, log=print, airframe: str | None = None,
              name: str | None = None, runs=None) -> Suite:
    """Every run of ``runs`` (default RUNS) with the preset on the airframe (the autopilot's and the plant's).
    ``preset`` may be a ReportConfig (then ``airframe`` and ``name`` come from it)."""
    from sitl.run import run_case

    if isinstance(preset, ReportConfig):
        name, airframe, preset = preset.name, preset.airframe, preset.preset
    name = name or preset
    results, mets = {}, {}
    for case, ctl, plant in RUNS if runs is None else runs:
        res, m = run_case(case, ctl, plant, duration_s, preset, airframe_path=airframe)
        m["airframe"] = airframe or DEFAULT_AIRFRAME
        results[(case, ctl, plant)] = res
        mets[(case, ctl, plant)] = m
        log(f"  {name:>10} {case:>5} {ctl:>4} {plant:>9}: rmse sum {m['rmse']['sum']:.4f} "
            f"peak {m['peak_motor_power_eq10_pct']:.1f}% (eq. 10) recovered {m['recovered']} ({m['wall_s']:.1f} s)")
    return Suite(name, airframe, preset, results, mets)


def _key(case: str, ctl: str = "ampc", plant: str = "nonlinear") -> tuple[str, str, str]:
    return (case, ctl, plant)


def _table5(s: Suite) -> list[str]:
    cols = [("case1", "ampc"), ("case2", "ampc"), ("case3", "ampc"), ("case3", "mpc"), ("case4", "ampc"),
            ("case5", "ampc"), ("case6", "ampc")]
    head = "| | " + " | ".join(f"#{c[-1]} ({'AMPC' if k == 'ampc' else 'MPC'})" for c, k in cols) + " |"
    lines = [head, "|---" * (len(cols) + 1) + "|"]

    def paper(c, k):
        return PAPER_TABLE5["case3_mpc" if (c == "case3" and k == "mpc") else c]

    def row(label, fn):
        lines.append(f"| {label} | " + " | ".join(fn(c, k) for c, k in cols) + " |")

    row("peak power rotor (paper)", lambda c, k: paper(c, k)["peak_rotor"])
    row("**peak power rotor, eq. (10) (ours)**", lambda c, k: TAGS[s.metrics[_key(c, k)]["peak_power_eq10_motor"] - 1])
    row("peak motor power % (paper)", lambda c, k: f"{paper(c, k)['peak_pct']:.1f}")
    row("**peak motor power %, eq. (10) (ours)**",
        lambda c, k: f"{s.metrics[_key(c, k)]['peak_motor_power_eq10_pct']:.1f}")
    row("peak shaft power I_p u n % (ours; cap 200, assumed)",
        lambda c, k: f"{s.metrics[_key(c, k)]['peak_motor_power_pct']:.1f} "
                     f"({TAGS[s.metrics[_key(c, k)]['peak_power_motor'] - 1]})")
    for label, pk, ok in [("V_x", "vx", "vx_m_s"), ("V_y", "vy", "vy_m_s"), ("V_z", "vz", "vz_m_s"),
                          ("pitch rate", "pitch", "pitch_rate_deg_s"), ("roll rate", "roll", "roll_rate_deg_s"),
                          ("yaw rate", "yaw", "yaw_rate_deg_s"), ("Sum", "sum", "sum")]:
        row(f"{label} (paper)", lambda c, k, pk=pk: f"{paper(c, k)[pk]:.4f}")
        row(f"**{label} (ours)**", lambda c, k, ok=ok: f"{s.metrics[_key(c, k)]['rmse'][ok]:.4f}")
    return lines


def _per_channel(s: Suite) -> list[str]:
    """Case 3, AMPC against MPC, channel by channel, for the paper's Table 5 and for this run."""
    paper = adaptive_gain(_paper_rmse("case3"), _paper_rmse("case3_mpc"))
    ours = adaptive_gain(s.metrics[_key("case3")]["rmse"], s.metrics[_key("case3", "mpc")]["rmse"])
    lines = ["Case 3 (motor 1 at 33%), RMSE of the adaptive (AMPC) and the conventional MPC per Table 5 channel, "
             "and how much lower the adaptive one is (positive: better). *Failure-driven* is the sum over V_x, V_y, "
             "V_z and the roll rate, the channels the failure excites; the pitch rate is the gust's (the same for "
             "both controllers) and the yaw rate comes from how yaw is produced, which the paper does not publish.",
             "", "| channel | paper AMPC | paper MPC | paper lower % | ours AMPC | ours MPC | ours lower % |",
             "|---|---|---|---|---|---|---|"]

    def pct(x):
        return "-" if x is None else f"{x:+.1f}"

    for label, key in [(lb, k) for lb, _, k in _CHANNELS] + [("Sum (paper's metric)", "sum"),
                                                           ("**failure-driven sum**", "failure_sum")]:
        pa, pc, pl = paper[key]
        oa, oc, ol = ours[key]
        lines.append(f"| {label} | {pa:.4f} | {pc:.4f} | {pct(pl)} | {oa:.4f} | {oc:.4f} | {pct(ol)} |")
    return lines


def _claims(s: Suite) -> list[tuple[str, bool, str]]:
    m = s.metrics
    r = s.results
    out = []
    cases = ["case1", "case2", "case3", "case4", "case5", "case6"]
    settle = {c: m[_key(c)]["settle_time_s"] for c in cases}
    rec = all(m[_key(c)]["recovered"] for c in cases + ["fig5"])
    out.append(("Every case recovers within 10 s (all rigid-body velocities settle)", rec,
                ", ".join(f"{c}: " + (f"{settle[c]:.2f} s" if settle[c] is not None else "not settled")
                          for c in cases)))
    f5 = m[_key("fig5")]
    f5l = m[_key("fig5", "ampc", "lpv")]
    out.append((f"fig5: V_z converges within {PAPER_FIG5_SETTLE_S:g} s",
                f5["settle_time_s"] is not None and f5["settle_time_s"] <= PAPER_FIG5_SETTLE_S,
                f"settle {f5['settle_time_s']:.2f} s" if f5["settle_time_s"] is not None else "not settled"))
    pv = PAPER_FIG5_PEAK_VZ
    out.append((f"fig5: peak V_z drop of the order of the paper's {pv['nonlinear']:g} m/s (rigid body) and "
                f"{pv['lpv']:g} m/s (LPV)", 0.1 * pv["nonlinear"] <= f5["max_abs_vz_m_s"] <= 10 * pv["nonlinear"],
                f"ours {f5['max_abs_vz_m_s']:.3f} m/s (nonlinear), {f5l['max_abs_vz_m_s']:.3f} m/s (LPV plant)"))
    rel = abs(f5["max_abs_vz_m_s"] - f5l["max_abs_vz_m_s"]) / max(f5["max_abs_vz_m_s"], 1e-12)
    out.append((f"fig5: LPV-plant and nonlinear-plant runs differ little (paper: {pv['lpv']:g} vs {pv['nonlinear']:g} "
                f"m/s, {100 * abs(pv['nonlinear'] - pv['lpv']) / pv['nonlinear']:.0f}%)",
                rel < 0.25, f"peak V_z drop differs by {100 * rel:.1f}%; RMSE sums {f5['rmse']['sum']:.4f} vs "
                f"{f5l['rmse']['sum']:.4f}"))
    n = r[_key("fig5")].x[:, X_ROTOR]
    d16 = rotor16_gap_rad_s(r[_key("fig5")])
    out.append(("fig5: rotors 1 (FR) and 6 (RL) stay together", d16 < ROTOR16_GAP_RAD_S,
                f"max abs(n1 - n6) = {d16:.2f} rad/s (final {abs(n[-1, 0] - n[-1, 5]):.3f} rad/s)"))
    g = adaptive_gain(m[_key("case3")]["rmse"], m[_key("case3", "mpc")]["rmse"])
    gp = adaptive_gain(_paper_rmse("case3"), _paper_rmse("case3_mpc"))
    out.append(("Adaptive beats conventional MPC on case 3's failure-driven channels (V_x + V_y + V_z + roll rate; "
                f"paper: {gp['failure_sum'][2]:.1f}% lower)", g["failure_sum"][2] > 0,
                f"{g['failure_sum'][0]:.4f} vs {g['failure_sum'][1]:.4f}: {g['failure_sum'][2]:+.1f}% "
                f"(at least the paper's margin: {g['failure_sum'][2] >= gp['failure_sum'][2]})"))
    for label, _, key in _CHANNELS:
        a, c, lower = g[key]
        pa, pc, plower = gp[key]
        if lower is None or plower is None:
            continue
        out.append((f"Case 3 {label}: adaptive {'lower' if plower > 0 else 'higher'} than conventional, as in the "
                    f"paper ({plower:+.1f}%)", (lower > 0) == (plower > 0), f"{a:.4f} vs {c:.4f}: {lower:+.1f}%"))
    a3, c3 = m[_key("case3")]["rmse"]["sum"], m[_key("case3", "mpc")]["rmse"]["sum"]
    out.append((f"Adaptive beats conventional MPC on case 3 (paper: {PAPER_AMPC_LOWER_SUM_PCT:g}% lower RMSE sum)",
                a3 < c3,
                f"AMPC {a3:.4f} vs MPC {c3:.4f}: {100 * (1 - a3 / c3):.2f}% lower"))
    pk = [m[_key(c)]["peak_motor_power_eq10_pct"] for c in ("case1", "case2", "case3")]
    ppk = ", ".join(f"{PAPER_TABLE5[c]['peak_pct']:g}" for c in ("case1", "case2", "case3"))
    out.append((f"Peak motor power (eq. 10) grows with severity, case 1 -> 3 (paper {ppk}%)",
                pk[0] < pk[1] < pk[2],
                " -> ".join(f"{p:.1f}%" for p in pk)))
    vz = [m[_key(c)]["rmse"]["vz_m_s"] for c in ("case1", "case2", "case3")]
    out.append(("V_z oscillation grows with severity, case 1 -> 3", vz[0] < vz[1] < vz[2],
                "V_z RMSE " + " -> ".join(f"{v:.4f}" for v in vz)))
    yw = [m[_key(c)]["rmse"]["yaw_rate_deg_s"] for c in ("case1", "case2", "case3")]
    out.append(("Yaw oscillation grows with severity, none in case 1", yw[0] < 1e-3 and yw[0] < yw[1] < yw[2],
                "yaw-rate RMSE " + " -> ".join(f"{v:.4f}" for v in yw) + " deg/s"))
    vy = [m[_key(c)]["max_abs_vy_m_s"] for c in ("case1", "case2", "case3")]
    pvy = ", ".join(f"{PAPER_MAX_VY[c]:g}" for c in ("case1", "case2", "case3"))
    out.append((f"Max forward speed V_y grows slightly, case 1 -> 3 (paper {pvy} m/s)",
                vy[0] <= vy[1] <= vy[2], " -> ".join(f"{v:.3f}" for v in vy) + " m/s"))
    rr = [m[_key(c)]["rmse"]["roll_rate_deg_s"] for c in ("case4", "case5")]
    yy = [m[_key(c)]["rmse"]["yaw_rate_deg_s"] for c in ("case4", "case5")]
    r3 = m[_key("case3")]["rmse"]
    out.append(("Cases 4, 5 (mid-left failure, pitch gust): roll and yaw oscillations eliminated compared with "
                "cases 2, 3 (below 10% of case 3's)",
                max(rr) < 0.1 * r3["roll_rate_deg_s"] and max(yy) < 0.1 * r3["yaw_rate_deg_s"],
                f"roll-rate RMSE {rr[0]:.4f}, {rr[1]:.4f} (case 3 {r3['roll_rate_deg_s']:.4f}); yaw-rate RMSE "
                f"{yy[0]:.4f}, {yy[1]:.4f} (case 3 {r3['yaw_rate_deg_s']:.4f}) deg/s"))
    p6 = m[_key("case6")]["peak_power_eq10_motor"]
    out.append(("Case 6: the front-left rotor works hardest", p6 == 2,
                f"peak power (eq. 10) on motor {p6} ({TAGS[p6 - 1]})"))
    rt = m[_key("case3")]["wall_s"]
    out.append((f"A {m[_key('case3')]['sim_s']:.0f} s run with the nonlinear model faster than real time (paper: a "
                "20 s run in 12 s in MATLAB)",
                m[_key("case3")]["realtime_factor"] > 1.0, f"case 3: {rt:.2f} s wall"))
    return out


def _trim_power_change_pct(case: str, airframe: str | None = None) -> float | None:
    """The hover power change the failure's trim predicts on ``airframe`` (evtol.trim: sum of the six shaft
    powers), %."""
    from evtol.airframe import load_airframe
    from evtol.trim import trim
    from sitl.scenario import load_scenario

    sc = load_scenario(case)
    if not sc.failures:
        return None
    f = sc.failures[0]
    return float(np.sum(trim(load_airframe(airframe), f.motor, f.power).motor_power_pct) / 6.0 - 100.0)


def _energy(s: Suite) -> list[str]:
    """Per case (AMPC): the electrical hover power before and after the failure, the energy used over the run
    and the hover endurance the failure costs (sitl.metrics.energy_metrics; the pack of docs/model.md)."""
    out = ["Not in the paper (it has no battery). The pack of docs/model.md (150 kWh, assumed), full at the start; "
           "electrical power = shaft power / 0.92. Before: the healthy hover; after: the mean over the run's last "
           "2 s; trim: the change the failure's hover trim predicts (sum of the six shaft powers, evtol.trim); "
           "endurance: hover time to an empty pack at that power, no reserve; lost: what a healthy hover would "
           "still have at the end of the run minus what is left. The adaptive MPC (`results.json` has every "
           "run's `energy`).", "",
           "| case | failed motor, power | hover power before kW | after kW | change % | trim % | energy used Wh | "
           "endurance before min | after min | lost min |", "|---|---|---|---|---|---|---|---|---|---|"]
    for c in CASES:
        e = s.metrics[(c, "ampc", "nonlinear")]["energy"]
        p = PAPER_TABLE5[c]
        fail = "none" if p["failed"] == "N/A" else f"{p['failed']}, {p['power']}"
        tr = _trim_power_change_pct(c, s.airframe)
        out.append(f"| {c} | {fail} | {e['hover_power_before_kW']:.1f} | {e['hover_power_after_kW']:.1f} | "
                   f"{e['hover_power_increase_pct']:+.2f} | {'-' if tr is None else format(tr, '+.2f')} | "
                   f"{e['energy_used_Wh']:.0f} | {e['endurance_before_min']:.2f} | "
                   f"{e['endurance_after_min']:.2f} | {e['endurance_lost_min']:.2f} |")
    return out


def _figures(s: Suite, figdir: Path) -> list[Path]:
    r = s.results
    p = s.name
    figdir.mkdir(parents=True, exist_ok=True)
    out = []
    f5, f5l = r[_key("fig5")], r[_key("fig5", "ampc", "lpv")]
    out.append(plots.plot_vertical([("rigid-body model", f5.t_s, f5.x), ("LPV model", f5l.t_s, f5l.x)],
                                   figdir / f"fig5_vertical_{p}.png", f"Fig. 5: FR motor 100% -> 33% ({p})"))
    out.append(plots.plot_velocities([(c, r[_key(c)].t_s, r[_key(c)].x) for c in ("case1", "case2", "case3")],
                                     figdir / f"fig6_velocities_{p}.png", f"Fig. 6: cases 1-3 ({p})"))
    out.append(plots.plot_velocities([(c, r[_key(c)].t_s, r[_key(c)].x) for c in ("case4", "case5", "case6")],
                                     figdir / f"fig7_velocities_{p}.png", f"Fig. 7: cases 4-6 ({p})"))
    out.append(plots.plot_rotor_speeds([(c, r[_key(c)].t_s, r[_key(c)].x[:, X_ROTOR]) for c in ("case1", "case3")],
                                       figdir / f"fig8_rotors_case1_case3_{p}.png", f"Fig. 8 left: cases 1, 3 ({p})"))
    out.append(plots.plot_rotor_speeds([("case6", r[_key("case6")].t_s, r[_key("case6")].x[:, X_ROTOR])],
                                       figdir / f"fig8_rotors_case6_{p}.png", f"Fig. 8 right: case 6 ({p})"))
    a, c = r[_key("case3")], r[_key("case3", "mpc")]
    out.append(plots.plot_velocities([("AMPC", a.t_s, a.x), ("MPC", c.t_s, c.x)],
                                     figdir / f"fig9_velocities_ampc_mpc_{p}.png", f"Fig. 9: case 3 AMPC vs MPC ({p})"))
    out.append(plots.plot_rates_with_refs([("AMPC", a.t_s, a.x, a.ref), ("MPC", c.t_s, c.x, c.ref)],
                                          figdir / f"fig9_rates_ampc_mpc_{p}.png", f"Fig. 9 right: rates ({p})"))
    out.append(plots.plot_rotor_speeds([("AMPC", a.t_s, a.x[:, X_ROTOR]), ("MPC", c.t_s, c.x[:, X_ROTOR])],
                                       figdir / f"fig10_rotors_ampc_mpc_{p}.png", f"Fig. 10: AMPC vs MPC ({p})"))
    return out


def _model_spread() -> dict:
    """How much the LPV family changes from rho = 1 to rho = 3 (motor 1): what adaptation can gain."""
    from evtol.airframe import load_airframe
    from evtol.lpv import build_family

    fam = build_family(load_airframe(), 1)
    A1, A3 = fam.Ac[0], fam.Ac[2]
    dA = np.linalg.norm(A3 - A1) / np.linalg.norm(A1)
    slope = np.linalg.norm(A3[:6, 12]) / np.linalg.norm(A1[:6, 12])  # failed rotor's thrust/moment slope
    dB = np.linalg.norm(fam.Bc[2] - fam.Bc[0]) / np.linalg.norm(fam.Bc[0])
    return {"A_rel": float(dA), "failed_rotor_slope_ratio": float(slope), "B_rel": float(dB)}


def _peak_distance(s: Suite) -> str:
    """The largest distance, in points, between our eq. (10) peaks and the paper's over Table 5's columns."""
    cols = [("case1", "ampc"), ("case2", "ampc"), ("case3", "ampc"), ("case3", "mpc"), ("case4", "ampc"),
            ("case5", "ampc"), ("case6", "ampc")]
    d = [abs(s.metrics[_key(c, k)]["peak_motor_power_eq10_pct"]
             - PAPER_TABLE5["case3_mpc" if (c, k) == ("case3", "mpc") else c]["peak_pct"]) for c, k in cols]
    return f"within {max(d):.1f} points of the paper's peak power (eq. 10) in every Table 5 column"


def _discussion(suites: list[Suite], fit: dict | None = None) -> list[str]:
    sp = _model_spread()
    by = {s.name: s for s in suites}
    cal = f" (with it our peaks are {_peak_distance(by['calibrated'])})" if "calibrated" in by else ""
    lines = ["## Why our numbers differ from the paper's", ""]
    lines += [
        "- **The plant is a reconstruction.** The paper publishes masses, inertias, the hover speed and the "
        "Table 2 trims, not its geometry, rotor coefficients or drag. Our trims match Table 2 to 0.1%, but the "
        "moment arms, yaw authority and damping are ours (docs/model.md), and Table 4's weights were calibrated "
        "on the paper's plant, not ours.",
        "- **With Table 4 exactly the controller is much more aggressive than the paper's.** Its 20 ms horizon "
        "with Q = 20000^2 on the rates cancels the gust's pitch rate in a fraction of a second, so our RMSE sums are "
        "well below the paper's and some rotor sits at its input limit (the shaft power I_p u n then reads the "
        "assumed 200% cap) in every case; Table 5 above gives the peaks by the paper's eq. (10) beside the paper's "
        "108.9-158.1%. The `calibrated` preset softens the pitch/roll-rate weights and shows the paper's power "
        f"trend{cal}.",
        f"- **Adaptation gains little on our model.** From rho = 1 to rho = 3 the continuous A of the default "
        f"airframe's LPV family (motor 1) changes by "
        f"{100 * sp['A_rel']:.1f}% (Frobenius norm) and B by {100 * sp['B_rel']:.1f}% (u enters the spin equation "
        "and the yaw reaction with constant gains); what changes is the failed rotor's column (its thrust and moment "
        f"slope 2 k_T n falls to {sp['failed_rotor_slope_ratio']:.2f} of the healthy value) and the spin damping "
        "-2 K n of the slowed rotors. On a 20 ms horizon, with the failed rotor's input at its bound through most of "
        "the transient, the conventional MPC's model error costs little: our AMPC beats the MPC by far less than "
        "the paper's 8.77% (tables above).",
        "- **Yaw comes from the motor torque reaction.** In our model u drives yaw directly (-I_p s u), the fastest "
        "yaw actuator; when the failed motor's torque drops, the MPC corrects the yaw imbalance with the partner "
        "rotor first, which is why rotors 1 and 6 part during the transient (they meet again at the Table 2 trim), "
        "and why the mid-left failure (cases 4, 5) shows some yaw where the paper shows none. A quasi-steady "
        "drag-torque yaw (`effects.torque_reaction = 0`) leaves yaw with far less authority on this horizon and "
        "case 3 then does not settle within 20 s." + _rotor16_on_fit(by) + _yaw_evidence(fit),
        "- **The LQR baseline is not worse on our plant.** With the same model at the failure trim, the same "
        "weights and the same references, the infinite-horizon LQR settles in about a third of the MPC's time and "
        "with a lower RMSE sum in most cases (tables above), although its gain knows nothing of the input limits "
        "and is clipped: with Table 4's rate weights both saturate the motors at the 200% cap, and the 20-step "
        "(20 ms) horizon rather than the constraints seems to be what holds the MPC back here (not yet tested by "
        "varying MPC_N). The paper compares AMPC only with "
        "MPC; on its plant and tuning the ranking may differ.",
        "- **The schedule is capped at the failure's equilibrium** (docs/controller.md): without it our runs drift "
        "along the continuum of trims; the paper does not discuss it.",
        "",
    ]
    return lines


def _rotor16_on_fit(by: dict) -> str:
    """How far rotors 1 and 6 part through fig5 on each configuration of this run (one sentence)."""
    gaps = []
    for name, s in by.items():
        r = s.results.get(_key("fig5"))
        if r is not None:
            gaps.append(f"`{name}` {rotor16_gap_rad_s(r):.2f} rad/s")
    return f" Through fig5 rotors 1 and 6 part by at most: {', '.join(gaps)}." if len(gaps) > 1 else ""


def _yaw_evidence(fit: dict | None) -> str:
    """What the fit says about the yaw model (fit.json ``yaw_profile`` and the fitted share), one sentence."""
    prof = (fit or {}).get("yaw_profile")
    f = (fit or {}).get("params", {}).get("yaw_reaction")
    if not prof or f is None:
        return ""
    best = min(prof, key=lambda r: r["cost"])
    costs = ", ".join(f"{r['cost']:.2f} at f = {r['yaw_reaction']:g}" for r in prof)
    return (f" The fit (docs/fitting.md) selects a share f = {f:.3f} of the spin-up reaction; with every other "
            f"fitted value kept, its cost is {costs} (lowest at f = {best['yaw_reaction']:g}; \"The fit\" above).")


#: What the known configurations are, for the introduction.
_ABOUT = {"paper": "Table 4 exactly", "calibrated": "the pitch- and roll-rate weights scaled by 0.003 (see "
          "`autopilot/presets/calibrated.toml` and `bench/calibrate.py`)",
          paper_compare.PAPER_FIT: "the parameters the paper does not publish (yaw model, K, hub geometry, motor caps, "
          "scales of Table 4's weight groups) fitted to its published results by `python -m sitl.fit` "
          "(docs/fitting.md, docs/fit/fit.json)"}


def _configurations(suites: list[Suite]) -> str:
    parts = [f"`{s.name}` (airframe `{s.airframe_label}`, preset `{s.preset}`"
             + (f": {_ABOUT[s.name]})" if s.name in _ABOUT else ")") for s in suites]
    return (f"{len(suites)} configuration{'s' if len(suites) != 1 else ''} (airframe, controller preset) "
            f"{'are' if len(suites) != 1 else 'is'} reported: " + "; ".join(parts) + ".")


def write_report(suites: list[Suite], docs: Path, command: str, fit: dict | None = None,
                 fit_available: bool | None = None) -> Path:
    """docs/results.md, docs/results.json and docs/figures/ from the suites. ``fit``: docs/fit/fit.json's
    content (its ``held_out`` columns are marked as the check); ``fit_available``: whether the packaged
    paper-fit files exist (None: look)."""
    figdir = docs / "figures"
    run_s = max(m["sim_s"] for m in suites[0].metrics.values()) if suites and suites[0].metrics else 20.0
    run_note = "" if round(run_s) == 20 else " (the paper's are over 20 s)"
    lines = [
        "# Results against the paper",
        "",
        f"Generated by `{command}` on {time.strftime('%Y-%m-%d')} ({platform.machine()}, Python "
        f"{platform.python_version()}). Every number below is measured by that run; the paper's are quoted from "
        "its Table 5 and text. RMSE as in Table 5: zero references over the whole "
        f"{run_s:.0f} s run{run_note}, speeds in m/s, "
        "rates in deg/s, Sum = the plain sum of the six. Peak motor power as the paper defines it, eq. (10): the "
        "power the rotor absorbs at its speed, 100 (n / n_h)^3 % of hover power; the shaft power I_p u n is given "
        "beside it, labelled (it reads the assumed 200% cap whenever a rotor saturates at or above hover speed).",
        "",
        _configurations(suites) + " The paper's airframe geometry and aerodynamic coefficients are not published, "
        "so our plant (docs/model.md) is a reconstruction; the paper's weights were calibrated on its own plant.",
        "",
        "Settling band for `settle_time_s`: |V| <= 0.02 m/s and |rate| <= 0.2 deg/s on every axis from then on. "
        "`recovered`: settled within 10 s, altitude loss <= 1 m, tilt <= 15 deg, no non-finite value.",
        "",
    ]
    lines += paper_compare.section(suites, fit, fit_available)
    for s in suites:
        lines += [f"## Configuration `{s.name}`: airframe `{s.airframe_label}`, preset `{s.preset}`", "",
                  "### Table 5", ""] + _table5(s) + [""]
        lines += ["### Recovery", "", "| run | settle s | altitude loss m | max abs Vy m/s | max abs Vz m/s | "
                  "recovered | QP failures | solve median ms | solve p99 ms |", "|---|---|---|---|---|---|---|---|---|"]
        for k, m in s.metrics.items():
            st = "-" if m["settle_time_s"] is None else f"{m['settle_time_s']:.2f}"
            lines.append(f"| {k[0]} {k[1]} {k[2]} | {st} | {m['altitude_loss_m']:.3f} | {m['max_abs_vy_m_s']:.3f} | "
                         f"{m['max_abs_vz_m_s']:.3f} | {m['recovered']} | {m['qp_failures']} | "
                         f"{m['solve_ms']['median']:.3f} | {m['solve_ms']['p99']:.3f} |")
        lines += ["", "### Every shipped controller on the paper's cases", "",
                  "The adaptive LPV-MPC (AMPC), the conventional MPC (model fixed at rho = 1) and the gain-scheduled "
                  "LQR baseline (autopilot/lqr.py: the same model at the failure trim, Table 4's Q and R on an "
                  "infinite horizon, the same eq. (15) references and eq. (14) clipping, no constraint in the gain), "
                  "each selected with `--controller` (docs/controllers.md).", "",
                  "| case | controller | RMSE sum | peak power %, eq. (10) (motor) | max abs Vy m/s | altitude loss m "
                  "| settle s | recovered |", "|---|---|---|---|---|---|---|---|"]
        for c in CASES:
            for k in CONTROLLERS:
                m = s.metrics[(c, k, "nonlinear")]
                st = "-" if m["settle_time_s"] is None else f"{m['settle_time_s']:.2f}"
                lines.append(f"| {c} | {k.upper()} | {m['rmse']['sum']:.4f} | {m['peak_motor_power_eq10_pct']:.1f} "
                             f"({TAGS[m['peak_power_eq10_motor'] - 1]}) | {m['max_abs_vy_m_s']:.3f} | "
                             f"{m['altitude_loss_m']:.3f} | {st} | {m['recovered']} |")
        lines += ["", "### Adaptive against conventional MPC, per channel", ""] + _per_channel(s)
        lines += ["", "### Energy and hover endurance", ""] + _energy(s)
        lines += ["", "### The paper's claims", "", "| claim | holds | evidence |", "|---|---|---|"]
        for claim, ok, ev in _claims(s):
            lines.append(f"| {claim} | {'holds' if ok else '**does not hold**'} | {ev} |")
        lines += ["", "### Figures", ""]
        for path in _figures(s, figdir):
            lines.append(f"![{path.stem}](figures/{path.name})")
        lines.append("")
    lines += _discussion(suites, fit)
    out = docs / "results.md"
    out.write_text("\n".join(lines) + "\n")
    (docs / "results.json").write_text(json.dumps(
        {s.name: {"/".join(k): m for k, m in s.metrics.items()} for s in suites}, indent=1) + "\n")
    return out
