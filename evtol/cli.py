"""Shared command-line helpers: argument types and a one-line-error wrapper (no tracebacks)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable


class Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr (no usage dump), exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def int_in(name: str, lo: int, hi: int | None = None, note: str = "") -> Callable[[str], int]:
    """argparse type factory: an integer in [lo, hi] (hi None: no upper bound); ``name`` and ``note``
    (e.g. " (0 = all)") go into the one-line error."""
    span = f"{lo}..{hi}" if hi is not None else f">= {lo}"

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer {span}{note}, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{name} must be {span}{note}, got {v}")
        return v

    return parse


def positive_number(name: str, unit: str = "") -> Callable[[str], float]:
    """argparse type factory: a finite number > 0 (``unit``, e.g. " m above home", goes into the error)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number > 0{unit}, got {text!r}") from None
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0{unit}, got {text}")
        return v

    return parse


#: argparse type: a motor number 1..6 (paper numbering).
motor_number = int_in("motor", 1, 6)


def fraction(text: str) -> float:
    """argparse type: a finite number in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not math.isfinite(v) or not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text}")
    return v


def positive_seconds(text: str) -> float:
    """argparse type: a finite duration > 0 s."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text}")
    return v


def add_busy_poll_option(ap: argparse.ArgumentParser, default_s: float, what: str) -> None:
    """``--busy-poll-us US`` (int, 0..999999, default ``default_s`` in us) of the lockstep processes;
    ``what`` says what is polled for (evtol.wire.busy_poll). The value arrives as ``args.busy_poll_us``."""
    ap.add_argument("--busy-poll-us", type=int_in("--busy-poll-us", 0, 999_999), default=round(default_s * 1e6),
                    metavar="US", help=f"{what} this long before blocking, while that pays off "
                    "(0: always block; default %(default)s; docs/performance.md)")


def run_cli(main: Callable[[], int]) -> int:
    """Run a CLI main; a CliError (or Ctrl-C) becomes one line on stderr and a non-zero exit."""
    try:
        return main()
    except CliError as exc:
        prog = _prog_name()
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _prog_name() -> str:
    """'python -m pkg.mod' for module runs, else the script name."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None and spec.name:
        name = spec.name.removesuffix(".__main__")
        return f"python -m {name}"
    return sys.argv[0].rsplit("/", 1)[-1]
