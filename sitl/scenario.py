"""Paper scenarios as data files (sitl/scenarios/NAME.toml), loaded by name."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources

from sitl.esc import FailureError, MotorFailure

_KEYS = {"name", "description", "duration_s", "failures", "pitch_rate_deg_s", "roll_rate_deg_s"}


class ScenarioError(ValueError):
    """Unknown scenario or a malformed scenario file."""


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
        if self.duration_s <= 0:
            raise ScenarioError(f"scenario {self.name}: duration_s must be > 0")


def scenario_names() -> list[str]:
    """Names of the packaged scenarios, sorted."""
    files = resources.files("sitl.scenarios").iterdir()
    return sorted(f.name[:-5] for f in files if f.name.endswith(".toml"))


def load_scenario(name: str) -> Scenario:
    """Load a packaged scenario by name; ScenarioError lists the valid names when unknown."""
    names = scenario_names()
    if name not in names:
        raise ScenarioError(f"unknown case {name!r}; valid: {', '.join(names)}")
    data = tomllib.loads(resources.files("sitl.scenarios").joinpath(f"{name}.toml").read_text())
    unknown = set(data) - _KEYS
    if unknown:
        raise ScenarioError(f"scenario {name}: unknown keys {sorted(unknown)}")
    try:
        failures = tuple(
            MotorFailure(int(f["motor"]), float(f["power"]), float(f.get("at_s", 0.0)), float(f.get("ramp_s", 0.0)))
            for f in data.get("failures", [])
        )
    except (KeyError, TypeError, FailureError) as exc:
        raise ScenarioError(f"scenario {name}: bad failure entry: {exc}") from None
    return Scenario(
        name=data.get("name", name),
        description=data.get("description", ""),
        duration_s=float(data.get("duration_s", 20.0)),
        failures=failures,
        pitch_rate_deg_s=float(data.get("pitch_rate_deg_s", 0.0)),
        roll_rate_deg_s=float(data.get("roll_rate_deg_s", 0.0)),
    )
