"""python -m sitl.campaign — run failure cases by the hundred, in process, and tabulate them.

Every combination of failed motor x remaining power x gust x controller is one closed-loop run of the
in-process harness (the same physics and flight software as the two processes), the failure at t = 0
from steady hover as in the paper. Runs go to worker processes (``--jobs``, default the CPU count);
each row of the CSV (and of ``--json``) is the paper's metrics of one run.

    python -m sitl.campaign --motors 1-6 --powers 0.66,0.33,0 --pitch-rates=-2.9 --duration 10 --out c.csv
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from evtol.cli import CliError, Parser, run_cli

MAX_RUNS = 5000


@dataclass(frozen=True)
class RunSpec:
    """One campaign run. motor None = healthy; rates in deg/s at t = 0."""

    motor: int | None
    power: float
    pitch_rate_deg_s: float
    roll_rate_deg_s: float
    controller: str
    preset: str
    duration_s: float
    detector: bool


def _ints(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part.strip("-"):
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    if not all(1 <= m <= 6 for m in out):
        raise argparse.ArgumentTypeError("motors must be in 1..6 (e.g. 1-6 or 1,4)")
    return out


def _floats(lo: float, hi: float):
    def parse(text: str) -> list[float]:
        try:
            vals = [float(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
        if not all(math.isfinite(v) and lo <= v <= hi for v in vals):
            raise argparse.ArgumentTypeError(f"values must be in [{lo}, {hi}], got {text}")
        return vals

    return parse


def run_one(spec: RunSpec) -> dict:
    """Run one spec in this process; returns a flat row of metrics."""
    from autopilot.detector import FaultDetector
    from evtol.airframe import load_airframe
    from sitl.esc import MotorFailure
    from sitl.harness import metrics, run_closed_loop
    from sitl.run import build_controller
    from sitl.scenario import Scenario

    af = load_airframe()
    failures = () if spec.motor is None else (MotorFailure(spec.motor, spec.power, 0.0),)
    name = "healthy" if spec.motor is None else f"m{spec.motor}_r{spec.power:g}"
    sc = Scenario(name, "campaign run", spec.duration_s, failures, spec.pitch_rate_deg_s, spec.roll_rate_deg_s)
    ctl = build_controller(af, spec.controller, spec.preset)
    source = FaultDetector(af) if spec.detector else None
    m = metrics(run_closed_loop(sc, ctl, af, duration_s=spec.duration_s, controller_name=spec.controller,
                                status_source=source))
    row = {"motor": spec.motor or 0, "power": spec.power, "pitch_rate_deg_s": spec.pitch_rate_deg_s,
           "roll_rate_deg_s": spec.roll_rate_deg_s, "controller": spec.controller, "preset": spec.preset,
           "detector": spec.detector, "recovered": m["recovered"], "settle_time_s": m["settle_time_s"],
           "altitude_loss_m": m["altitude_loss_m"], "max_tilt_deg": m["max_tilt_deg"],
           "peak_motor_power_pct": m["peak_motor_power_pct"], "peak_power_motor": m["peak_power_motor"],
           "qp_failures": m["qp_failures"], "wall_s": m["wall_s"]}
    row.update({f"rmse_{k}": v for k, v in m["rmse"].items()})
    return row


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m sitl.campaign", description=__doc__.splitlines()[0])
    ap.add_argument("--motors", type=_ints, default=[1], help="failed motors, e.g. 1-6 or 1,4 (default 1)")
    ap.add_argument("--powers", type=_floats(0.0, 1.0), default=[0.33], help="remaining power fractions")
    ap.add_argument("--pitch-rates", type=_floats(-60.0, 60.0), default=[-2.9], help="initial pitch rates, deg/s")
    ap.add_argument("--roll-rates", type=_floats(-60.0, 60.0), default=[0.0], help="initial roll rates, deg/s")
    ap.add_argument("--controllers", default="ampc",
                    help="comma-separated controllers: ampc, mpc, lqr, or your own package.module:Class / "
                         "path/to/file.py:Class (e.g. ampc,mpc,lqr)")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--healthy", action="store_true", help="add a healthy run per gust")
    ap.add_argument("--detector", action="store_true", help="failure status from the fault detector")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run (default 20)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    ap.add_argument("--out", type=Path, default=None, help="write the rows to this CSV")
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    ctrls = [c.strip() for c in args.controllers.split(",")]
    from autopilot.control import ControllerSpecError, check_controller_spec

    for c in ctrls:
        try:
            check_controller_spec(c)
        except ControllerSpecError as exc:
            raise CliError(str(exc)) from None
    if not (math.isfinite(args.duration) and 0 < args.duration <= 600):
        raise CliError("--duration must be in (0, 600] s")
    if args.jobs < 1:
        raise CliError("--jobs must be >= 1")
    from autopilot.config import PresetError, load_preset

    try:
        load_preset(args.preset)
    except PresetError as exc:
        raise CliError(str(exc)) from None
    specs = [RunSpec(m, p, q, r, c, args.preset, args.duration, args.detector)
             for m, p, q, r, c in itertools.product(args.motors, args.powers, args.pitch_rates, args.roll_rates, ctrls)]
    if args.healthy:
        specs += [RunSpec(None, 1.0, q, r, c, args.preset, args.duration, args.detector)
                  for q, r, c in itertools.product(args.pitch_rates, args.roll_rates, ctrls)]
    if len(specs) > MAX_RUNS:
        raise CliError(f"{len(specs)} runs requested; at most {MAX_RUNS} per campaign")
    print(f"campaign: {len(specs)} runs on {args.jobs} worker(s)", file=sys.stderr, flush=True)
    if args.jobs == 1:
        rows = [run_one(s) for s in specs]
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(run_one, specs))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with args.out.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    n_rec = sum(r["recovered"] for r in rows)
    if args.json:
        print(json.dumps({"runs": len(rows), "recovered": n_rec, "rows": rows}))
    else:
        print(f"{'motor':>5} {'power':>6} {'pitch':>7} {'roll':>6} {'ctl':>5} {'rec':>5} {'settle s':>8} "
              f"{'alt loss m':>10} {'peak %':>7} {'rmse sum':>9}")
        for r in rows:
            st = "-" if r["settle_time_s"] is None else f"{r['settle_time_s']:.2f}"
            print(f"{r['motor']:>5} {r['power']:>6.2f} {r['pitch_rate_deg_s']:>7.2f} {r['roll_rate_deg_s']:>6.2f} "
                  f"{r['controller']:>5} {str(r['recovered']):>5} {st:>8} {r['altitude_loss_m']:>10.3f} "
                  f"{r['peak_motor_power_pct']:>7.1f} {r['rmse_sum']:>9.4f}")
        print(f"{n_rec} of {len(rows)} runs recovered")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
