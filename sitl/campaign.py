"""python -m sitl.campaign — failure campaigns on dask.distributed: every run on disk as it ends, resumable.

Each run is one closed-loop flight of the in-process harness (the same physics and flight software as the two
processes, as ``python -m sitl.run``) over a space of failed motors, remaining power, a second failure,
failure time and ramp, gusts, controllers and model mismatch of the plant (docs/campaigns.md). Runs are tasks
on a loopback LocalCluster (``--jobs`` workers) or an existing cluster (``--scheduler tcp://HOST:PORT``); each
finished run is appended to ``--out`` at once; ``--resume`` runs only what is missing.

    python -m sitl.campaign --motors 1-6 --powers 0:1:11 --controllers ampc,mpc --duration 10 --out c.csv
    python -m sitl.campaign --campaign my.toml --out c.csv --resume
    python -m sitl.campaign --samples 200 --seed 1 --powers 0:1 --mass-scale 0.9:1.1 --out s.csv
    python -m sitl.campaign report c.csv --out docs/campaign
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
from pathlib import Path

from evtol.cli import CliError, Parser, run_cli
from sitl.campaigns import engine, store
from sitl.campaigns.outcomes import classify, outcome_metrics
from sitl.campaigns.progress import Progress
from sitl.campaigns.replay import scenario_of
from sitl.campaigns.spec import AXES, Campaign, RunSpec, SpecError, load_campaign_file, parse_flag, plant_airframe

# ---- one run: the task a worker executes --------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _autopilot_airframe():
    """The autopilot's airframe (the packaged paper aircraft), loaded once per process."""
    from evtol.airframe import load_airframe

    return load_airframe()


@functools.lru_cache(maxsize=4)
def _families(af):
    """The LPV families of ``af`` (eq. 2-4), built once per worker process and shared by its runs."""
    from evtol.lpv import build_all_families
    from evtol.messages import STEP_S

    return build_all_families(af, STEP_S)


def run_task(spec: RunSpec) -> dict:
    """Fly one run in this process; return its row (spec, outcome, the metrics of ``sitl.run --json``).

    The same calls as ``sitl.run.run_case`` with the run's scenario and plant airframe, the LPV families
    from this process' cache: the metrics equal those of the row's replay command (``sitl.campaigns.replay``)."""
    from sitl.harness import metrics, run_closed_loop
    from sitl.run import build_controller

    af = _autopilot_airframe()
    ctl = build_controller(af, spec.controller, spec.preset, families=_families(af))
    source = None
    if spec.detector:
        from autopilot.detector import FaultDetector

        source = FaultDetector(af)
    res = run_closed_loop(scenario_of(spec), ctl, plant_airframe(af, spec), plant="nonlinear",
                          duration_s=spec.duration_s, controller_name=spec.controller, status_source=source,
                          airframe=af)
    m = metrics(res)
    m["failure_status"] = "detector" if spec.detector else "known"
    om = outcome_metrics(res.t_s, res.x)
    outcome = classify(om, m["recovered"])
    row = {**dataclasses.asdict(spec), **store.flatten({k: v for k, v in m.items() if k != "controller"})}
    row.update({k: om[k] for k in store.OUTCOME_COLUMNS if k in om})
    row.update(outcome=outcome, survived=outcome != "lost")
    return row


# ---- the command line ----------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m sitl.campaign", description=__doc__.splitlines()[0],
                epilog="python -m sitl.campaign report RESULTS [--out DIR]: markdown and figures of a results file")
    ap.add_argument("--campaign", type=Path, default=None,
                    help="a campaign TOML file (docs/campaigns.md); the flags given override it")
    for a in AXES:
        ap.add_argument(a.flag, dest=a.name, default=None,
                        help=f"{a.doc} (default {','.join(map(str, a.default))}); v1,v2 | lo:hi:n | lo:hi")
    ap.add_argument("--preset", default=None, help="controller tuning preset (default paper)")
    ap.add_argument("--healthy", action="store_true", default=None,
                    help="add a run without failure per gust, mismatch and controller")
    ap.add_argument("--detector", action="store_true", default=None, help="failure status from the fault detector")
    ap.add_argument("--duration", type=float, default=None, help="seconds per run (default 20)")
    ap.add_argument("--samples", type=int, default=None, help="draw N random runs instead of the grid")
    ap.add_argument("--seed", type=int, default=None, help="seed of --samples (default 0)")
    ap.add_argument("--jobs", "--workers", dest="jobs", type=int, default=None,
                    help="LocalCluster worker processes (default the CPU count)")
    ap.add_argument("--scheduler", default=None, help="an existing dask scheduler, tcp://HOST:PORT")
    ap.add_argument("--serial", action="store_true", help="run in this process, no Dask (debugging)")
    ap.add_argument("--out", type=Path, default=None, help="the results CSV, one row per run as it finishes")
    ap.add_argument("--resume", action="store_true", help="keep the rows in --out and run only what is missing")
    ap.add_argument("--retry-failed", action="store_true", help="with --resume: run the failed rows again")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--deadline", type=float, default=None, help="give up after this many seconds of wall time")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar or lines")
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    return ap


def campaign_from_args(args: argparse.Namespace) -> Campaign:
    """The Campaign of the command line: the campaign file's settings, then the flags given."""
    settings = load_campaign_file(args.campaign) if args.campaign is not None else {}
    axes = dict(settings.get("axes", {}))
    for a in AXES:
        text = getattr(args, a.name)
        if text is not None:
            axes[a.name] = parse_flag(a, text)
    settings["axes"] = axes
    for key, value in (("preset", args.preset), ("duration_s", args.duration), ("detector", args.detector),
                       ("healthy", args.healthy), ("samples", args.samples), ("seed", args.seed)):
        if value is not None:
            settings[key] = value
    return Campaign(**settings)


def check_names(c: Campaign) -> None:
    """CliError unless every controller and the preset can be loaded (before anything starts)."""
    from autopilot.config import PresetError, load_preset
    from autopilot.control import ControllerSpecError, check_controller_spec

    for name in c.controllers():
        try:
            check_controller_spec(name)
        except ControllerSpecError as exc:
            raise CliError(str(exc)) from None
    try:
        load_preset(c.preset)
    except PresetError as exc:
        raise CliError(str(exc)) from None


def failed_row(spec: RunSpec, error: str) -> dict:
    """The row of a run that raised (or whose worker died) on every attempt."""
    return {**dataclasses.asdict(spec), "outcome": "failed", "survived": False, "error": error}


def print_table(rows: list[dict]) -> None:
    print(f"{'motor':>5} {'power':>6} {'pitch':>7} {'roll':>6} {'ctl':>5} {'outcome':>9} {'settle s':>8} "
          f"{'alt loss m':>10} {'peak10 %':>8} {'rmse sum':>9}")
    for r in rows:
        if r["outcome"] == "failed":
            print(f"{r['motor']:>5} {r['power']:>6.2f} {r['pitch_rate_deg_s']:>7.2f} {r['roll_rate_deg_s']:>6.2f} "
                  f"{r['controller']:>5} {'failed':>9}  {r['error']}")
            continue
        st = "-" if r["settle_time_s"] is None else f"{r['settle_time_s']:.2f}"
        print(f"{r['motor']:>5} {r['power']:>6.2f} {r['pitch_rate_deg_s']:>7.2f} {r['roll_rate_deg_s']:>6.2f} "
              f"{r['controller']:>5} {r['outcome']:>9} {st:>8} {r['altitude_loss_m']:>10.3f} "
              f"{r['peak_motor_power_eq10_pct']:>8.1f} {r['rmse_sum']:>9.4f}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["report"]:
        from sitl.campaigns.report import main as report_main

        return report_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        campaign = campaign_from_args(args)
        specs = campaign.runs()
        cfg = engine.EngineConfig(workers=args.jobs or os.cpu_count() or 1, scheduler=args.scheduler,
                                  serial=args.serial, deadline_s=args.deadline)
    except (SpecError, ValueError) as exc:
        raise CliError(str(exc)) from None
    check_names(campaign)
    if (args.resume or args.retry_failed) and args.out is None:
        raise CliError("--resume needs --out, the results file to continue")
    if args.out is not None and args.out.exists() and not (args.resume or args.overwrite):
        raise CliError(f"{args.out} exists; --resume to continue it or --overwrite to replace it")
    if args.out is not None and args.overwrite and not args.resume:
        args.out.unlink(missing_ok=True)
    order = [s.run_id for s in specs]
    done: set[str] = set()
    if args.out is not None:
        try:
            done = store.open_for_resume(args.out, order, args.retry_failed)
        except (store.StoreError, OSError) as exc:
            raise CliError(str(exc)) from None
    todo = [(i, s) for i, s in enumerate(specs) if s.run_id not in done]
    where = ("this process" if cfg.serial
             else cfg.scheduler or f"a LocalCluster of {cfg.workers} worker(s) on 127.0.0.1")
    print(f"campaign: {len(specs)} runs, {len(specs) - len(todo)} already in {args.out}, {len(todo)} to run "
          f"on {where}" if done else f"campaign: {len(specs)} runs on {where}", file=sys.stderr, flush=True)
    rows = run_campaign(todo, args.out, cfg, Progress(len(specs), len(specs) - len(todo),
                                                      enabled=not args.no_progress))
    if args.out is not None:
        rows = store.finalize(args.out, order)
    else:
        rows.sort(key=lambda r: r["index"])
    counts = {k: sum(r["outcome"] == k for r in rows) for k in ("recovered", "yaw-spin", "survived", "lost",
                                                                 "failed")}
    if args.json:
        print(json.dumps({"runs": len(rows), "recovered": counts["recovered"], "outcomes": counts, "rows": rows}))
    else:
        print_table(rows)
        print(f"{len(rows)} runs: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    return 0


def run_campaign(todo: list[tuple[int, RunSpec]], out: Path | None, cfg: engine.EngineConfig,
                 progress: Progress) -> list[dict]:
    """Run ``todo`` on the engine ``cfg`` names, appending each finished row to ``out`` at once; returns the
    rows of this session."""
    sink = store.ResultsFile(out) if out is not None else None
    rows: list[dict] = []
    # run_task of the module sitl.campaign, also under `python -m` (where this file is __main__): workers of an
    # existing cluster then unpickle it by reference instead of looking for __main__ attributes.
    from sitl.campaign import run_task as task

    def on_done(index: int, spec: RunSpec, row: dict | None, error: str | None, attempts: int) -> None:
        row = failed_row(spec, error or "") if row is None else row
        row.update(run_id=spec.run_id, index=index, attempts=attempts)
        row = {c: row.get(c) for c in store.columns()}
        if sink is not None:
            sink.append(row)
        rows.append(row)
        progress.update(row["outcome"])

    try:
        if cfg.serial:
            engine.run_serial(todo, task, on_done)
        elif todo:
            try:
                client, cluster = engine.connect(cfg)
            except engine.EngineError as exc:
                raise CliError(str(exc)) from None
            try:
                engine.run_dask(todo, task, on_done, client, cfg.deadline_s)
            except engine.EngineError as exc:
                raise CliError(f"{exc}; {len(rows)} run(s) of this session are in {out}; --resume continues") from None
            finally:
                engine.close(client, cluster)
    finally:
        progress.close()
        if sink is not None:
            sink.close()
    return rows


if __name__ == "__main__":
    sys.exit(run_cli(main))
