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


def motor_number(text: str) -> int:
    """argparse type: a motor number 1..6."""
    try:
        m = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"motor must be an integer 1..6, got {text!r}") from None
    if not 1 <= m <= 6:
        raise argparse.ArgumentTypeError(f"motor must be 1..6, got {m}")
    return m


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
