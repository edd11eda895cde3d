"""python -m autopilot — the flight software process (see autopilot/app.py).

Connects to the plant's HIL link (127.0.0.1:4560) and CAN motor bus (127.0.0.1:4561), retrying until
they are up and after every loss; runs the fault detector, the rho scheduler and the adaptive LPV-MPC
every step; sends the six ESC commands on the bus.
"""

from __future__ import annotations

import os

# One BLAS thread: the matrices are small, and a spinning BLAS worker steals the core the other
# process of the lockstep pair needs (measured: 0.23x -> 0.56x real time on case 3).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import math
import sys

from autopilot.app import Autopilot, AutopilotOptions
from autopilot.config import PresetError, controller_config, load_preset, preset_names
from autopilot.controller import HoverController
from autopilot.detector import DetectorConfig, FaultDetector
from evtol.airframe import AirframeError, load_airframe
from evtol.cli import CliError, Parser, run_cli
from evtol.wire import hil
from evtol.wire.can_tcp import DEFAULT_PORT as CAN_PORT


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m autopilot", description="The autopilot process (see the module docstring).")
    ap.add_argument("--hil-port", type=int, default=hil.HIL_PORT, help="plant HIL TCP port (default 4560)")
    ap.add_argument("--can-port", type=int, default=CAN_PORT, help="plant CAN hub port (default 4561)")
    ap.add_argument("--preset", default="paper", help=f"controller tuning: {', '.join(preset_names())}")
    ap.add_argument("--controller", default="ampc", choices=("ampc", "mpc"), help="adaptive or conventional MPC")
    ap.add_argument("--airframe", default=None, help="the autopilot's own airframe TOML (default: the paper's)")
    ap.add_argument("--reconnect-timeout", type=float, default=math.inf,
                    help="exit after this many seconds without the plant (default: retry forever)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        af = load_airframe(args.airframe)
        values = load_preset(args.preset)
    except (AirframeError, PresetError, OSError) as exc:
        raise CliError(str(exc)) from None
    values["MPC_MODE"] = 0.0 if args.controller == "ampc" else 1.0
    controller = HoverController(af, controller_config(values))
    detector = FaultDetector(af, DetectorConfig())
    opts = AutopilotOptions(hil_port=args.hil_port, can_port=args.can_port,
                            reconnect_timeout_s=args.reconnect_timeout, quiet=args.quiet)
    ap = Autopilot(controller, detector, opts)
    try:
        return ap.run()
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
