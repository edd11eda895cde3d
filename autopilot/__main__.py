"""python -m autopilot — the autopilot process.

Connects to the plant's HIL link (127.0.0.1:4560) and CAN motor bus (127.0.0.1:4561), retrying until
they are up and after every loss; runs the flight core (fault detector, rho scheduler, the chosen
controller, commander) every step; sends the six ESC commands on the bus; serves ground stations on
UDP (14550 GCS, 14540 API).
"""

from __future__ import annotations

import os

# One BLAS thread: the matrices are small, and a spinning BLAS worker steals the core the other
# process of the lockstep pair needs (measured: 0.23x -> 0.56x real time on case 3).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json
import math
import sys
from pathlib import Path

from autopilot import persist, tunables
from autopilot.app import Autopilot, AutopilotOptions
from autopilot.battery import BatteryConfig
from autopilot.config import PresetError, load_preset, preset_names
from autopilot.control import CONTROLLER_HELP, ControllerContext, ControllerSpecError, implied_params, make_controller
from autopilot.core import FlightCore
from autopilot.detector import DetectorConfig, FaultDetector
from autopilot.gcs import GcsEndpoint
from autopilot.gcs import cli as gcs_cli
from autopilot.params import config_from_values
from autopilot.vehicle import AutopilotVehicle
from evtol.airframe import AirframeError, load_airframe
from evtol.cli import CliError, Parser, add_busy_poll_option, run_cli
from evtol.realtime import fine_timer_slack
from evtol.wire import hil
from evtol.wire.busy_poll import DEFAULT_BUDGET_S as DEFAULT_BUSY_POLL_S
from evtol.wire.can_tcp import DEFAULT_PORT as CAN_PORT
from evtol.wire.motor_bus import EscCommand, MotorBusCodec


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m autopilot", description="The autopilot process (see the module docstring).")
    ap.add_argument("--hil-port", type=int, default=hil.HIL_PORT, help="plant HIL TCP port (default 4560)")
    ap.add_argument("--can-port", type=int, default=CAN_PORT, help="plant CAN hub port (default 4561)")
    ap.add_argument("--can-token-file", type=Path, default=None, metavar="PATH",
                    help="the plant's CAN commander token file (default: the per-user runtime file named after "
                         "the CAN port, evtol.wire.can_tcp.default_token_path)")
    ap.add_argument("--preset", default="paper", help=f"controller tuning: {', '.join(preset_names())}")
    ap.add_argument("--controller", default="ampc", help=CONTROLLER_HELP)
    ap.add_argument("--airframe", default=None,
                    help="the autopilot's own airframe: TOML path or packaged name (default hexa_evtol; paper-fit)")
    gcs_cli.add_arguments(ap)  # --gcs-port ... --gcs-host, --signing-key-file, --no-gcs, --sysid
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="set a parameter at start (repeatable), e.g. SYS_FAILURE_EN=1")
    ap.add_argument("--reconnect-timeout", type=float, default=math.inf,
                    help="exit after this many seconds without the plant (default: retry forever)")
    add_busy_poll_option(ap, DEFAULT_BUSY_POLL_S, "poll the plant's links")
    ap.add_argument("--state-file", type=Path, default=None, metavar="PATH",
                    help="where the home is kept for a restart in flight (default: a per-user runtime file "
                         "named after the HIL port, see autopilot.persist)")
    ap.add_argument("--no-state-file", action="store_true", help="keep no home across a restart")
    ap.add_argument("--stats-json", type=Path, default=None, metavar="PATH",
                    help="write the loop's counters (steps, busy polling, garbage-collection pauses) here at exit")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    gcs_cfg = None
    if not args.no_gcs:  # checked first: a bad key file or address fails at once, before the controller is built
        try:
            gcs_cfg = gcs_cli.config_from_args(args, auto_statustext=False)
        except gcs_cli.GcsOptionError as exc:
            raise CliError(str(exc)) from None
    try:
        af = load_airframe(args.airframe)
        values = load_preset(args.preset)
    except (AirframeError, PresetError, OSError) as exc:
        raise CliError(str(exc)) from None
    values.update(implied_params(args.controller))
    params = tunables.default_store()
    for name, v in values.items():
        res = params.set(name, v)
        if not res.ok:
            raise CliError(f"preset {args.preset}: {res.reason}")
    for text in args.param:
        name, _, v = text.partition("=")
        try:
            res = params.set(name.strip(), float(v))
        except ValueError:
            raise CliError(f"--param {text!r}: expected NAME=NUMBER") from None
        if not res.ok:
            raise CliError(f"--param {text!r}: {res.reason}")
    context = ControllerContext(af, params.as_dict())
    try:
        controller = make_controller(args.controller, context)
    except ControllerSpecError as exc:
        raise CliError(str(exc)) from None
    opts = AutopilotOptions(hil_port=args.hil_port, can_port=args.can_port,
                            reconnect_timeout_s=args.reconnect_timeout, quiet=args.quiet,
                            busy_poll_s=args.busy_poll_us * 1e-6, can_token_file=args.can_token_file,
                            state_file=None if args.no_state_file
                            else (args.state_file or persist.default_path(args.hil_port)))
    detector = FaultDetector(af, DetectorConfig.from_params(params.as_dict()))
    # Commands stay inside what the motor bus carries (the DBC's range of EscCommand.u_rad_s2).
    u_wire_max = MotorBusCodec().signal_range(EscCommand, "u_rad_s2")[1]
    core = FlightCore(af, controller, detector, tunables.commander_config(params.as_dict()),
                      command_max_rad_s2=u_wire_max,
                      battery_config=config_from_values(BatteryConfig, params.as_dict()))
    app = Autopilot(core, opts)
    tunables.bind(core, params, args.controller, context)
    vehicle = AutopilotVehicle(app, params)
    endpoint = None
    if gcs_cfg is not None:
        # The commander and the detector send their own STATUSTEXTs (phase changes, failures found):
        # auto_statustext is off.
        try:
            endpoint = GcsEndpoint(vehicle, params, gcs_cfg)
        except (OSError, ValueError) as exc:
            raise CliError(f"ground-station endpoint: {exc}") from None
        vehicle.complete = endpoint.complete
        app.on_poll = endpoint.poll
        app.on_event = lambda ev: endpoint.statustext(int(ev.severity), ev.text)
    fine_timer_slack()
    try:
        return app.run()
    except KeyboardInterrupt:
        return 0
    finally:
        if endpoint is not None:
            endpoint.close()
        if args.stats_json is not None:
            try:
                args.stats_json.write_text(json.dumps(app.stats(), indent=1) + "\n")
            except OSError as exc:
                print(f"autopilot: cannot write {args.stats_json}: {exc}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(run_cli(main))
