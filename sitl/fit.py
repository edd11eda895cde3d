"""python -m sitl.fit: fit what the paper does not publish to what it does (issue 11, docs/results.md).

Fits the unpublished quantities of ``sitl.fit_model.PARAMS`` (the yaw model's reaction share, K, the hub
geometry, the motor power and torque caps, one scale per Table 4 weight group) to the paper's published
results (``sitl.paper_targets.targets()``: Table 5's RMSE values and sums, the eq. (10) peak powers, fig5's
V_z drop, settling and rotors 1 / 6, the case 1-3 maximum forward speeds, the adaptive MPC's margin), with
Table 2's trims held within 0.5%. Two cases are held out (``--hold-out``, default case2 and case6): their
targets are not in the fit and are reported as the check.

Least squares on relative errors (scipy.optimize.least_squares, trust region reflective, bounds [0, 1] on
the normalized parameters), started from the best of a seeded Latin-hypercube sample and today's values.
The forward-difference Jacobian's columns are flown in parallel (``--jobs``). Deterministic for a given seed.

    python -m sitl.fit --seed 1 --samples 24 --max-nfev 12 --jobs 2 --write

``--write`` writes evtol/data/paper-fit.toml, autopilot/presets/paper-fit.toml and docs/fit/fit.json under
``--root`` (default: this checkout).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from evtol.cli import CliError, Parser, int_in, positive_seconds, run_cli
from sitl.fit_model import (
    PARAM_BY_NAME,
    PARAMS,
    TRIM_BOUND_PCT,
    FitParam,
    airframe_toml,
    configure,
    evaluate,
    preset_toml,
    today_values,
)
from sitl.paper_targets import COLUMNS, FIG5, FIG5_LPV, TARGET_RUNS, Target, targets

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_HOLD_OUT = ("case2", "case6")
#: Forward-difference step on the normalized parameters (z in [0, 1]): large enough to step over the
#: closed loop's small non-smooth kinks (QP active sets, saturation), small against the ranges.
DIFF_STEP = 0.05


def _column_case(column: str) -> str:
    return column.split("_")[0]


def fit_targets(hold_out: tuple[str, ...]) -> list[Target]:
    """The targets the fit uses: every target not read from a held-out case."""
    return [t for t in targets() if _column_case(t.column) not in hold_out]


def runs_for(chosen: list[Target]) -> tuple[tuple[str, str, str], ...]:
    """The runs the chosen targets need, in TARGET_RUNS order."""
    cols = {t.column for t in chosen}
    need = set()
    for c in cols:
        if c == "fig5":
            need |= {FIG5, FIG5_LPV}
        elif c in COLUMNS:
            need.add(COLUMNS[c])
        if c == "case3_mpc":
            need.add(COLUMNS["case3"])
    return tuple(k for k in TARGET_RUNS if k in need)


def _pool(jobs: int):
    """``jobs`` spawned worker processes (multiprocessing.Pool, so ``terminate`` ends them), None for 1."""
    return get_context("spawn").Pool(jobs) if jobs > 1 else None


def _eval_job(args: tuple) -> dict:
    """One candidate in a worker. A candidate the model cannot fly (an exception in a run) scores every target
    at its cap and says why in the log, instead of stopping the fit."""
    values, runs, duration_s = args
    try:
        return evaluate(values, runs, duration_s)
    except Exception as exc:  # noqa: BLE001 - reported with the evaluation, the fit goes on
        return {"obs": {}, "trim_dev_pct": math.inf, "recovered": {}, "wall_s": 0.0,
                "error": f"{type(exc).__name__}: {exc}"}


@dataclass
class Problem:
    """The fit's objective over z in [0, 1]^d: the free parameters ``free`` (the others at ``fixed``)."""

    free: tuple[FitParam, ...]
    fixed: dict[str, float]
    chosen: list[Target]
    runs: tuple[tuple[str, str, str], ...]
    duration_s: float | None
    pool: object | None  # a multiprocessing Pool (map), or None to fly in this process
    cache: dict = field(default_factory=dict)
    log: object = print
    evaluations: int = 0

    def values(self, z: np.ndarray) -> dict[str, float]:
        return self.fixed | {p.name: p.value(zi) for p, zi in zip(self.free, z, strict=True)}

    def residuals_of(self, ev: dict) -> np.ndarray:
        r = [t.residual(ev["obs"].get(t.name, math.nan)) for t in self.chosen]
        dev = ev["trim_dev_pct"]
        r.append(10.0 if not math.isfinite(dev) else 10.0 * math.tanh(max(dev - TRIM_BOUND_PCT, 0.0) / 0.5 / 10.0))
        return np.array(r)

    def many(self, zs: list[np.ndarray]) -> list[np.ndarray]:
        """Residual vectors at several points (cached; the new ones flown in parallel)."""
        keys = [tuple(np.round(np.asarray(z, dtype=float), 12)) for z in zs]
        todo = [k for k in dict.fromkeys(keys) if k not in self.cache]
        jobs = [(self.values(np.array(k)), self.runs, self.duration_s) for k in todo]
        results = (self.pool.map(_eval_job, jobs, chunksize=1) if self.pool is not None
                   else [_eval_job(j) for j in jobs])
        for k, ev in zip(todo, results, strict=True):
            self.evaluations += 1
            res = self.residuals_of(ev)
            self.cache[k] = (res, ev)
            self.log(f"  eval {self.evaluations:4d}: cost {0.5 * float(res @ res):9.4f}  "
                     + " ".join(f"{p.name}={p.value(zi):.4g}" for p, zi in zip(self.free, k, strict=True))
                     + (f"  ({ev['error']})" if ev.get("error") else ""))
        return [self.cache[k][0] for k in keys]

    def fun(self, z: np.ndarray) -> np.ndarray:
        return self.many([z])[0]

    def jac(self, z: np.ndarray) -> np.ndarray:
        """Forward differences of step DIFF_STEP, stepping inward at an upper bound; columns in parallel."""
        steps = [DIFF_STEP if z[j] + DIFF_STEP <= 1.0 else -DIFF_STEP for j in range(len(z))]
        pts = [z]
        for j, h in enumerate(steps):
            zj = np.array(z, dtype=float)
            zj[j] += h
            pts.append(zj)
        f = self.many(pts)
        return np.column_stack([(f[j + 1] - f[0]) / steps[j] for j in range(len(z))])


#: Half-width (in z) of the second, local Latin-hypercube sample around the best start.
LOCAL_HALF_WIDTH = 0.12


def known_starts() -> list[dict[str, float]]:
    """Today's two configurations as fit parameters: the default airframe with preset ``paper`` (Table 4) and
    with preset ``calibrated`` (its pitch- and roll-rate weights as the rate scale)."""
    from autopilot.config import load_preset
    from autopilot.mpc import MpcWeights

    cal = load_preset("calibrated")
    rate = cal.get("MPC_Q_PITCHRT", MpcWeights().q_pitch_rate) / MpcWeights().q_pitch_rate
    return [today_values(), today_values() | {"q_rate_scale": rate}]


def latin_hypercube(d: int, n: int, seed: int) -> np.ndarray:
    """n seeded Latin-hypercube points in [0, 1]^d (scipy.stats.qmc)."""
    from scipy.stats import qmc

    return qmc.LatinHypercube(d=d, seed=seed).random(n) if n > 0 else np.empty((0, d))


def run_fit(free_names: list[str], *, hold_out: tuple[str, ...] = DEFAULT_HOLD_OUT, seed: int = 1,
            samples: int = 24, max_nfev: int = 12, jobs: int = 2, duration_s: float | None = None,
            runs: tuple | None = None, log=print) -> dict:
    """Fit ``free_names`` (the rest at today's values). Returns a JSON-able summary: the fitted values, the
    cost before and after, every target's value and residual with the fitted values (held-out included),
    the trims' deviation, the evaluations and the wall time."""
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    free = tuple(PARAM_BY_NAME[n] for n in free_names)
    chosen = fit_targets(hold_out)
    run_keys = runs_for(chosen) if runs is None else tuple(runs)
    chosen = [t for t in chosen if set(runs_for([t])) <= set(run_keys)]
    fixed = {n: v for n, v in today_values().items() if n not in free_names}
    pool = _pool(jobs)
    try:
        prob = Problem(free, fixed, chosen, run_keys, duration_s, pool, log=log)
        known = [np.array([p.z(v[p.name]) for p in free]) for v in known_starts()]
        global_lhs = list(latin_hypercube(len(free), samples, seed))
        log(f"sitl.fit: {len(free)} parameters, {len(chosen)} targets, {len(run_keys)} runs per evaluation; "
            f"starts: today's presets ({len(known)}) and {samples} Latin-hypercube points (seed {seed}), then "
            f"{samples} around the best (half-width {LOCAL_HALF_WIDTH})")
        starts = [*known, *global_lhs]
        costs = [0.5 * float(f @ f) for f in prob.many(starts)]
        centre = starts[int(np.argmin(costs))]
        local = [np.clip(centre + LOCAL_HALF_WIDTH * (2.0 * u - 1.0), 0.0, 1.0)
                 for u in latin_hypercube(len(free), samples, seed + 1)]
        starts += local
        costs += [0.5 * float(f @ f) for f in prob.many(local)]
        best = int(np.argmin(costs))
        log(f"  best start: #{best} cost {costs[best]:.4f} (today's {costs[0]:.4f})")
        sol = least_squares(prob.fun, starts[best], jac=prob.jac, bounds=(0.0, 1.0), method="trf",
                            x_scale=1.0, max_nfev=max_nfev, xtol=1e-4, ftol=1e-4, gtol=1e-6)
        # The best point flown (least squares returns its last iterate, which on this non-smooth objective
        # is not always the best one it evaluated).
        best_key = min(prob.cache, key=lambda k: float(prob.cache[k][0] @ prob.cache[k][0]))
        z_fit = np.array(best_key)
        cost_fit = 0.5 * float(prob.cache[best_key][0] @ prob.cache[best_key][0])
        # Every target with the fitted values, held-out cases included.
        fitted = prob.values(z_fit)
        final = evaluate(fitted, TARGET_RUNS if runs is None else run_keys, duration_s)
    finally:
        if pool is not None:  # also on Ctrl-C or SIGTERM (main): no worker outlives the fit
            pool.terminate()
            pool.join()
    all_t = targets()
    rows = []
    for t in all_t:
        ours = final["obs"].get(t.name)
        if ours is None:
            continue
        rows.append({"name": t.name, "label": t.label, "paper": t.paper, "ours": ours, "unit": t.unit,
                     "residual": t.residual(ours), "met": t.met(ours), "kind": t.kind,
                     "held_out": _column_case(t.column) in hold_out})
    return {
        "command": None,  # main() fills in the command line
        "seed": seed, "samples": samples, "max_nfev": max_nfev, "jobs": jobs, "duration_s": duration_s,
        "held_out": list(hold_out), "free": list(free_names),
        "params": {p.name: fitted[p.name] for p in PARAMS},
        "today": today_values(),
        "cost_today": costs[0], "cost_best_start": costs[best], "cost_fit": cost_fit,
        "least_squares": {"status": int(sol.status), "message": str(sol.message), "nfev": int(sol.nfev)},
        "evaluations": prob.evaluations, "trim_dev_pct": final["trim_dev_pct"],
        "recovered": final["recovered"], "targets": rows, "wall_s": time.perf_counter() - t0,
    }


def yaw_profile(summary: dict, fractions=(0.0, 0.5, 1.0), duration_s: float | None = None,
                jobs: int = 1) -> list[dict]:
    """The fit's cost with the yaw model switched (drag 0, both 0.5, reaction 1), the rest at the fit, over
    the fit's own runs: the evidence for the model the fit selects."""
    runs = runs_for(fit_targets(tuple(summary["held_out"])))
    rows = profile(summary, "yaw_reaction", list(fractions), jobs, duration_s, runs=runs)
    return [{"yaw_reaction": r["yaw_reaction"], "cost": r["cost"], "recovered": r["recovered"]} for r in rows]


def profile(summary: dict, name: str, values: list[float], jobs: int = 2,
            duration_s: float | None = None, runs: tuple = TARGET_RUNS) -> list[dict]:
    """One parameter varied over ``values`` with every other at the summary's (a fit's) values: the fit's
    cost, every observation of ``runs`` (default all, held-out cases included) and which runs recover, per
    value. Shows how a target answers one parameter, e.g. why a target is missed."""
    if name not in PARAM_BY_NAME:
        raise ValueError(f"unknown fit parameter {name!r}; valid: {', '.join(PARAM_BY_NAME)}")
    chosen = fit_targets(tuple(summary["held_out"]))
    jobs_args = [(summary["params"] | {name: float(v)}, runs, duration_s) for v in values]
    pool = _pool(jobs)
    try:
        evs = pool.map(_eval_job, jobs_args, chunksize=1) if pool is not None else [_eval_job(a) for a in jobs_args]
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    out = []
    for v, ev in zip(values, evs, strict=True):
        r = np.array([t.residual(ev["obs"].get(t.name, math.nan)) for t in chosen])
        out.append({name: float(v), "cost": 0.5 * float(r @ r), "recovered": ev["recovered"], "obs": ev["obs"],
                    "error": ev.get("error")})
    return out


def _profile_lines(name: str, rows: list[dict]) -> list[str]:
    cols = [c for c in COLUMNS]
    head = f"{name:>14s} {'cost':>9s} " + " ".join(f"{'sum ' + c:>14s}" for c in cols) + \
        "  pitch#1  Vy#3   roll#4  gap16  recovered"
    lines = [head]
    for r in rows:
        o = r["obs"]
        rec = r["recovered"]
        lines.append(f"{r[name]:14.6g} {r['cost']:9.3f} " + " ".join(f"{o.get('t5.' + c + '.sum', math.nan):14.4f}"
                                                                    for c in cols)
                     + f"  {o.get('t5.case1.pitch', math.nan):7.4f} {o.get('t5.case3.vy', math.nan):6.4f} "
                       f"{o.get('t5.case4.roll', math.nan):6.4f} {o.get('fig5.rotor16_gap', math.nan):6.2f}  "
                       f"{sum(rec.values())} of {len(rec)}" + (f"  ({r['error']})" if r.get("error") else ""))
    return lines


def write_outputs(summary: dict, root: Path) -> list[Path]:
    """The paper-fit airframe, preset and fit.json under ``root``."""
    af, params = configure(summary["params"])
    source = (f"fitted to the paper's published results (Table 5, peak powers, fig5, max speeds; held out: "
              f"{', '.join(summary['held_out'])}) by python -m sitl.fit, seed {summary['seed']}")
    base = resources.files("evtol.data").joinpath("hexa_evtol.toml").read_text()
    paths = [root / "evtol" / "data" / "paper-fit.toml", root / "autopilot" / "presets" / "paper-fit.toml",
             root / "docs" / "fit" / "fit.json"]
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
    paths[0].write_text(airframe_toml(base, af, source))
    paths[1].write_text(preset_toml(params, summary["params"], source))
    paths[2].write_text(json.dumps(summary, indent=1) + "\n")
    return paths


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m sitl.fit", description=__doc__.splitlines()[0])
    ap.add_argument("--params", default=",".join(p.name for p in PARAMS),
                    help=f"comma-separated parameters to fit (default all: {', '.join(PARAM_BY_NAME)})")
    ap.add_argument("--hold-out", default=",".join(DEFAULT_HOLD_OUT), help="cases kept out of the fit (the check)")
    ap.add_argument("--seed", type=int_in("--seed", 0), default=1)
    ap.add_argument("--samples", type=int_in("--samples", 0), default=24, help="Latin-hypercube start points")
    ap.add_argument("--max-nfev", type=int_in("--max-nfev", 1), default=12, help="least-squares iterations")
    ap.add_argument("--jobs", type=int_in("--jobs", 1, 64), default=2, help="processes flying candidates")
    ap.add_argument("--duration", type=positive_seconds, default=None, help="run length (default: the paper's)")
    ap.add_argument("--runs", default=None, help="only these runs, e.g. case1/ampc/nonlinear,fig5/ampc/lpv "
                                                 "(a reduced fit; default: what the targets need)")
    ap.add_argument("--yaw-profile", action="store_true", help="also the cost with each yaw model")
    ap.add_argument("--profile", action="append", default=[], metavar="NAME=V1,V2,...",
                    help="fly the fit (or --from's) with one parameter at each value; repeatable")
    ap.add_argument("--from", dest="from_json", type=Path, default=None, metavar="FIT.json",
                    help="skip fitting: take the values and held-out cases of this fit record (with --profile)")
    ap.add_argument("--write", action="store_true", help="write the paper-fit airframe, preset and fit.json")
    ap.add_argument("--root", type=Path, default=ROOT, help="where --write writes (default: this checkout)")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    return ap


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through run_fit's finally: the workers are terminated


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if threading.current_thread() is threading.main_thread() and argv is None:
        signal.signal(signal.SIGTERM, _exit_on_sigterm)
    names = [n.strip() for n in args.params.split(",") if n.strip()]
    unknown = [n for n in names if n not in PARAM_BY_NAME]
    if unknown or not names:
        raise CliError(f"--params: unknown {unknown or 'empty'}; valid: {', '.join(PARAM_BY_NAME)}")
    hold = tuple(c.strip() for c in args.hold_out.split(",") if c.strip())
    bad = [c for c in hold if c not in {_column_case(k) for k in COLUMNS}]
    if bad:
        raise CliError(f"--hold-out: unknown cases {bad}")
    runs = None
    if args.runs:
        runs = tuple(tuple(r.split("/")) for r in args.runs.split(","))
        if any(r not in TARGET_RUNS for r in runs):
            raise CliError(f"--runs: each must be one of {', '.join('/'.join(k) for k in TARGET_RUNS)}")
    log = (lambda *a, **k: print(*a, file=sys.stderr, flush=True)) if args.json else \
        (lambda *a, **k: print(*a, flush=True))
    profiles = []
    for spec in args.profile:
        pname, _, vals = spec.partition("=")
        try:
            values = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError:
            raise CliError(f"--profile {spec!r}: values must be numbers, NAME=V1,V2,...") from None
        if pname not in PARAM_BY_NAME or not values:
            raise CliError(f"--profile {spec!r}: NAME=V1,V2,... with NAME one of {', '.join(PARAM_BY_NAME)}")
        profiles.append((pname, values))
    if args.from_json is not None:
        if args.write:
            raise CliError("--from takes a fit's record; it does not write one (drop --write)")
        try:
            summary = json.loads(args.from_json.read_text())
        except (OSError, ValueError) as exc:
            raise CliError(f"--from {args.from_json}: not a fit record ({exc})") from None
        if not (isinstance(summary, dict) and isinstance(summary.get("params"), dict) and "held_out" in summary):
            raise CliError(f"--from {args.from_json}: not a fit record (needs params and held_out)")
        out = {}
        for pname, values in profiles:
            rows = profile(summary, pname, values, args.jobs, args.duration)
            out[pname] = rows
            if not args.json:
                for line in _profile_lines(pname, rows):
                    log(line)
        if args.json:
            print(json.dumps({"from": str(args.from_json), "profiles": out}))
        return 0
    summary = run_fit(names, hold_out=hold, seed=args.seed, samples=args.samples, max_nfev=args.max_nfev,
                      jobs=args.jobs, duration_s=args.duration, runs=runs, log=log)
    summary["command"] = "python -m sitl.fit " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.yaw_profile:
        summary["yaw_profile"] = yaw_profile(summary, duration_s=args.duration, jobs=args.jobs)
    for pname, values in profiles:
        summary.setdefault("profiles", {})[pname] = profile(summary, pname, values, args.jobs, args.duration)
    if args.write:
        for p in write_outputs(summary, args.root):
            log(f"wrote {p}")
    if args.json:
        print(json.dumps(summary))
        return 0
    log(f"cost: today's {summary['cost_today']:.4f}, best start {summary['cost_best_start']:.4f}, "
        f"fit {summary['cost_fit']:.4f} ({summary['evaluations']} evaluations, {summary['wall_s']:.0f} s)")
    for n, v in summary["params"].items():
        log(f"  {n:18s} {v:.6g} (today's {summary['today'][n]:.6g})")
    log(f"  Table 2 trims: worst deviation {summary['trim_dev_pct']:.3f}%")
    for r in summary["targets"]:
        log(f"  {'held-out ' if r['held_out'] else ''}{r['name']:26s} paper {r['paper']:9.4f} ours {r['ours']:9.4f} "
            f"{ {True: 'met', False: 'MISSED', None: ''}[r['met']]}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
