"""python -m gcs_tools SUBCOMMAND ... — ground-station tools.

Subcommands:
  report [FILE.tlog]   without a file: reproduce the paper's experiments and write docs/results.md;
                       with a recorded flight log: the paper's RMSE metrics of that flight.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from evtol.cli import CliError, Parser, run_cli


def _cmd_report(args: argparse.Namespace) -> int:
    if args.tlog is not None:
        raise CliError("report FILE.tlog needs the flight-log reader, which is not built yet (see issue 5)")
    from gcs_tools.paper_report import run_suite, write_report

    presets = args.preset or ["paper", "calibrated"]
    suites = []
    for p in presets:
        print(f"running the paper's experiments with preset {p!r} ...", flush=True)
        suites.append(run_suite(p, args.duration))
    cmd = "python -m gcs_tools report" + "".join(f" --preset {p}" for p in (args.preset or []))
    out = write_report(suites, Path(args.docs), cmd)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m gcs_tools", description="Ground-station tools for the eVTOL SITL flight stack.")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    rp = sub.add_parser("report", help="paper reproduction report, or metrics of a recorded flight")
    rp.add_argument("tlog", nargs="?", default=None, help="a recorded flight log (.tlog)")
    rp.add_argument("--preset", action="append", help="controller preset(s) (default: paper and calibrated)")
    rp.add_argument("--duration", type=float, default=None, help="seconds per run (default: the scenario's 20 s)")
    rp.add_argument("--docs", default="docs", help="where results.md and figures/ go (default: docs)")
    rp.set_defaults(func=_cmd_report)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(run_cli(main))
