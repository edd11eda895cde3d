"""python -m sitl.campaign report RESULTS [--out DIR] [--worst N]: a campaign's results as markdown and figures.

Writes DIR/report.md with, from the rows of RESULTS (a results CSV of ``python -m sitl.campaign``):

- what the campaign varied (every axis with more than one value) and the outcome counts per controller;
- ``outcome_map.png``: motor x remaining power, per controller, the share of runs that survived and that
  recovered (over the other axes: gusts, mismatch, ...), the commonest outcome's letter in each cell;
- ``altitude_loss.png`` and ``peak_power_eq10.png``: the worst altitude loss and the worst peak motor power by
  the paper's eq. (10) in each cell, per controller;
- ``controllers.png`` and a table: the controllers on the same cases (the rows that differ only in the
  controller), outcome counts, median and worst figures, and in how many cases their outcomes differ;
- the survivable envelope: per controller, gust and mismatch level, the least remaining power each motor can
  be cut to with every run at that power and above surviving (and recovering);
- the worst cases, worst outcome first, each with the ``python -m sitl.run`` command (and files in DIR/cases)
  that flies it again.

Power values are taken as they are when a campaign has at most ``MAX_LEVELS`` of them, else binned by 0.1.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from evtol.cli import CliError, Parser
from sitl.campaigns.outcomes import OUTCOMES, SEVERITY
from sitl.campaigns.spec import AXES, RunSpec, mismatch_label, plant_airframe
from sitl.campaigns.store import SPEC_COLUMNS, StoreError, read_rows

MAX_LEVELS = 21
LETTER = {"recovered": "R", "yaw-spin": "Y", "survived": "S", "lost": "L", "failed": "F"}


def spec_of(row: dict) -> RunSpec:
    """The RunSpec of a row."""
    return RunSpec(**{k: row[k] for k in SPEC_COLUMNS})


def power_level(p: float, levels: list[float] | None) -> float:
    """The power's level: itself when the campaign has few values, else its 0.1 bin's centre."""
    if levels is not None:
        return p
    return min(0.95, math.floor(p * 10) / 10 + 0.05)


def power_levels(rows: list[dict]) -> list[float]:
    """The sorted power levels of the failed-motor rows."""
    vals = sorted({r["power"] for r in rows if r["motor"]})
    if len(vals) <= MAX_LEVELS:
        return vals
    return sorted({power_level(v, None) for v in vals})


def _few(rows: list[dict]) -> list[float] | None:
    vals = {r["power"] for r in rows if r["motor"]}
    return sorted(vals) if len(vals) <= MAX_LEVELS else None


def cell_table(rows: list[dict], controller: str, value) -> np.ndarray:
    """(6, n_levels) array of ``value(rows in the cell)`` for one controller (nan for an empty cell)."""
    levels = power_levels(rows)
    few = _few(rows)
    cells: dict[tuple[int, float], list[dict]] = defaultdict(list)
    for r in rows:
        if r["motor"] and r["controller"] == controller:
            cells[(r["motor"], power_level(r["power"], few))].append(r)
    out = np.full((6, len(levels)), np.nan)
    for (m, p), rs in cells.items():
        out[m - 1, levels.index(p)] = value(rs)
    return out


def _finite_max(rs: list[dict], key: str) -> float:
    vals = [r[key] for r in rs if r[key] is not None and math.isfinite(r[key])]
    return max(vals) if vals else np.nan


def _plt():
    """matplotlib.pyplot on the Agg backend (no screen)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _heat(ax, data: np.ndarray, levels: list[float], title: str, fmt: str, cmap: str, vmin=None, vmax=None,
          text: np.ndarray | None = None) -> object:
    im = ax.imshow(data, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_xticks(range(len(levels)), [f"{p:g}" for p in levels], fontsize=7)
    ax.set_yticks(range(6), [str(m) for m in range(1, 7)])
    ax.set_xlabel("remaining power fraction")
    ax.set_ylabel("failed motor")
    ax.set_title(title, fontsize=9)
    for i in range(data.shape[0]):
        for j in range(data.shape[1]):
            label = text[i, j] if text is not None else (fmt.format(data[i, j]) if np.isfinite(data[i, j]) else "")
            if label:
                ax.text(j, i, label, ha="center", va="center", fontsize=6)
    return im


def _controllers(rows: list[dict]) -> list[str]:
    order = ["ampc", "mpc", "lqr"]
    names = sorted({r["controller"] for r in rows}, key=lambda c: (order.index(c) if c in order else 9, c))
    return names


def figure_outcome_map(rows: list[dict], path: Path) -> None:
    plt = _plt()

    ctls = _controllers(rows)
    levels = power_levels(rows)
    fig, axes = plt.subplots(2, len(ctls), figsize=(4.2 * len(ctls), 6.8), squeeze=False, layout="constrained")
    for j, c in enumerate(ctls):
        surv = cell_table(rows, c, lambda rs: np.mean([r["outcome"] in ("recovered", "yaw-spin", "survived")
                                                       for r in rs]))
        rec = cell_table(rows, c, lambda rs: np.mean([r["outcome"] == "recovered" for r in rs]))
        common = cell_table(rows, c, lambda rs: OUTCOMES.index(Counter(r["outcome"] for r in rs).most_common(1)[0][0]))
        letters = np.full(surv.shape, "", dtype=object)
        for i, k in zip(*np.nonzero(np.isfinite(common)), strict=True):
            letters[i, k] = f"{LETTER[OUTCOMES[int(common[i, k])]]}\n{surv[i, k]:.2f}"
        _heat(axes[0, j], surv, levels, f"{c}: share survived", "", "RdYlGn", 0, 1,
              letters)
        im = _heat(axes[1, j], rec, levels, f"{c}: share recovered", "{:.2f}", "RdYlGn", 0, 1)
    fig.colorbar(im, ax=axes, shrink=0.6, label="share of the cell's runs")
    fig.suptitle("share of each cell's runs that survived (top; letter: the commonest outcome, R recovered, "
                 "Y yaw-spin, S survived, L lost, F failed) and that recovered (bottom)", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_heat(rows: list[dict], key: str, label: str, fmt: str, path: Path) -> None:
    plt = _plt()

    ctls = _controllers(rows)
    levels = power_levels(rows)
    tables = [cell_table(rows, c, lambda rs: _finite_max(rs, key)) for c in ctls]
    vmax = np.nanmax([np.nanmax(t) if np.isfinite(t).any() else 0 for t in tables]) or 1.0
    fig, axes = plt.subplots(1, len(ctls), figsize=(4.2 * len(ctls), 3.8), squeeze=False, layout="constrained")
    for j, (c, t) in enumerate(zip(ctls, tables, strict=True)):
        im = _heat(axes[0, j], t, levels, f"{c}: worst {label}", fmt, "viridis", 0, vmax)
    fig.colorbar(im, ax=axes, shrink=0.8, label=label)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def paired_cases(rows: list[dict]) -> dict[tuple, dict[str, dict]]:
    """Case (the spec without the controller) -> controller -> row, for cases every controller flew."""
    ctls = set(_controllers(rows))
    by_case: dict[tuple, dict[str, dict]] = defaultdict(dict)
    for r in rows:
        by_case[tuple(r[k] for k in SPEC_COLUMNS if k != "controller")][r["controller"]] = r
    return {k: v for k, v in by_case.items() if set(v) == ctls}


def figure_controllers(pairs: dict, ctls: list[str], path: Path) -> None:
    plt = _plt()

    base = ctls[0]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for key, label, ax in (("altitude_loss_m", "altitude loss, m", axes[0]),
                           ("peak_motor_power_eq10_pct", "peak motor power eq. (10), % of hover", axes[1])):
        for c in ctls[1:]:
            xs = [v[base][key] for v in pairs.values() if v[base][key] is not None and v[c][key] is not None]
            ys = [v[c][key] for v in pairs.values() if v[base][key] is not None and v[c][key] is not None]
            ax.scatter(xs, ys, s=8, alpha=0.6, label=c)
        lims = ax.get_xlim()
        ax.plot(lims, lims, "k--", lw=0.8)
        ax.set_xlabel(f"{base}: {label}")
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
        if key == "altitude_loss_m":
            ax.set_xscale("symlog", linthresh=0.01)
            ax.set_yscale("symlog", linthresh=0.01)
            ax.set_xlim(left=0)
            ax.set_ylim(bottom=0)
    fig.suptitle(f"the same cases, each controller against {base}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def envelope(rows: list[dict], ok) -> dict[tuple, dict[int, float | None]]:
    """(controller, gust, mismatch, other failure settings) -> motor -> the least power p of the campaign such
    that every run of the group at power >= p satisfies ``ok`` (None: not even the highest power does)."""
    groups: dict[tuple, dict[int, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if not r["motor"]:
            continue
        s = spec_of(r)
        level = (r["controller"], f"pitch {s.pitch_rate_deg_s:g} roll {s.roll_rate_deg_s:g} deg/s", mismatch_label(s),
                 f"motor {s.motor2} at {100 * s.power2:g}%" if s.motor2 else "none",
                 f"at {s.at_s:g} s, ramp {s.ramp_s:g} s")
        groups[level][r["motor"]].append(r)
    out: dict[tuple, dict[int, float | None]] = {}
    for level, motors in sorted(groups.items()):
        env: dict[int, float | None] = {}
        for m, rs in motors.items():
            least = None
            for p in sorted({r["power"] for r in rs}, reverse=True):
                if all(ok(r) for r in rs if r["power"] == p):
                    least = p
                else:
                    break
            env[m] = least
        out[level] = env
    return out


def figure_envelope(env: dict, path: Path, title: str) -> None:
    """The envelope as a map: one row per level (controller, gust, mismatch, ...), one column per motor, the least
    remaining power in each cell ('-' where not even the highest power tested holds)."""
    plt = _plt()
    levels = list(env)
    varying = [i for i in range(len(levels[0])) if i == 0 or len({lv[i] for lv in levels}) > 1]
    data = np.array([[np.nan if env[lv].get(m) is None else env[lv][m] for m in range(1, 7)] for lv in levels])
    text = np.array([["-" if m in env[lv] and env[lv][m] is None else ("" if m not in env[lv] else f"{env[lv][m]:g}")
                      for m in range(1, 7)] for lv in levels], dtype=object)
    fig, ax = plt.subplots(figsize=(7.5, 1.2 + 0.32 * len(levels)), layout="constrained")
    im = ax.imshow(data, aspect="auto", cmap="RdYlGn_r", vmin=0, vmax=1)
    ax.set_xticks(range(6), [f"{m} {n}" for m, n in zip(range(1, 7), ("FR", "FL", "MR", "ML", "RR", "RL"),
                                                       strict=True)])
    ax.set_yticks(range(len(levels)), [", ".join(lv[i] for i in varying) for lv in levels], fontsize=7)
    for r in range(len(levels)):
        for c in range(6):
            ax.text(c, r, text[r, c], ha="center", va="center", fontsize=7)
    ax.set_xlabel("failed motor")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="least remaining power fraction")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _md_table(header: list[str], body: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return "\n".join(lines)


def _fmt(v, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def varied_axes(rows: list[dict]) -> list[list]:
    """[axis name, meaning, its values] for every axis (and setting) with more than one value."""
    out = []
    for a in AXES:
        vals = sorted({r[a.name] for r in rows}, key=lambda v: (isinstance(v, str), v))
        if len(vals) > 1:
            shown = ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in vals[:12])
            out.append([a.name, a.doc, shown + (f", ... ({len(vals)} values)" if len(vals) > 12 else "")])
    return out


def worst_rows(rows: list[dict], n: int) -> list[dict]:
    """The n worst flown rows (failed runs are listed apart): worst outcome first, then the largest altitude loss
    and tilt."""
    def key(r):
        return (SEVERITY[r["outcome"]], -(r["altitude_loss_m"] or 0.0), -(r["max_tilt_deg"] or 0.0), r["index"])

    return sorted((r for r in rows if r["outcome"] != "failed"), key=key)[:n]


def write_report(results: Path, out: Path, n_worst: int = 10) -> Path:
    """Write out/report.md and its figures from the rows of ``results``; returns the markdown's path."""
    from evtol.airframe import load_airframe
    from sitl.campaigns.replay import write_replay

    rows = read_rows(results)
    if not rows:
        raise StoreError(f"{results}: no rows")
    out.mkdir(parents=True, exist_ok=True)
    ctls = _controllers(rows)
    failed_motor = [r for r in rows if r["motor"]]
    md = [f"# Campaign report: {results.name}", "",
          f"{len(rows)} runs from `{results}`, each {_fmt(rows[0]['duration_s'], 1)} s simulated (preset "
          f"{', '.join(sorted({r['preset'] for r in rows}))}, failure status "
          f"{', '.join(sorted({'detector' if r['detector'] else 'known' for r in rows}))}). Outcome criteria: "
          "docs/campaigns.md (recovered: everything settled; yaw-spin: saved with the yaw given up; survived: "
          "bounded altitude loss, tilt and drift; lost: not survived; failed: the run raised twice).", ""]
    md += ["## What the campaign varied", "", _md_table(["axis", "meaning", "values"], varied_axes(rows)), ""]
    body = []
    for c in ctls:
        cnt = Counter(r["outcome"] for r in rows if r["controller"] == c)
        body.append([c, sum(cnt.values()), *[cnt.get(o, 0) for o in OUTCOMES]])
    md += ["## Outcomes", "", _md_table(["controller", "runs", *OUTCOMES], body), ""]
    if failed_motor:
        figure_outcome_map(rows, out / "outcome_map.png")
        figure_heat(rows, "altitude_loss_m", "altitude loss, m", "{:.2f}", out / "altitude_loss.png")
        figure_heat(rows, "peak_motor_power_eq10_pct", "peak motor power eq. (10), %", "{:.0f}",
                    out / "peak_power_eq10.png")
        md += ["## Survival and recovery over motor x remaining power", "",
               "Each cell gathers the runs of that motor and power over every other axis (gusts, mismatch, ...).",
               "", "![outcome map](outcome_map.png)", "",
               "## Altitude loss and peak motor power (worst of each cell)", "",
               "![altitude loss](altitude_loss.png)", "", "![peak power](peak_power_eq10.png)", ""]
    pairs = paired_cases(rows)
    if len(ctls) > 1 and pairs:
        figure_controllers(pairs, ctls, out / "controllers.png")
        body = []
        for c in ctls:
            rs = [v[c] for v in pairs.values()]
            cnt = Counter(r["outcome"] for r in rs)
            alt = [r["altitude_loss_m"] for r in rs if r["altitude_loss_m"] is not None]
            pk = [r["peak_motor_power_eq10_pct"] for r in rs if r["peak_motor_power_eq10_pct"] is not None]
            rm = [r["rmse_sum"] for r in rs if r["rmse_sum"] is not None and math.isfinite(r["rmse_sum"])]
            body.append([c, len(rs), *[cnt.get(o, 0) for o in OUTCOMES],
                         _fmt(float(np.median(alt)) if alt else None), _fmt(max(alt) if alt else None),
                         _fmt(float(np.median(pk)) if pk else None, 1), _fmt(float(np.median(rm)) if rm else None)])
        differ = sum(len({v[c]["outcome"] for c in ctls}) > 1 for v in pairs.values())
        md += ["## Controllers on the same cases", "",
               f"{len(pairs)} cases flown by every controller ({', '.join(ctls)}); in {differ} of them the "
               "outcomes differ.", "",
               _md_table(["controller", "cases", *OUTCOMES, "median alt loss m", "worst alt loss m",
                          "median peak eq.(10) %", "median RMSE sum"], body), "",
               "![controllers](controllers.png)", ""]
    if failed_motor:
        for title, ok, fname in (
                ("survived", lambda r: r["outcome"] in ("recovered", "yaw-spin", "survived"), "envelope_survived.png"),
                ("recovered or yaw-spin", lambda r: r["outcome"] in ("recovered", "yaw-spin"),
                 "envelope_recovered.png")):
            env = envelope(rows, ok)
            figure_envelope(env, out / fname, f"least remaining power with every run {title}")
            names = ["controller", "gust", "mismatch", "second failure", "failure timing"]
            shown = [i for i in range(len(names)) if i == 0 or len({level[i] for level in env}) > 1]
            body = [[*[level[i] for i in shown], *[_fmt(env_m.get(m), 2) if m in env_m else "" for m in range(1, 7)]]
                    for level, env_m in env.items()]
            md += [f"## Survivable envelope: {title}", "",
                   f"The least remaining power fraction each motor can be cut to with every run at that power and "
                   f"above {title} ('-': not even the highest power tested), per controller, gust and mismatch.", "",
                   _md_table([*[names[i] for i in shown], *[f"motor {m}" for m in range(1, 7)]], body), "",
                   f"![envelope]({fname})", ""]
    af = load_airframe()
    body = []
    for r in worst_rows(rows, n_worst):
        s = spec_of(r)
        cmd = write_replay(s, af, plant_airframe(af, s), out / "cases")
        body.append([r["run_id"], r["outcome"], r["motor"], _fmt(r["power"], 2),
                     r["motor2"] or "", _fmt(s.pitch_rate_deg_s, 1), mismatch_label(s), r["controller"],
                     _fmt(r["altitude_loss_m"]), _fmt(r["max_tilt_deg"], 1),
                     _fmt(r["peak_motor_power_eq10_pct"], 1), f"`{cmd}`"])
    md += [f"## The {len(body)} worst cases", "",
           "Worst outcome first, then the largest altitude loss (failed runs are in the next section). Each command "
           "flies the run again in "
           "`sitl.run` (its --json metrics equal the row's); the files are in `cases/`.", "",
           _md_table(["run", "outcome", "motor", "power", "motor2", "pitch deg/s", "mismatch", "controller",
                      "alt loss m", "tilt deg", "peak eq.(10) %", "replay"], body), ""]
    failed = [r for r in rows if r["outcome"] == "failed"]
    if failed:
        groups: dict[str, list[dict]] = defaultdict(list)
        for r in failed:
            groups[r["error"] or ""].append(r)
        body = []
        for err, rs in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            cases = sorted({f"{r['controller']} m{r['motor']} p{r['power']:g}" for r in rs})
            first = spec_of(rs[0])
            cmd = write_replay(first, af, plant_airframe(af, first), out / "cases")
            body.append([len(rs), f"`{err}`", ", ".join(cases[:12]) + (" ..." if len(cases) > 12 else ""),
                         f"`{cmd}`"])
        md += ["## Failed runs (raised on both attempts)", "",
               _md_table(["runs", "error", "cases (controller, motor, power)", "replay the first"], body), ""]
    path = out / "report.md"
    path.write_text("\n".join(md))
    return path


def main(argv: list[str]) -> int:
    ap = Parser(prog="python -m sitl.campaign report", description="markdown and figures of a campaign's results")
    ap.add_argument("results", type=Path, help="a results CSV of python -m sitl.campaign")
    ap.add_argument("--out", type=Path, default=None, help="directory (default RESULTS' name + _report beside it)")
    ap.add_argument("--worst", type=int, default=10, help="how many worst cases to list (default 10)")
    args = ap.parse_args(argv)
    if not args.results.is_file():
        raise CliError(f"{args.results}: no such results file")
    if not 1 <= args.worst <= 1000:
        raise CliError("--worst must be in 1..1000")
    out = args.out or args.results.with_name(args.results.stem + "_report")
    try:
        path = write_report(args.results, out, args.worst)
    except (StoreError, ValueError) as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {path}")
    return 0

