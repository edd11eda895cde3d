"""python -m gcs_tools SUBCOMMAND ... — ground-station tools for the eVTOL SITL flight stack.

Live subcommands listen like QGroundControl does (udpin 127.0.0.1:PORT, default 14550, where the
autopilot's GCS link sends; 14540 is its API link) and every wait is bounded by ``--timeout``:

  hover --alt M               arm, take off to M metres above home, wait until it holds
  land                        land in place, wait for the ground and the disarm
  inject --motor M --power R  inject a motor failure (R = remaining power fraction; 0 = off),
                              --restore to restore, --enable to set SYS_FAILURE_EN=1 first,
                              --wait-detect to wait for the detector's STATUSTEXT
  params list|get NAME|set NAME VALUE   the parameter protocol
  record --out F.tlog [--csv F.csv] [--duration S]   record everything received
  watch [--once]              live terminal view

Offline subcommands read a recorded flight:

  plot F.tlog [--out DIR]     PNG figures like the paper's
  report [F.tlog]             without a file: reproduce the paper's experiments (docs/results.md);
                              with one: the paper's RMSE metrics of that flight (--from/--to, --json)

Exit status: 0 done; 1 the vehicle refused or something did not happen in time (one line on stderr
says what); 2 bad command line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from evtol.cli import CliError, Parser, fraction, int_in, positive_number, positive_seconds

EXIT_FAILED = 1
EXIT_USAGE = 2
PROG = "python -m gcs_tools"


_port = int_in("port", 1, 65535)
_motor_or_all = int_in("motor", 0, 6, " (0 = all)")
_altitude = positive_number("altitude", " m above home")
_positive = positive_number
_frames = int_in("frames", 1)


def _any_float(text: str) -> float:
    """A parameter value: any float, NaN and inf included (the vehicle decides what it accepts)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _hover_power_W(airframe: str | None) -> float:
    from evtol.airframe import AirframeError, load_airframe

    try:
        return float(load_airframe(airframe).hover_power_W)
    except (AirframeError, OSError) as exc:
        raise CliError(f"airframe: {exc}") from None


def _signing_key(args: argparse.Namespace) -> bytes | None:
    """The key of ``--signing-key-file`` (None without it); a bad file is a usage error (exit 2)."""
    from gcs_tools.signing import KeyFileError, load_key_file

    if getattr(args, "signing_key_file", None) is None:
        return None
    try:
        return load_key_file(args.signing_key_file)
    except KeyFileError as exc:
        raise CliError(str(exc)) from None


def _connect(args: argparse.Namespace, heartbeat_timeout_s: float | None = None):
    from gcs_tools.commands import Session

    key = _signing_key(args)
    s = Session.connect(args.port, heartbeat_timeout_s if heartbeat_timeout_s is not None else args.timeout,
                        signing_key=key)
    if getattr(args, "take_over", False):
        from gcs_tools.commands import take_control

        try:
            take_control(s, min(args.timeout, 5.0))
        except BaseException:
            s.close()
            raise
    return s


def _say(text: str) -> None:
    print(text, flush=True)


# ------------------------------------------------------------------------------------------ commands
def _cmd_hover(args: argparse.Namespace) -> int:
    from gcs_tools.commands import hover

    with _connect(args, min(args.timeout, 30.0)) as s:
        rep = hover(s, args.alt, args.timeout, tolerance_m=args.tolerance, hold_s=args.hold, log=_say)
    _say(f"holding {rep.altitude_m:.2f} m above home (target {rep.target_m:g} m) after {rep.wall_s:.1f} s "
         f"(sim {rep.sim_s:.1f} s)")
    return 0


def _cmd_land(args: argparse.Namespace) -> int:
    from gcs_tools.commands import land

    with _connect(args, min(args.timeout, 30.0)) as s:
        rep = land(s, args.timeout, log=_say)
    who = {"vehicle": "disarmed by the vehicle", "us": "disarmed by us", "already": "already disarmed"}[rep.disarmed_by]
    _say(f"landed and {who} after {rep.wall_s:.1f} s (sim {rep.sim_s:.1f} s)")
    return 0


def _cmd_inject(args: argparse.Namespace) -> int:
    from gcs_tools.commands import ToolError, inject_failure
    from gcs_tools.params import param_set

    if args.restore:
        power = None
        what = f"restore motor {args.motor or 'all'}"
    else:
        if args.power is None:
            raise CliError("inject needs --power R (remaining power fraction 0..1) or --restore")
        power = args.power
        what = f"motor {args.motor or 'all'} to {100 * power:.0f}% power" + (" (off)" if power == 0 else "")
    with _connect(args) as s:
        if args.enable:
            r = param_set(s, "SYS_FAILURE_EN", 1.0, args.timeout)
            if not r.accepted:
                raise ToolError(f"could not enable failure injection: SYS_FAILURE_EN refused: {r.reason}")
            _say("SYS_FAILURE_EN = 1")
        rep = inject_failure(s, args.motor, power, args.timeout,
                             wait_detect_s=args.detect_timeout if args.wait_detect else None)
        res = rep.result
        if not res.accepted:
            raise ToolError(f"inject {what}: {res.describe()}")
        _say(f"inject {what}: {res.result_text}" + (" (after IN_PROGRESS)" if res.in_progress_seen else ""))
        if args.wait_detect:
            if rep.detection is None:
                raise ToolError(f"no detection STATUSTEXT within {args.detect_timeout:g} s")
            _say(f"detected: {rep.detection} ({rep.detection_wall_s:.2f} s after the command)")
    return 0


def _cmd_params(args: argparse.Namespace) -> int:
    from gcs_tools.commands import ToolError
    from gcs_tools.params import format_value, param_get, param_list, param_set

    with _connect(args) as s:
        if args.action == "list":
            values = param_list(s, args.timeout)
            if args.json:
                _say(json.dumps({p.name: p.value for p in values}, indent=1))
            else:
                width = max(len(p.name) for p in values)
                for p in values:
                    _say(f"{p.name:<{width}}  {format_value(p.value)}")
                print(f"{len(values)} parameters", file=sys.stderr)
        elif args.action == "get":
            p = param_get(s, args.name, args.timeout)
            _say(json.dumps({p.name: p.value}) if args.json else f"{p.name} = {format_value(p.value)}")
        else:
            r = param_set(s, args.name, args.value, args.timeout)
            if not r.accepted:
                raise ToolError(f"{args.name} = {args.value:g} refused: {r.reason}; value stays "
                                f"{format_value(r.now)}")
            _say(f"{r.name} = {format_value(r.now)} (was {format_value(r.old)})")
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from gcs_tools.recorder import record

    rep = record(args.port, args.out, csv_path=args.csv, duration_s=args.duration, timeout_s=args.timeout,
                 signing_key=_signing_key(args))
    _say(rep.summary())
    return 0


def _cmd_watch(args: argparse.Namespace) -> int:
    from gcs_tools.watch import watch

    hp = _hover_power_W(args.airframe)
    with _connect(args) as s:
        watch(s, rate_hz=args.rate, once=args.once, timeout_s=args.timeout, frames=args.frames, hover_power_W=hp)
    return 0


def _load(path: str):
    from gcs_tools.flightlog import load_flight

    return load_flight(path)


def _cmd_plot(args: argparse.Namespace) -> int:
    from gcs_tools.plot import plot_flight

    log = _load(args.tlog)
    out = Path(args.out) if args.out else Path(args.tlog).with_suffix("").with_name(Path(args.tlog).stem + "_plots")
    try:
        paths = plot_flight(log, out, _hover_power_W(args.airframe), label=Path(args.tlog).stem,
                            t_from=args.t_from, t_to=args.t_to)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    for p in paths:
        _say(f"wrote {p}")
    return 0


def _flight_report(args: argparse.Namespace) -> int:
    from gcs_tools.flightlog import flight_metrics

    if args.preset or args.duration is not None:
        raise CliError("--preset and --duration apply to the paper reproduction (report without a file)")
    log = _load(args.tlog)
    m = flight_metrics(log, _hover_power_W(args.airframe), args.t_from, args.t_to)
    m["file"] = str(args.tlog)
    m["tlog"] = log.stats.as_dict() if log.stats is not None else {}
    m["sessions"] = log.sessions
    if args.json:
        _say(json.dumps(m, indent=1, allow_nan=True))
        return 0
    r = m["rmse"]
    a, b = m["window_s"]
    lines = [
        f"flight {args.tlog}: window {a:.3f} .. {b:.3f} s sim time, {m['samples']} samples at "
        f"{m['sample_rate_hz']:.0f} Hz",
        "RMSE with zero references (paper Table 5):",
        f"  Vx lateral       {r['vx_m_s']:.4f} m/s",
        f"  Vy longitudinal  {r['vy_m_s']:.4f} m/s",
        f"  Vz vertical      {r['vz_m_s']:.4f} m/s",
        f"  pitch rate       {r['pitch_rate_deg_s']:.4f} deg/s",
        f"  roll rate        {r['roll_rate_deg_s']:.4f} deg/s",
        f"  yaw rate         {r['yaw_rate_deg_s']:.4f} deg/s",
        f"  sum              {r['sum']:.4f}",
        f"peak motor power   {m['peak_motor_power_pct']:.1f} % of hover (motor {m['peak_power_motor']} "
        f"{m['peak_power_motor_tag']})",
        f"max |Vy|           {m['max_abs_vy_m_s']:.4f} m/s",
        f"max |Vz|           {m['max_abs_vz_m_s']:.4f} m/s",
        f"altitude loss      {m['altitude_loss_m']:.4f} m",
    ]
    if m["detected_at_s"] is not None:
        lines.append(f"failure detected   at {m['detected_at_s']:.3f} s" +
                     (f" ({m['failure_texts'][0]})" if m["failure_texts"] else ""))
    e = m["energy"]
    if e is not None:
        def _n(x, fmt):
            return "-" if x is None else format(x, fmt)
        lines += [
            f"energy used        {e['energy_used_Wh']:.1f} Wh",
            f"electrical power   {_n(e['power_before_kW'], '.1f')} kW before the failure, "
            f"{_n(e['power_after_kW'], '.1f')} kW at the end ({_n(e['power_increase_pct'], '+.1f')} %)",
            f"hover endurance    {_n(e['endurance_before_min'], '.2f')} min at the failure, "
            f"{_n(e['endurance_after_min'], '.2f')} min at the end; lost to the failure "
            f"{_n(e['endurance_lost_min'], '.2f')} min",
        ]
    else:
        lines.append("energy             - (no battery telemetry in the log)")
    gaps = m["tlog"].get("sequence_gaps", 0)
    lines.append(f"log: {m['tlog'].get('records', 0)} records, {gaps} sequence gaps, "
                 f"{m['tlog'].get('truncated_bytes', 0)} truncated bytes")
    _say("\n".join(lines))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    if args.tlog is not None:
        return _flight_report(args)
    if args.json or args.t_from is not None or args.t_to is not None:
        raise CliError("--json, --from and --to need a recorded flight: report FILE.tlog")
    if args.airframe is not None:
        raise CliError("--airframe is for a recorded flight; give the experiments' airframe with "
                       "--config NAME=AIRFRAME:PRESET")
    from gcs_tools.paper_compare import load_fit_info
    from gcs_tools.paper_report import check_config, run_suite, select_configs, write_report

    docs = Path(args.docs)
    try:
        configs = select_configs(args.preset, args.config)
        for c in configs:
            check_config(c)
        fit = load_fit_info(Path(args.fit) if args.fit else docs / "fit" / "fit.json")
    except ValueError as exc:
        raise CliError(str(exc)) from None
    suites = []
    for c in configs:
        print(f"running the paper's experiments: configuration {c.name!r} (airframe {c.airframe or 'default'}, "
              f"preset {c.preset}) ...", flush=True)
        suites.append(run_suite(c, args.duration))
    cmd = ("python -m gcs_tools report" + "".join(f" --preset {p}" for p in (args.preset or []))
           + "".join(f" --config {c.name}={c.airframe or ''}:{c.preset}" for c in (args.config or []))
           + (f" --duration {args.duration:g}" if args.duration is not None else ""))
    out = write_report(suites, docs, cmd, fit)
    print(f"wrote {out}")
    return 0


def _report_config(text: str):
    """argparse type of ``report --config``: NAME=AIRFRAME:PRESET (gcs_tools.paper_report.parse_config)."""
    from gcs_tools.paper_report import parse_config

    try:
        return parse_config(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# -------------------------------------------------------------------------------------------- parser
def _live(sp: argparse.ArgumentParser, timeout: float, commands: bool = True) -> None:
    sp.add_argument("--port", type=_port, default=14550,
                    help="UDP port to listen on, 127.0.0.1 only (default 14550, the autopilot's GCS link; "
                         "14540 is its API link)")
    sp.add_argument("--timeout", type=positive_seconds, default=timeout,
                    help=f"give up after this many seconds (default {timeout:g})")
    sp.add_argument("--signing-key-file", default=None, metavar="PATH",
                    help="sign with this MAVLink 2 key (the autopilot's --signing-key-file: 32 raw bytes or one "
                         "passphrase line, mode 600)")
    if commands:
        sp.add_argument("--take-over", action="store_true",
                        help="take control from another ground station first (CHANGE_OPERATOR_CONTROL)")


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog=PROG, description="Ground-station tools for the eVTOL SITL flight stack.",
                epilog="Exit status: 0 done, 1 refused or timed out, 2 bad command line. See docs/gcs_tools.md.")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser, metavar="SUBCOMMAND")

    hp = sub.add_parser("hover", help="arm, take off to an altitude and wait until it holds",
                        description="Arm (unless armed), send MAV_CMD_NAV_TAKEOFF (COMMAND_INT, frame "
                                    "GLOBAL_RELATIVE_ALT) and wait until EXTENDED_SYS_STATE says in air and "
                                    "the altitude holds.")
    hp.add_argument("--alt", type=_altitude, required=True, help="altitude above home, m")
    hp.add_argument("--tolerance", type=_positive("tolerance"), default=0.5, metavar="M",
                    help="altitude band that counts as holding, m (default 0.5)")
    hp.add_argument("--hold", type=positive_seconds, default=2.0, metavar="S",
                    help="sim seconds it must stay in the band (default 2)")
    _live(hp, 180.0)
    hp.set_defaults(func=_cmd_hover)

    lp = sub.add_parser("land", help="land in place, wait for the ground and the disarm",
                        description="Send MAV_CMD_NAV_LAND, wait for landed state ON_GROUND and for the "
                                    "vehicle to disarm (LND_DISARM_S), disarming it ourselves otherwise.")
    _live(lp, 180.0)
    lp.set_defaults(func=_cmd_land)

    ip = sub.add_parser("inject", help="inject (or restore) a motor failure over MAVLink",
                        description="MAV_CMD_INJECT_FAILURE with FAILURE_UNIT_SYSTEM_MOTOR: --power R sends "
                                    "FAILURE_TYPE_WRONG with param4 = R (R = 0 sends FAILURE_TYPE_OFF), --restore "
                                    "sends FAILURE_TYPE_OK. The autopilot refuses (DENIED) while SYS_FAILURE_EN "
                                    "is 0: --enable sets it to 1 first.")
    ip.add_argument("--motor", type=_motor_or_all, required=True,
                    help="motor in the paper's numbering 1 FR, 2 FL, 3 MR, 4 ML, 5 RR, 6 RL (0 = all)")
    ip.add_argument("--power", type=fraction, default=None, help="remaining power fraction 0..1 (0 = off)")
    ip.add_argument("--restore", action="store_true", help="restore the motor to full power")
    ip.add_argument("--enable", action="store_true", help="set SYS_FAILURE_EN = 1 first")
    ip.add_argument("--wait-detect", action="store_true", help="wait for the detector's STATUSTEXT")
    ip.add_argument("--detect-timeout", type=positive_seconds, default=20.0, metavar="S",
                    help="how long to wait for the detection (default 20 s)")
    _live(ip, 10.0)
    ip.set_defaults(func=_cmd_inject)

    pp = sub.add_parser("params", help="list, get or set parameters",
                        description="The MAVLink parameter protocol: list (PARAM_REQUEST_LIST, missing "
                                    "indices re-read), get NAME (PARAM_REQUEST_READ), set NAME VALUE "
                                    "(PARAM_SET, confirmed by the echoed PARAM_VALUE; a refusal exits 1 with "
                                    "the vehicle's reason).")
    psub = pp.add_subparsers(dest="action", required=True, parser_class=Parser, metavar="ACTION")
    pl = psub.add_parser("list", help="all parameters")
    pl.add_argument("--json", action="store_true", help="print a JSON object")
    _live(pl, 15.0)
    pg = psub.add_parser("get", help="one parameter")
    pg.add_argument("name")
    pg.add_argument("--json", action="store_true", help="print a JSON object")
    _live(pg, 15.0)
    ps = psub.add_parser("set", help="set one parameter (confirmed)")
    ps.add_argument("name")
    ps.add_argument("value", type=_any_float)
    _live(ps, 15.0)
    pp.set_defaults(func=_cmd_params)

    rp = sub.add_parser("record", help="record everything received into a .tlog (and a CSV)",
                        description="Writes every packet received in the standard .tlog format (8-byte "
                                    "big-endian microsecond timestamp + raw packet), flushed as it goes; "
                                    "--timeout bounds the wait for the first packet. Stops after --duration, "
                                    "or on Ctrl-C / SIGTERM, and prints what it recorded and the sequence gaps.")
    rp.add_argument("--out", required=True, help="the .tlog file to write")
    rp.add_argument("--csv", default=None, help="also write a flat telemetry CSV (one row per position sample)")
    rp.add_argument("--duration", type=positive_seconds, default=None, help="seconds to record (default: until "
                                                                              "interrupted)")
    _live(rp, 10.0, commands=False)
    rp.set_defaults(func=_cmd_record)

    wp = sub.add_parser("watch", help="live terminal view",
                        description="Mode, armed, landed state, altitude, velocities, rates, rotor speeds, motor "
                                    "powers, detected failure and the last STATUSTEXT, redrawn a few times a "
                                    "second (plain frames when stdout is not a terminal).")
    wp.add_argument("--once", action="store_true", help="print one complete frame and exit")
    wp.add_argument("--rate", type=_positive("rate"), default=4.0, metavar="HZ", help="redraws per second (4)")
    wp.add_argument("--frames", type=_frames, default=None, help="exit after this many frames")
    wp.add_argument("--airframe", default=None, help="airframe TOML for %% of hover power (default: the paper's)")
    _live(wp, 10.0, commands=False)
    wp.set_defaults(func=_cmd_watch)

    pl_ = sub.add_parser("plot", help="PNG figures like the paper's from a recorded flight",
                         description="velocities.png, rates.png, vertical.png, altitude.png, rotor_speeds.png, "
                                     "motor_power.png (time axis: sim time, s).")
    pl_.add_argument("tlog", help="a recorded flight (.tlog)")
    pl_.add_argument("--out", default=None, help="directory for the PNGs (default: FILE_plots next to the log)")
    pl_.add_argument("--from", dest="t_from", type=float, default=None, metavar="S", help="window start, sim s")
    pl_.add_argument("--to", dest="t_to", type=float, default=None, metavar="S", help="window end, sim s")
    pl_.add_argument("--airframe", default=None, help="airframe TOML for %% of hover power (default: the paper's)")
    pl_.set_defaults(func=_cmd_plot)

    rep = sub.add_parser("report", help="paper reproduction report, or metrics of a recorded flight",
                         description="Without a file: run the paper's experiments in process for each "
                                     "configuration (airframe + controller preset) and write docs/results.md, "
                                     "results.json and figures/ (default configurations: paper and calibrated "
                                     "on the default airframe, and paper-fit when python -m sitl.fit has "
                                     "written it). With FILE.tlog: the paper's Table 5 metrics of that "
                                     "flight (RMSE with zero references, peak motor power, max |Vy|, |Vz|, "
                                     "altitude loss).")
    rep.add_argument("tlog", nargs="?", default=None, help="a recorded flight log (.tlog)")
    rep.add_argument("--preset", action="append",
                     help="run this configuration (paper, calibrated, paper-fit; another preset name: that preset "
                          "on the default airframe); repeatable (default: all default configurations)")
    rep.add_argument("--config", action="append", type=_report_config, metavar="NAME=AIRFRAME:PRESET",
                     help="run your own configuration (beside those --preset names; without --preset, only "
                          "yours): AIRFRAME a packaged airframe name or a TOML path (empty: the default), PRESET "
                          "a controller preset; repeatable")
    rep.add_argument("--duration", type=positive_seconds, default=None,
                     help="seconds per run (default: the scenario's 20 s)")
    rep.add_argument("--docs", default="docs", help="where results.md and figures/ go (default: docs)")
    rep.add_argument("--fit", default=None, metavar="FIT.json",
                     help="the fit's record, for its held-out cases (default: DOCS/fit/fit.json, if present)")
    rep.add_argument("--from", dest="t_from", type=float, default=None, metavar="S",
                     help="flight log: window start, sim s (e.g. the failure time)")
    rep.add_argument("--to", dest="t_to", type=float, default=None, metavar="S", help="flight log: window end, sim s")
    rep.add_argument("--json", action="store_true", help="flight log: print JSON")
    rep.add_argument("--airframe", default=None,
                     help="flight log: airframe TOML for the hover power (default: the paper's)")
    rep.set_defaults(func=_cmd_report)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; every failure is one line on stderr and a non-zero status (no traceback)."""
    from gcs_tools.commands import ToolError
    from gcs_tools.flightlog import FlightLogError
    from gcs_tools.link import LinkError

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2, already printed)
        return int(exc.code or 0)
    name = f"{PROG} {args.command}"
    try:
        return args.func(args)
    except CliError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (ToolError, LinkError, FlightLogError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as exc:
        print(f"{name}: {exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else ""), file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug must still end in one line, not a traceback
        print(f"{name}: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
