"""The paper, the paper-fit configuration and today's side by side: the first section of docs/results.md.

Every published number of ``sitl.paper_targets.targets()`` beside our value in each report configuration
(``gcs_tools.paper_report``), with its residual, and the issue's acceptance targets (PASS / MISS) with the cases
the fit held out (docs/fit/fit.json ``held_out``) reported separately as the check. Nothing here runs a
simulation: everything is read from a suite's metrics (``sitl.paper_targets.observe``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from sitl.paper_targets import COLUMNS, FIG5, PAPER_TABLE5, TAGS, Target, observe, peak_rotor_matches, targets

PAPER_FIT = "paper-fit"  # the configuration (and the packaged airframe and preset) sitl.fit writes
TODAY = "paper"  # today's configuration: the default airframe with Table 4 exactly


def paper_fit_available() -> bool:
    """Both packaged files of the fit exist: evtol/data/paper-fit.toml and autopilot/presets/paper-fit.toml."""
    from autopilot.config import preset_names
    from evtol.airframe import airframe_names

    return PAPER_FIT in airframe_names() and PAPER_FIT in preset_names()


def load_fit_info(path: Path) -> dict | None:
    """docs/fit/fit.json (None when absent). Raises ValueError when it is not a JSON object or its
    ``held_out`` is not a list of Table 5 columns."""
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON: {exc}") from None
    if not isinstance(info, dict):
        raise ValueError(f"{path}: expected a JSON object")
    held = info.get("held_out", [])
    if not isinstance(held, list) or any(h not in COLUMNS for h in held):
        raise ValueError(f"{path}: held_out must be a list of Table 5 columns ({', '.join(COLUMNS)}), got {held!r}")
    return info


def suite_observations(suite) -> dict[str, float]:
    """``observe`` of a suite (anything with ``metrics`` and ``results``, keyed (case, controller, plant))."""
    return observe(suite.metrics, suite.results.get(FIG5))


def ordered(suites: list) -> list:
    """paper-fit first, today's (``paper``) next, the others in their order."""
    rank = {PAPER_FIT: 0, TODAY: 1}
    return sorted(suites, key=lambda s: rank.get(s.name, 2))


def label(name: str) -> str:
    return "today's (preset `paper`)" if name == TODAY else f"`{name}`"


# --------------------------------------------------------------------------------------- residuals
def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def residual(t: Target, ours: float | None) -> tuple[float | None, str]:
    """Our value against the paper's: ``(value, kind)``; kind "pt" (percentage points, for the quantities that
    are themselves percentages: the eq. (10) peaks, the adaptive gain), "%" ((ours - paper) / paper, where the
    paper's value is nonzero) or "abs" (ours - paper, where it is zero). None when we have no finite value."""
    if not _finite(ours):
        return None, ""
    if t.unit == "%":
        return ours - t.paper, "pt"
    if t.paper != 0.0:
        return 100.0 * (ours - t.paper) / t.paper, "%"
    return ours - t.paper, "abs"


def _decimals(t: Target) -> int:
    if t.name.startswith("t5."):
        return 4
    if t.name.startswith(("max_vy.", "fig5.vz_drop")):
        return 3
    if t.name.startswith(("fig5.settle", "fig5.rotor16")):
        return 2
    return 1


def fmt_value(t: Target, v: float | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if math.isinf(v):
        return "not settled" if t.name == "fig5.settle_s" else "non-finite"
    return f"{v:+.{_decimals(t)}f}" if t.name.startswith("gain.") else f"{v:.{_decimals(t)}f}"


def fmt_residual(t: Target, ours: float | None) -> str:
    r, kind = residual(t, ours)
    if r is None:
        return "-"
    if kind == "pt":
        return f"{r:+.1f} pt"
    if kind == "%":
        return f"{r:+.1f}%"
    return f"Δ {r:+.{_decimals(t)}f}"


# ------------------------------------------------------------------------------------ side by side
def side_by_side_rows(columns: list[tuple[str, dict]], held_out=()) -> list[list[str]]:
    """One row per target (label, unit, paper, then our value and residual per column ``(name, observations)``),
    then the peak-power rotor of each Table 5 column (ours against the paper's, match yes / no). A row whose
    Table 5 column is held out is marked."""
    rows = []
    for t in targets():
        mark = " *(held out)*" if t.column in held_out else ""
        row = [t.label + mark, t.unit, fmt_value(t, t.paper)]
        for _, obs in columns:
            row += [fmt_value(t, obs.get(t.name)), fmt_residual(t, obs.get(t.name))]
        rows.append(row)
    for col in COLUMNS:
        mark = " *(held out)*" if col in held_out else ""
        row = [f"{col} peak power rotor, eq. (10){mark}", "rotor", PAPER_TABLE5[col]["peak_rotor"]]
        for _, obs in columns:
            m = obs.get(f"peak_motor.{col}")
            row += ["-", "-"] if m is None else [TAGS[m - 1], "match" if peak_rotor_matches(col, m) else "no match"]
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------- verdicts
@dataclass(frozen=True)
class Verdict:
    """One of the issue's targets for one configuration: what is checked, the bound, our value(s), met."""

    label: str
    bound: str
    value: str
    ok: bool
    held_out: bool


def _by_name() -> dict[str, Target]:
    return {t.name: t for t in targets()}


def _per_column(tg: dict, obs: dict, cols: list[str], prefix: str, what: str, bound: str, held: bool) -> Verdict:
    parts, bad = [], 0
    for col in cols:
        t = tg[f"{prefix}.{col}"]
        v = obs.get(t.name)
        parts.append(f"{col.removesuffix('.sum')} {fmt_residual(t, v)}")
        bad += not t.met(v)
    return Verdict(what, bound, ", ".join(parts), bad == 0, held)


def _rotor(obs: dict, cols: list[str], what: str, held: bool) -> Verdict:
    parts, bad = [], 0
    for col in cols:
        m = obs.get(f"peak_motor.{col}")
        ok = peak_rotor_matches(col, m)
        parts.append(f"{col} {'-' if m is None else TAGS[m - 1]} ({'yes' if ok else 'no'})")
        bad += not ok
    return Verdict(what, "the paper's rotor", ", ".join(parts), bad == 0, held)


def verdicts(obs: dict, held_out=()) -> list[Verdict]:
    """The issue's targets on one configuration's observations: every fitted Table 5 column's sum within 20% of
    the paper's, its eq. (10) peak within 10 points and on the paper's rotor; fig5's V_z drop within 20% (both
    plants); rotors 1 and 6 within 2 rad/s through fig5; the adaptive MPC below the conventional one on the
    failure-driven channels by at least the paper's margin. Then the same Table 5 checks on the held-out
    columns, and whether all of those hold (the held-out check). Without a held-out split: one group."""
    tg = _by_name()
    fitted = [c for c in COLUMNS if c not in held_out]
    held = [c for c in COLUMNS if c in held_out]
    out: list[Verdict] = []
    for cols, is_held in ((fitted, False), (held, True)):
        if not cols:
            continue
        which = "every held-out column" if is_held else ("every fitted column" if held else "every column")
        out.append(_per_column(tg, obs, [f"{c}.sum" for c in cols], "t5", f"Table 5 sum within 20% of the "
                               f"paper's, {which}", "±20%", is_held))
        out.append(_per_column(tg, obs, cols, "peak", f"Peak power by eq. (10) within 10 points of the paper's, "
                               f"{which}", "±10 pt", is_held))
        out.append(_rotor(obs, cols, f"Peak power on the paper's rotor, {which}", is_held))
        if not is_held:
            out += _run_targets(tg, obs, held_out)
    if held:
        hv = [v for v in out if v.held_out]
        out.append(Verdict("The held-out columns within the same bounds as the fitted ones (the check)",
                           "all of the above", f"{sum(v.ok for v in hv)} of {len(hv)} hold", all(v.ok for v in hv),
                           True))
    return out


def _run_targets(tg: dict, obs: dict, held_out) -> list[Verdict]:
    out = []
    for plant in ("nonlinear", "lpv"):
        t = tg[f"fig5.vz_drop.{plant}"]
        v = obs.get(t.name)
        out.append(Verdict(f"fig5 max V_z drop within 20% of the paper's ({plant} plant)",
                           f"{t.paper:.3f} m/s ±20%", f"{fmt_value(t, v)} m/s ({fmt_residual(t, v)})", t.met(v),
                           t.column in held_out))
    t = tg["fig5.rotor16_gap"]
    v = obs.get(t.name)
    out.append(Verdict("Rotors 1 and 6 within 2 rad/s of each other through fig5", f"≤ {t.paper:g} rad/s",
                       f"{fmt_value(t, v)} rad/s", t.met(v), t.column in held_out))
    t = tg["gain.failure_pct"]
    v = obs.get(t.name)
    out.append(Verdict("Case 3: AMPC below MPC on the failure-driven channels (V_x + V_y + V_z + roll rate) by at "
                       "least the paper's margin", f"≥ {t.paper:+.1f}%", f"{fmt_value(t, v)}%", t.met(v),
                       t.column in held_out))
    return out


def _verdict_table(cols: list[tuple[str, list[Verdict]]], held: bool) -> list[str]:
    head = "| target | bound | " + " | ".join(f"{label(n)} | verdict" for n, _ in cols) + " |"
    lines = [head, "|---|---" + "|---|---" * len(cols) + "|"]
    rows = [i for i, v in enumerate(cols[0][1]) if v.held_out == held]
    for i in rows:
        v0 = cols[0][1][i]
        cells = [f"{vs[i].value} | {'PASS' if vs[i].ok else '**MISS**'}" for _, vs in cols]
        lines.append(f"| {v0.label} | {v0.bound} | " + " | ".join(cells) + " |")
    return lines


# ----------------------------------------------------------------------------------------- section
def section(suites: list, fit: dict | None = None, fit_available: bool | None = None) -> list[str]:
    """The "Paper, paper-fit and today's side by side" section of docs/results.md (markdown lines)."""
    suites = ordered(suites)
    names = [s.name for s in suites]
    have_fit = PAPER_FIT in names
    held = tuple(fit.get("held_out", [])) if (fit and have_fit) else ()
    columns = [(s.name, suite_observations(s)) for s in suites]
    lines = ["## Paper, paper-fit and today's side by side", ""]
    desc = []
    for s in suites:
        what = {PAPER_FIT: "the parameters the paper does not publish fitted to the numbers below by "
                           "`python -m sitl.fit`", TODAY: "Table 4 exactly on our reconstructed airframe"}
        desc.append(f"{label(s.name)}: airframe `{s.airframe or 'hexa_evtol'}`, preset `{s.preset}`"
                    + (f" ({what[s.name]})" if s.name in what else ""))
    lines.append("Every number the paper publishes (`sitl.paper_targets.targets()`) beside ours in each "
                 "configuration of this run: " + "; ".join(desc) + ".")
    if not have_fit:
        why = ("not in this run (deselected)" if (fit_available if fit_available is not None else
                                                  paper_fit_available())
               else "absent (evtol/data/paper-fit.toml and autopilot/presets/paper-fit.toml are written by "
                    "`python -m sitl.fit`)")
        lines += ["", f"**The `paper-fit` configuration is {why}**: the paper is compared with today's only."]
    lines += ["", "Residual: (ours - paper) / paper in %; where the paper's value is 0, the difference in the row's "
              "unit (Δ); for the quantities that are percentages themselves (the eq. (10) peaks, the adaptive "
              "gain), the difference in points (pt)."]
    if have_fit and fit:
        lines += ["", _fit_text(fit), ""] + fit_tables(fit)
    elif have_fit:
        lines += ["", "docs/fit/fit.json not found: no held-out split to report."]
    head = "| number | unit | paper | " + " | ".join(f"{label(n)} | residual" for n, _ in columns) + " |"
    lines += ["", "### Every published number", "", head, "|---|---|---" + "|---|---" * len(columns) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in side_by_side_rows(columns, held)]
    per = [(n, verdicts(obs, held)) for n, obs in columns]
    lines += ["", "### The targets", "", "The issue's acceptance targets, PASS or MISS as measured" +
              (f"; the columns the fit held out ({', '.join(held)}) are reported separately below." if held else
               ".") + (" They are set for `paper-fit`; the other configurations are given for comparison."
                       if have_fit and len(per) > 1 else ""), ""]
    lines += _verdict_table(per, held=False)
    if held:
        lines += ["", "#### The held-out columns (not used by the fit: the check)", ""]
        lines += _verdict_table(per, held=True)
    return lines + [""]


def _fit_text(fit: dict) -> str:
    held = fit.get("held_out", [])
    params = fit.get("params", {})
    ps = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {json.dumps(v)}" for k, v in params.items())
    wall = fit.get("wall_s")
    return (f"The fit (docs/fit/fit.json): `{fit.get('command', '?')}`"
            + (f", {wall:.0f} s wall" if isinstance(wall, (int, float)) else "")
            + f"; held out: {', '.join(held) if held else 'none'} (marked *held out* below: not used by the fit)"
            + (f"; fitted parameters: {ps}" if ps else "") + ".")


def fit_tables(fit: dict) -> list[str]:
    """The fitted values against today's with their ranges (sitl.fit_model.PARAMS), the cost before and after,
    and the cost with each yaw model (fit.json ``yaw_profile``): the evidence for the model the fit selects."""
    from sitl.fit_model import PARAMS

    params = fit.get("params", {})
    today = fit.get("today", {})
    free = set(fit.get("free", params))
    lines = ["### The fit", "", "| parameter | what | fitted | today's | range | fitted? |",
             "|---|---|---|---|---|---|"]
    for p in PARAMS:
        if p.name not in params:
            continue
        rng = f"{p.lower:.3g} .. {p.upper:.3g}" + (" (log)" if p.log else "")
        fitted = "yes" if p.name in free else "no (held at today's)"
        lines.append(f"| `{p.name}` | {p.doc} | {params[p.name]:.4g} | {today.get(p.name, p.today):.4g} | {rng} | "
                     f"{fitted} |")
    cost = [(k, fit.get(k)) for k in ("cost_today", "cost_best_start", "cost_fit")]
    if all(isinstance(v, (int, float)) for _, v in cost):
        lines += ["", f"Cost (half the sum of squared weighted residuals over the fit's targets, Table 2 trims "
                      f"within 0.5% as a penalty): today's {cost[0][1]:.3f}, best start {cost[1][1]:.3f}, fitted "
                      f"{cost[2][1]:.3f}; {fit.get('evaluations', '?')} candidates flown; Table 2 trims' worst "
                      f"deviation {fit.get('trim_dev_pct', float('nan')):.3f}%."]
    prof = fit.get("yaw_profile")
    if prof:
        lines += ["", "The yaw model (`effects.torque_reaction`, docs/model.md) switched with every other value at "
                      "the fit: the cost of each model and which of the fit's runs recover.", "",
                  "| yaw model | share f | cost | runs recovered |", "|---|---|---|---|"]
        names = {0.0: "drag torque", 0.5: "both (half the spin-up reaction)", 1.0: "motor torque reaction"}
        for row in prof:
            rec = row.get("recovered", {})
            lines.append(f"| {names.get(row['yaw_reaction'], 'share')} | {row['yaw_reaction']:g} | "
                         f"{row['cost']:.3f} | {sum(bool(v) for v in rec.values())} of {len(rec)} |")
    return lines
