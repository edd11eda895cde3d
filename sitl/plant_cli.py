"""The command line of the plant process (``python -m sitl.plant``): its options, their checks, and the
start of a run from them.

``python -m sitl.plant`` runs :func:`main` (sitl/plant.py's ``__main__`` tail; ``sitl.plant.main`` calls it
too). The process itself (links, pacing, failures, recording) is sitl.plant.PlantProcess; the ``--help``
description points at sitl.plant's module docstring, which describes it.
"""

from __future__ import annotations

# sitl.plant first: it caps the BLAS threads before numpy loads (see the top of sitl/plant.py).
from sitl.plant import PlantOptions, PlantProcess

# isort: split
import argparse
import math
from pathlib import Path

from evtol.airframe import AirframeError, load_airframe
from evtol.cli import CliError, Parser, add_busy_poll_option, fraction, int_in
from evtol.realtime import fine_timer_slack
from evtol.wire import hil
from evtol.wire.busy_poll import PLANT_DEFAULT_BUDGET_S as DEFAULT_BUSY_POLL_S
from evtol.wire.can_tcp import DEFAULT_PORT as CAN_PORT
from evtol.wire.motor_bus.impairment import BusImpairment
from sitl.esc import FailureError, MotorFailure
from sitl.plant_core import NonlinearPlant, PlantConfig
from sitl.scenario import ScenarioError, load_scenario


def _speed_factor(text: str) -> float:
    if text == "max":
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"speed factor must be a number > 0 or 'max', got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"speed factor must be > 0 or 'max', got {text}")
    return v


def _failure(text: str) -> MotorFailure:
    try:
        return MotorFailure.parse(text)
    except FailureError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m sitl.plant", description="The plant process (see the module docstring).")
    ap.add_argument("--case", default=None, help="load a paper scenario (failures, gust, duration)")
    ap.add_argument("--fail", type=_failure, action="append", default=[],
                    help="scheduled failure motor=M,power=R,at=T[,ramp=S] (repeatable)")
    ap.add_argument("--pitch-rate-deg-s", type=float, default=None, help="initial pitch rate (gust)")
    ap.add_argument("--roll-rate-deg-s", type=float, default=None, help="initial roll rate (gust)")
    ap.add_argument("--air-start", type=float, default=None, metavar="ALT",
                    help="start in steady hover ALT m above the ground (with ground contact), as the paper does")
    ap.add_argument("--altitude", type=float, default=0.0,
                    help="with --case: initial hover altitude, m (the paper's runs: no ground, altitude 0)")
    ap.add_argument("--duration", type=float, default=None, help="end the run after S simulated seconds")
    ap.add_argument("--speed-factor", type=_speed_factor, default=1.0, help="sim time / wall time, or 'max'")
    ap.add_argument("--no-lockstep", action="store_true", help="free-run at 1 kHz of wall clock")
    ap.add_argument("--hil-port", type=int, default=hil.HIL_PORT)
    ap.add_argument("--can-port", type=int, default=CAN_PORT)
    ap.add_argument("--can-token-file", type=Path, default=None, metavar="PATH",
                    help="where the CAN commander token is written, mode 0600 (default: a per-user runtime "
                         "file named after the CAN port, see evtol.wire.can_tcp.token)")
    ap.add_argument("--can-loss", type=fraction, default=0.0, metavar="F", help="fraction of CAN frames lost")
    ap.add_argument("--can-dup", type=fraction, default=0.0, metavar="F", help="fraction of CAN frames duplicated")
    ap.add_argument("--can-delay", type=fraction, default=0.0, metavar="F",
                    help="fraction of CAN frames delayed by 1..--can-delay-steps steps")
    ap.add_argument("--can-delay-steps", type=int, default=3, metavar="N", help="longest CAN delay, steps (3)")
    ap.add_argument("--can-seed", type=int, default=0, help="seed of the CAN loss/duplication/delay draws")
    ap.add_argument("--seed", type=int, default=0, help="seed of the plant's noise generator")
    ap.add_argument("--esc-speed-noise", type=float, default=0.0, help="ESC speed noise 1-sigma, rad/s")
    ap.add_argument("--esc-power-noise", type=float, default=0.0, help="ESC power noise 1-sigma, W")
    ap.add_argument("--airframe", default=None,
                    help="plant airframe: TOML path or packaged name (default hexa_evtol; paper-fit)")
    ap.add_argument("--battery-soc", type=fraction, default=None,
                    help="battery state of charge at the start, 0..1 (default: the airframe's, full)")
    ap.add_argument("--metrics-json", type=Path, default=None, help="write the run's metrics here at the end")
    ap.add_argument("--record", type=Path, default=None, help="write the state/command series (.npz) at the end")
    ap.add_argument("--connect-timeout", type=float, default=math.inf,
                    help="seconds to wait for the autopilot (default: as long as it takes, like PX4 SITL)")
    add_busy_poll_option(ap, DEFAULT_BUSY_POLL_S, "lockstep at --speed-factor max: poll for the commands")
    ap.add_argument("--spin-us", type=int_in("--spin-us", 0, 999), default=300, metavar="US",
                    help="paced runs: spin on the clock for the last US microseconds before each step instead of "
                         "sleeping (default %(default)s; evtol.realtime)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        af = load_airframe(args.airframe)
        failures = list(args.fail)
        pitch = args.pitch_rate_deg_s
        roll = args.roll_rate_deg_s
        duration = args.duration
        case_name = "custom"
        # Start: --case (the paper's air start, no ground), --air-start ALT (hover above the ground), or
        # on the ground, disarmed, when neither is given.
        on_ground = args.case is None and args.air_start is None
        ground = not (args.case is not None and args.air_start is None)
        altitude = args.air_start if args.air_start is not None else (0.0 if on_ground else args.altitude)
        if on_ground and (pitch or roll):
            raise CliError("--pitch-rate-deg-s/--roll-rate-deg-s need an air start (--air-start ALT or --case)")
        if args.case is not None:
            sc = load_scenario(args.case)
            case_name = sc.name
            failures = list(sc.failures) + failures
            pitch = sc.pitch_rate_deg_s if pitch is None else pitch
            roll = sc.roll_rate_deg_s if roll is None else roll
            duration = sc.duration_s if duration is None else duration
        cfg = PlantConfig(
            airframe=af, failures=tuple(failures), pitch_rate_rad_s=math.radians(pitch or 0.0),
            roll_rate_rad_s=math.radians(roll or 0.0), altitude_m=altitude, on_ground=on_ground, ground=ground,
            esc_speed_noise_rad_s=args.esc_speed_noise, esc_power_noise_W=args.esc_power_noise, seed=args.seed,
            battery_soc=args.battery_soc,
        )
    except (AirframeError, ScenarioError, ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise CliError("--duration must be > 0")
    try:
        impairment = BusImpairment(args.can_loss, args.can_dup, args.can_delay, args.can_delay_steps, args.can_seed)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    opts = PlantOptions(
        hil_port=args.hil_port, can_port=args.can_port, lockstep=not args.no_lockstep,
        speed_factor=args.speed_factor if not (args.no_lockstep and math.isinf(args.speed_factor)) else 1.0,
        duration_s=math.inf if duration is None else duration, connect_timeout_s=args.connect_timeout,
        metrics_json=args.metrics_json, record=args.record, quiet=args.quiet, busy_poll_s=args.busy_poll_us * 1e-6,
        can_token_file=args.can_token_file, can_impairment=impairment, spin_s=args.spin_us * 1e-6,
    )
    try:
        proc = PlantProcess(NonlinearPlant(cfg), opts)
    except OSError as exc:
        raise CliError(f"cannot open the links: {exc}") from None
    proc.case_name = case_name
    fine_timer_slack()
    try:
        return proc.run()
    finally:
        proc.close()
