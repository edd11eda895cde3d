"""The ground-station options of ``python -m autopilot``: ports, bind address, signing, control.

``add_arguments(parser)`` adds them; ``config_from_args(args)`` turns them into a validated ``GcsConfig`` or
raises ``GcsOptionError`` with one line (the CLI prints it and exits 2). The policy of DESIGN.md section 1:
the ground-station links bind 127.0.0.1 unless ``--gcs-host`` says otherwise, and a non-loopback bind needs
signing (``--signing-key-file``) or the explicit ``--insecure-unsigned-remote`` (logged as a warning at
start). The HIL and CAN links are not configured here: they stay on loopback.
"""

from __future__ import annotations

import argparse
import logging
import sys

from autopilot.gcs.config import GcsConfig, is_loopback, remote_bind_error
from autopilot.gcs.links import LinkConfig, check_host
from autopilot.gcs.signing import SigningKeyError, load_key_file

_log = logging.getLogger("autopilot.gcs")


class GcsOptionError(ValueError):
    """A ground-station option that cannot be used (one line, never a key)."""


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The ground-station options (ports, bind address, signing, control hand-over)."""
    ap.add_argument("--gcs-port", type=int, default=14550, help="ground station UDP port we send to (14550)")
    ap.add_argument("--gcs-bind-port", type=int, default=18570, help="our UDP port for the ground station (18570)")
    ap.add_argument("--api-port", type=int, default=14540, help="API client (MAVSDK) UDP port we send to (14540)")
    ap.add_argument("--api-bind-port", type=int, default=14580, help="our UDP port for API clients (14580)")
    ap.add_argument("--gcs-host", default="127.0.0.1", metavar="ADDR",
                    help="address the ground-station links bind to (default 127.0.0.1; 0.0.0.0 or a LAN address "
                         "for a ground station on another machine: needs --signing-key-file)")
    ap.add_argument("--gcs-remote-host", default="127.0.0.1", metavar="ADDR",
                    help="address the telemetry always goes to besides the ground stations heard from "
                         "(default 127.0.0.1; a LAN address needs --gcs-host too)")
    ap.add_argument("--signing-key-file", default=None, metavar="PATH",
                    help="MAVLink 2 signing on with this key: 32 raw bytes, or one passphrase line (SHA-256, as "
                         "MAVProxy's 'signing key'); mode 600")
    ap.add_argument("--insecure-unsigned-remote", action="store_true",
                    help="allow a non-loopback --gcs-host WITHOUT signing (anyone who reaches it can fly)")
    ap.add_argument("--gcs-control-timeout", type=float, default=3.0, metavar="S",
                    help="seconds of silence after which the controlling ground station loses control (3)")
    ap.add_argument("--no-gcs", action="store_true", help="no ground-station endpoint")
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1..255)")


def config_from_args(args: argparse.Namespace, auto_statustext: bool = False) -> GcsConfig:
    """The endpoint's configuration from the parsed options; ``GcsOptionError`` (one line) if unusable."""
    try:
        key = None if args.signing_key_file is None else load_key_file(args.signing_key_file)
    except SigningKeyError as exc:
        raise GcsOptionError(str(exc)) from None
    try:
        for host, what in ((args.gcs_host, "--gcs-host"), (args.gcs_remote_host, "--gcs-remote-host")):
            check_host(host, what, allow_non_loopback=True)
        links = (LinkConfig("gcs", args.gcs_host, args.gcs_bind_port, args.gcs_remote_host, args.gcs_port),
                 LinkConfig("api", args.gcs_host, args.api_bind_port, args.gcs_remote_host, args.api_port))
        why = remote_bind_error(links, key is not None, args.insecure_unsigned_remote)
        if why is not None:
            raise GcsOptionError(why)
        remote = any(not is_loopback(lk.bind_host) for lk in links)
        if not remote and not is_loopback(args.gcs_remote_host):
            raise GcsOptionError("--gcs-remote-host off this machine needs --gcs-host (and signing)")
        cfg = GcsConfig(system_id=args.sysid, auto_statustext=auto_statustext, links=links,
                        allow_non_loopback=remote, signing_key=key, control_timeout_s=args.gcs_control_timeout)
    except ValueError as exc:
        if isinstance(exc, GcsOptionError):
            raise
        raise GcsOptionError(str(exc)) from None
    if remote and key is None:
        _log.warning("INSECURE: ground-station links on %s without MAVLink signing (--insecure-unsigned-remote): "
                     "anyone who can reach this address can arm, disarm and set parameters", args.gcs_host)
        print(f"WARNING: ground-station links on {args.gcs_host} WITHOUT signing (--insecure-unsigned-remote): "
              "anyone who can reach them can fly this vehicle", file=sys.stderr, flush=True)
    return cfg
