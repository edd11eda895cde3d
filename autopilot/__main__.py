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
from autopilot.commander import Commander, CommanderConfig
from autopilot.config import PresetError, controller_config, load_preset, preset_names
from autopilot.controller import HoverController
from autopilot.detector import DetectorConfig, FaultDetector, check_params, param_table
from autopilot.gcs import GcsConfig, GcsEndpoint, LinkConfig
from autopilot.params import DEFAULT_CHECKS, ParamDef, default_store
from autopilot.vehicle import AutopilotVehicle
from evtol.airframe import AirframeError, load_airframe
from evtol.cli import CliError, Parser, add_busy_poll_option, run_cli
from evtol.lpv import build_all_families
from evtol.wire import hil
from evtol.wire.busy_poll import DEFAULT_BUDGET_S as DEFAULT_BUSY_POLL_S
from evtol.wire.can_tcp import DEFAULT_PORT as CAN_PORT


def commander_config(values: dict) -> CommanderConfig:
    """The commander's tunables from the parameters (takeoff/landing speeds, eq. 15's vertical gain)."""
    return CommanderConfig(
        takeoff_speed_m_s=float(values["TKO_SPEED_M_S"]), land_speed_m_s=float(values["LND_SPEED_M_S"]),
        land_disarm_s=float(values["LND_DISARM_S"]), default_takeoff_altitude_m=float(values["MIS_TAKEOFF_ALT"]),
        vz_gain_1_s=abs(float(values["RC_A16"])), reference_tau_s=float(values["RC_TAU"]))


def detector_param_defs() -> tuple[ParamDef, ...]:
    """The fault detector's FD_* parameters as MAVLink parameter definitions."""
    return tuple(ParamDef(r["name"], r["kind"], r["default"], r["min"], r["max"], r["unit"], r["description"], "FD")
                 for r in param_table())


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m autopilot", description="The autopilot process (see the module docstring).")
    ap.add_argument("--hil-port", type=int, default=hil.HIL_PORT, help="plant HIL TCP port (default 4560)")
    ap.add_argument("--can-port", type=int, default=CAN_PORT, help="plant CAN hub port (default 4561)")
    ap.add_argument("--preset", default="paper", help=f"controller tuning: {', '.join(preset_names())}")
    ap.add_argument("--controller", default="ampc", choices=("ampc", "mpc"), help="adaptive or conventional MPC")
    ap.add_argument("--airframe", default=None, help="the autopilot's own airframe TOML (default: the paper's)")
    ap.add_argument("--gcs-port", type=int, default=14550, help="ground station UDP port we send to (14550)")
    ap.add_argument("--gcs-bind-port", type=int, default=18570, help="our UDP port for the ground station (18570)")
    ap.add_argument("--api-port", type=int, default=14540, help="API client (MAVSDK) UDP port we send to (14540)")
    ap.add_argument("--api-bind-port", type=int, default=14580, help="our UDP port for API clients (14580)")
    ap.add_argument("--no-gcs", action="store_true", help="no ground-station endpoint")
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1..255)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="set a parameter at start (repeatable), e.g. SYS_FAILURE_EN=1")
    ap.add_argument("--reconnect-timeout", type=float, default=math.inf,
                    help="exit after this many seconds without the plant (default: retry forever)")
    add_busy_poll_option(ap, DEFAULT_BUSY_POLL_S, "poll the plant's links")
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
    params = default_store(extra=detector_param_defs(), checks=(*DEFAULT_CHECKS, check_params))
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
    families = build_all_families(af)
    controller = HoverController(af, controller_config(params.as_dict()), families)
    detector = FaultDetector(af, DetectorConfig.from_params(params.as_dict()))
    opts = AutopilotOptions(hil_port=args.hil_port, can_port=args.can_port,
                            reconnect_timeout_s=args.reconnect_timeout, quiet=args.quiet,
                            busy_poll_s=args.busy_poll_us * 1e-6)
    commander = Commander(af, commander_config(params.as_dict()))
    app = Autopilot(controller, detector, opts, commander=commander)
    app.make_commander = lambda: Commander(af, commander_config(params.as_dict()))
    vehicle = AutopilotVehicle(app, params)

    def on_param(name: str, value: float) -> None:
        # Controller tunables take effect at the next step (same LPV families, new QP); detector too.
        if name.startswith(("MPC_", "RC_")):
            app.controller = HoverController(af, controller_config(params.as_dict()), families)
        elif name.startswith("FD_"):
            app.detector.config = DetectorConfig.from_params(params.as_dict())

    params.subscribe(on_param)
    endpoint = None
    if not args.no_gcs:
        # The commander and the detector send their own STATUSTEXTs (phase changes, failures found).
        cfg = GcsConfig(system_id=args.sysid, auto_statustext=False, links=(
            LinkConfig("gcs", "127.0.0.1", args.gcs_bind_port, "127.0.0.1", args.gcs_port),
            LinkConfig("api", "127.0.0.1", args.api_bind_port, "127.0.0.1", args.api_port)))
        try:
            endpoint = GcsEndpoint(vehicle, params, cfg)
        except (OSError, ValueError) as exc:
            raise CliError(f"ground-station endpoint: {exc}") from None
        vehicle.complete = endpoint.complete
        app.on_poll = endpoint.poll
        app.on_event = lambda text, severity: endpoint.statustext(severity, text)
    try:
        return app.run()
    except KeyboardInterrupt:
        return 0
    finally:
        if endpoint is not None:
            endpoint.close()


if __name__ == "__main__":
    sys.exit(run_cli(main))
