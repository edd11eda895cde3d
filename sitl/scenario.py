"""Scenarios as data files: the paper's (sitl/scenarios/NAME.toml, loaded by name) or yours (by path).

Schema (docs/scenarios.md), every key optional but a failure's motor and power::

    name = "my-case"                 # default: the file's stem
    description = "one line"
    duration_s = 20.0                # > 0, at most 600
    pitch_rate_deg_s = -2.9          # the gust: initial body pitch rate (nose down negative), deg/s
    roll_rate_deg_s = 0.0            # initial body roll rate, deg/s
    [[failures]]                     # or failures = [{ motor = 1, power = 0.33 }, ...]
    motor = 1                        # 1..6 (paper numbering: 1 front-right ... 6 rear-left)
    power = 0.33                     # remaining fraction of hover power, [0, 1]
    at_s = 0.0                       # when, s (>= 0)
    ramp_s = 0.0                     # linear ramp from the healthy peak down to power, s (>= 0)

An unknown key, a wrong type or a value out of range is refused with ``ScenarioError`` naming the file,
the key and the reason (one line; the CLIs exit 2 with it).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from sitl.esc import FailureError, MotorFailure

MAX_DURATION_S = 600.0
_KEYS = {"name": str, "description": str, "duration_s": float, "failures": list, "pitch_rate_deg_s": float,
         "roll_rate_deg_s": float}
_FAILURE_KEYS = {"motor": int, "power": float, "at_s": float, "ramp_s": float}


class ScenarioError(ValueError):
    """Unknown scenario or a malformed scenario file (the message names the key and the reason)."""


@dataclass(frozen=True)
class Scenario:
    """A run: failures (absolute times), the initial gust as body rates, and a default duration."""

    name: str
    description: str
    duration_s: float
    failures: tuple[MotorFailure, ...]
    pitch_rate_deg_s: float = 0.0
    roll_rate_deg_s: float = 0.0

    def __post_init__(self) -> None:
        for k in ("duration_s", "pitch_rate_deg_s", "roll_rate_deg_s"):
            if not math.isfinite(getattr(self, k)):
                raise ScenarioError(f"scenario {self.name}: {k} must be finite")
        if not 0 < self.duration_s <= MAX_DURATION_S:
            raise ScenarioError(f"scenario {self.name}: duration_s must be in (0, {MAX_DURATION_S:g}] s, "
                                f"got {self.duration_s:g}")


def scenario_names() -> list[str]:
    """Names of the packaged scenarios, sorted."""
    files = resources.files("sitl.scenarios").iterdir()
    return sorted(f.name[:-5] for f in files if f.name.endswith(".toml"))


def _typed(where: str, key: str, value: Any, kind: type) -> Any:
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{where}: {key} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ScenarioError(f"{where}: {key} must be finite, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: {key} must be an integer, got {value!r}")
        return value
    if not isinstance(value, kind):
        raise ScenarioError(f"{where}: {key} must be a {kind.__name__}, got {value!r}")
    return value


def parse_scenario(data: dict, name: str, where: str) -> Scenario:
    """A Scenario from a parsed TOML table; ``where`` names the source in errors."""
    for key in data:
        if key not in _KEYS:
            raise ScenarioError(f"{where}: unknown key {key!r}; valid: {', '.join(sorted(_KEYS))}")
    vals = {k: _typed(where, k, v, _KEYS[k]) for k, v in data.items()}
    failures = []
    for i, f in enumerate(vals.get("failures", [])):
        fw = f"{where}: failures[{i}]"
        if not isinstance(f, dict):
            raise ScenarioError(f"{fw} must be a table like {{ motor = 1, power = 0.33 }}, got {f!r}")
        for key in f:
            if key not in _FAILURE_KEYS:
                raise ScenarioError(f"{fw}: unknown key {key!r}; valid: {', '.join(_FAILURE_KEYS)}")
        for key in ("motor", "power"):
            if key not in f:
                raise ScenarioError(f"{fw}: missing key {key!r}")
        fv = {k: _typed(fw, k, v, _FAILURE_KEYS[k]) for k, v in f.items()}
        try:
            failures.append(MotorFailure(fv["motor"], fv["power"], fv.get("at_s", 0.0), fv.get("ramp_s", 0.0)))
        except FailureError as exc:
            raise ScenarioError(f"{fw}: {exc}") from None
    try:
        return Scenario(
            name=vals.get("name", name),
            description=vals.get("description", ""),
            duration_s=vals.get("duration_s", 20.0),
            failures=tuple(failures),
            pitch_rate_deg_s=vals.get("pitch_rate_deg_s", 0.0),
            roll_rate_deg_s=vals.get("roll_rate_deg_s", 0.0),
        )
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {str(exc).split(': ', 1)[-1]}") from None


def is_scenario_path(case: str) -> bool:
    """True when ``case`` names a file (ends in .toml or contains a path separator), not a packaged name."""
    return case.endswith(".toml") or "/" in case or "\\" in case


def load_scenario(case: str) -> Scenario:
    """A packaged scenario by name, or a scenario file by path (module docstring for the schema).

    ScenarioError lists the valid names when a name is unknown, and names the key and the reason when a
    file is malformed."""
    if is_scenario_path(case):
        path = Path(case)
        if not path.is_file():
            raise ScenarioError(f"scenario file {case}: not found")
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"scenario file {case}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise ScenarioError(f"scenario file {case}: {exc.strerror}") from None
        return parse_scenario(data, path.stem, f"scenario file {case}")
    names = scenario_names()
    if case not in names:
        raise ScenarioError(f"unknown case {case!r}; valid: {', '.join(names)}, or a path to a scenario .toml file")
    data = tomllib.loads(resources.files("sitl.scenarios").joinpath(f"{case}.toml").read_text())
    return parse_scenario(data, case, f"scenario {case}")
