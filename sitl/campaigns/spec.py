"""The space of campaign cases: one run (``RunSpec``), the axes it varies along, grids and seeded samples.

An axis is one field of ``RunSpec`` (``AXES`` lists them with flag, bounds, default and meaning). A campaign
gives each axis either a list of values or a range:

- a list (``1,4`` / ``0,0.33,0.66`` / TOML ``[1, 4]``): the grid takes every value, a sample picks one uniformly;
- ``lo:hi:n`` (TOML ``{ min = 0.0, max = 1.0, n = 11 }``): n evenly spaced values, lo and hi included (a list);
- ``lo:hi`` (TOML ``{ min = 0.0, max = 1.0 }``): a range, drawn uniformly by ``--samples`` only.

The grid is the product of the axes in ``AXES`` order (the controller innermost, so one case's controllers sit
side by side); ``--samples N --seed S`` draws N runs with ``numpy.random.default_rng(S)``, the axes in the same
order, floats rounded to ``SAMPLE_DECIMALS`` places. Either way the list of runs depends on the specification
alone, and each run's id is a hash of its fields, so a resumed or a distributed campaign names the same runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evtol.airframe import Airframe

MAX_RUNS = 20000
MAX_DURATION_S = 600.0
SAMPLE_DECIMALS = 4
N_MOTORS = 6


class SpecError(ValueError):
    """A campaign specification that cannot be run; the message names the flag or key and the reason."""


@dataclass(frozen=True)
class Axis:
    """One dimension of the case space: the ``RunSpec`` field ``name``, its CLI ``flag``, the value type
    (``int``, ``float`` or ``str``), closed bounds [lo, hi] (None for names), default values and meaning."""

    name: str
    flag: str
    kind: type
    lo: float | None
    hi: float | None
    default: tuple
    doc: str


AXES: tuple[Axis, ...] = (
    Axis("motor", "--motors", int, 0, N_MOTORS, (1,), "failed motor, paper numbering 1..6; 0 = none (healthy)"),
    Axis("power", "--powers", float, 0.0, 1.0, (0.33,), "remaining power fraction of the failed motor"),
    Axis("at_s", "--fail-at", float, 0.0, MAX_DURATION_S, (0.0,), "time of the failure, s"),
    Axis("ramp_s", "--ramp", float, 0.0, MAX_DURATION_S, (0.0,),
         "ramp of the available power from the healthy peak down to the remaining power, s (both failures)"),
    Axis("motor2", "--motors2", int, 0, N_MOTORS, (0,), "a second failed motor, 0 = none"),
    Axis("power2", "--powers2", float, 0.0, 1.0, (0.33,), "remaining power fraction of the second motor"),
    Axis("at2_s", "--fail2-at", float, 0.0, MAX_DURATION_S, (0.0,), "time of the second failure, s"),
    Axis("pitch_rate_deg_s", "--pitch-rates", float, -60.0, 60.0, (-2.9,), "gust: initial body pitch rate, deg/s"),
    Axis("roll_rate_deg_s", "--roll-rates", float, -60.0, 60.0, (0.0,), "gust: initial body roll rate, deg/s"),
    Axis("mass_scale", "--mass-scale", float, 0.5, 2.0, (1.0,), "plant body mass / the autopilot's"),
    Axis("roll_inertia_scale", "--roll-inertia-scale", float, 0.5, 2.0, (1.0,), "plant roll inertia / the autopilot's"),
    Axis("pitch_inertia_scale", "--pitch-inertia-scale", float, 0.5, 2.0, (1.0,),
         "plant pitch inertia / the autopilot's"),
    Axis("yaw_inertia_scale", "--yaw-inertia-scale", float, 0.5, 2.0, (1.0,), "plant yaw inertia / the autopilot's"),
    Axis("thrust_scale", "--thrust-scale", float, 0.5, 2.0, (1.0,), "plant thrust coefficient k_T / the autopilot's"),
    Axis("drag_scale", "--drag-scale", float, 0.0, 4.0, (1.0,),
         "plant body drag (C_d x area, each axis) / the autopilot's"),
    Axis("hub_scale", "--hub-scale", float, 0.5, 2.0, (1.0,),
         "plant hub arm (x and y of every hub from the CG) / the autopilot's"),
    Axis("controller", "--controllers", str, None, None, ("ampc",),
         "controller: ampc, mpc, lqr or a user class (pkg.mod:Class, path/file.py:Class)"),
)
AXIS = {a.name: a for a in AXES}
#: The mismatch axes and the airframe fields each one scales.
MISMATCH_FIELDS: dict[str, tuple[str, ...]] = {
    "mass_scale": ("body_mass_kg",),
    "roll_inertia_scale": ("body_roll_kg_m2",),
    "pitch_inertia_scale": ("body_pitch_kg_m2",),
    "yaw_inertia_scale": ("body_yaw_kg_m2",),
    "thrust_scale": ("thrust_coefficient_N_s2",),
    "drag_scale": ("drag_area_frd_m2",),
    "hub_scale": ("position_frd_m",),
}


@dataclass(frozen=True)
class RunSpec:
    """One campaign run: the failures, the gust, the plant's mismatch against the autopilot's model, the
    controller and its preset, the duration and the failure-status source (``detector`` False: known, as in
    the paper). Field meanings, units and bounds: ``AXES``. Validated on construction (``SpecError``)."""

    motor: int = 1
    power: float = 0.33
    at_s: float = 0.0
    ramp_s: float = 0.0
    motor2: int = 0
    power2: float = 0.33
    at2_s: float = 0.0
    pitch_rate_deg_s: float = -2.9
    roll_rate_deg_s: float = 0.0
    mass_scale: float = 1.0
    roll_inertia_scale: float = 1.0
    pitch_inertia_scale: float = 1.0
    yaw_inertia_scale: float = 1.0
    thrust_scale: float = 1.0
    drag_scale: float = 1.0
    hub_scale: float = 1.0
    controller: str = "ampc"
    preset: str = "paper"
    duration_s: float = 20.0
    detector: bool = False

    def __post_init__(self) -> None:
        for a in AXES:
            check_value(a, getattr(self, a.name), a.name)
        if not (isinstance(self.duration_s, float) and math.isfinite(self.duration_s)
                and 0 < self.duration_s <= MAX_DURATION_S):
            raise SpecError(f"duration_s must be in (0, {MAX_DURATION_S:g}] s, got {self.duration_s!r}")
        if not isinstance(self.preset, str) or not isinstance(self.detector, bool):
            raise SpecError("preset must be a name and detector a bool")
        if self.motor2 and (self.motor2 == self.motor or not self.motor):
            raise SpecError(f"motor2 {self.motor2} needs a first failed motor other than it (motor {self.motor})")

    @property
    def run_id(self) -> str:
        """12 hex digits of the SHA-256 of the fields: the same run has the same id in every campaign."""
        text = json.dumps(dataclasses.asdict(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    @property
    def mismatched(self) -> bool:
        """True when the plant differs from the autopilot's model."""
        return any(getattr(self, k) != 1.0 for k in MISMATCH_FIELDS)


def check_value(axis: Axis, value: Any, where: str) -> Any:
    """``value`` if it has the axis' type and lies in its bounds, else SpecError naming ``where``."""
    if axis.kind is str:
        if not isinstance(value, str) or not value:
            raise SpecError(f"{where}: expected a name, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, axis.kind):
        raise SpecError(f"{where}: expected {'an integer' if axis.kind is int else 'a number'}, got {value!r}")
    if not math.isfinite(value) or not axis.lo <= value <= axis.hi:
        raise SpecError(f"{where}: {value!r} outside [{axis.lo:g}, {axis.hi:g}] ({axis.doc})")
    return value


def canonical(spec: RunSpec) -> RunSpec:
    """The run with the fields that cannot matter set to fixed values (no first failure: no failure at all,
    power 1; no second failure: power2 1, at2_s 0), so a grid never holds the same run twice."""
    if spec.motor == 0:
        spec = dataclasses.replace(spec, power=1.0, at_s=0.0, ramp_s=0.0, motor2=0)
    if spec.motor2 == 0:
        spec = dataclasses.replace(spec, power2=1.0, at2_s=0.0)
    return spec


@dataclass(frozen=True)
class Range:
    """A closed interval [lo, hi] drawn uniformly by random sampling."""

    lo: float
    hi: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo <= self.hi):
            raise SpecError(f"range {self.lo}:{self.hi}: needs finite lo <= hi")


AxisValues = tuple | Range


@dataclass(frozen=True)
class Campaign:
    """A whole campaign: values per axis (a tuple of values or a ``Range``), the fixed settings, and either a
    grid (``samples`` 0) or ``samples`` random runs drawn with ``seed``. ``healthy`` adds one run without a
    failure per distinct gust, mismatch and controller. Validated on construction."""

    axes: dict[str, AxisValues] = field(default_factory=dict)
    preset: str = "paper"
    duration_s: float = 20.0
    detector: bool = False
    healthy: bool = False
    samples: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        for name, values in self.axes.items():
            if name not in AXIS:
                raise SpecError(f"unknown axis {name!r}; valid: {', '.join(AXIS)}")
            a = AXIS[name]
            if isinstance(values, Range):
                if a.kind is not float:
                    raise SpecError(f"{a.flag}: a range lo:hi is for numbers; give a list")
                if self.samples == 0:
                    raise SpecError(f"{a.flag}: a range lo:hi is drawn by --samples; for a grid give lo:hi:n or a list")
                for v in (values.lo, values.hi):
                    check_value(a, v, a.flag)
            else:
                if not values:
                    raise SpecError(f"{a.flag}: no values")
                for v in values:
                    check_value(a, v, a.flag)
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or not 0 <= self.samples <= MAX_RUNS:
            raise SpecError(f"samples must be an integer in [0, {MAX_RUNS}], got {self.samples!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise SpecError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= MAX_DURATION_S):
            raise SpecError(f"duration_s must be in (0, {MAX_DURATION_S:g}] s, got {self.duration_s!r}")

    def values(self, name: str) -> AxisValues:
        """The axis' values in this campaign (its default when not given)."""
        return self.axes.get(name, AXIS[name].default)

    def controllers(self) -> tuple[str, ...]:
        """Every controller the campaign uses (for checking them before anything starts)."""
        v = self.values("controller")
        return tuple(v) if not isinstance(v, Range) else ()

    def runs(self) -> list[RunSpec]:
        """The runs, in order, without duplicates (``canonical``); SpecError beyond ``MAX_RUNS``."""
        base = self.sample() if self.samples else self.grid()
        if self.healthy:
            base += [dataclasses.replace(s, motor=0) for s in base]
        out = _unique(canonical(s) for s in base)
        if len(out) > MAX_RUNS:
            raise SpecError(f"{len(out)} runs requested; at most {MAX_RUNS} per campaign")
        return out

    def _fixed(self) -> dict:
        return {"preset": self.preset, "duration_s": float(self.duration_s), "detector": self.detector}

    def grid(self) -> list[RunSpec]:
        """Every combination of the axes' values, in ``AXES`` order (pairs with motor2 = motor are left out)."""
        n = math.prod(len(self.values(a.name)) for a in AXES)
        if n > 50 * MAX_RUNS:
            raise SpecError(f"the grid has {n} combinations; at most {MAX_RUNS} runs per campaign")
        fixed = self._fixed()
        out = []
        for combo in itertools.product(*(self.values(a.name) for a in AXES)):
            vals = dict(zip(AXIS, combo, strict=True))
            if vals["motor2"] and (vals["motor2"] == vals["motor"] or not vals["motor"]):
                continue
            out.append(RunSpec(**vals, **fixed))
        return out

    def sample(self) -> list[RunSpec]:
        """``samples`` runs drawn with ``numpy.random.default_rng(seed)``: per run, per axis in ``AXES`` order,
        a uniform draw from a range (rounded to ``SAMPLE_DECIMALS``) or a uniform choice from a list (the
        second motor from the list without the first)."""
        rng = np.random.default_rng(self.seed)
        fixed = self._fixed()
        out = []
        for _ in range(self.samples):
            vals: dict[str, Any] = {}
            for a in AXES:
                v = self.values(a.name)
                if isinstance(v, Range):
                    vals[a.name] = round(float(rng.uniform(v.lo, v.hi)), SAMPLE_DECIMALS)
                    continue
                choices = list(v)
                if a.name == "motor2":
                    choices = [m for m in choices if m == 0 or m != vals["motor"]] if vals["motor"] else [0]
                    choices = choices or [0]
                vals[a.name] = choices[int(rng.integers(len(choices)))]
            out.append(RunSpec(**vals, **fixed))
        return out


def _unique(specs) -> list[RunSpec]:
    seen: set[RunSpec] = set()
    out = []
    for s in specs:
        if s not in seen:
            seen.add(s)
            out.append(s)
    return out


# ---- values from flags and TOML ------------------------------------------------------------------------------


def _number(a: Axis, text: str) -> float | int:
    try:
        return a.kind(text) if a.kind is int else float(text)
    except ValueError:
        raise SpecError(f"{a.flag}: expected {'integers' if a.kind is int else 'numbers'}, got {text!r}") from None


def parse_flag(a: Axis, text: str) -> AxisValues:
    """Values of axis ``a`` from a flag: ``v1,v2,...``, ``lo:hi:n`` (n values), ``lo:hi`` (a ``Range``); for
    motors also ``1-6``. Each value is checked against the axis' bounds (SpecError naming the flag)."""
    text = text.strip()
    if a.kind is str:
        vals = tuple(v.strip() for v in text.split(",") if v.strip())
        if not vals:
            raise SpecError(f"{a.flag}: no values")
        return vals
    if a.kind is float and ":" in text:
        parts = text.split(":")
        if len(parts) not in (2, 3):
            raise SpecError(f"{a.flag}: expected lo:hi or lo:hi:n, got {text!r}")
        lo, hi = _number(a, parts[0]), _number(a, parts[1])
        for v in (lo, hi):
            check_value(a, v, a.flag)
        if len(parts) == 2:
            return Range(lo, hi)
        try:
            n = int(parts[2])
        except ValueError:
            raise SpecError(f"{a.flag}: n in lo:hi:n must be an integer, got {parts[2]!r}") from None
        return linspace(a, lo, hi, n)
    out: list = []
    for part in text.split(","):
        part = part.strip()
        if a.kind is int and "-" in part.lstrip("-"):
            lo_s, hi_s = part.split("-", 1)
            out.extend(range(_number(a, lo_s), _number(a, hi_s) + 1))
        else:
            out.append(_number(a, part))
    for v in out:
        check_value(a, v, a.flag)
    return tuple(out)


def linspace(a: Axis, lo: float, hi: float, n: int) -> tuple[float, ...]:
    """n values from lo to hi, evenly spaced, rounded to ``SAMPLE_DECIMALS`` (n = 1: lo)."""
    if not 1 <= n <= 1000:
        raise SpecError(f"{a.flag}: n in lo:hi:n must be in 1..1000, got {n}")
    if n == 1:
        return (float(lo),)
    return tuple(round(lo + (hi - lo) * i / (n - 1), SAMPLE_DECIMALS) for i in range(n))


def toml_values(a: Axis, value: Any, where: str) -> AxisValues:
    """Values of axis ``a`` from a campaign file: a list, a single value, ``{min, max}`` or ``{min, max, n}``."""
    if isinstance(value, dict):
        extra = set(value) - {"min", "max", "n"}
        if extra or not {"min", "max"} <= set(value):
            raise SpecError(f"{where}: a range is {{ min = .., max = .. }} or {{ min = .., max = .., n = .. }}")
        lo, hi = value["min"], value["max"]
        if a.kind is int and isinstance(lo, int) and isinstance(hi, int) and "n" not in value:
            vals = tuple(range(lo, hi + 1))
        elif a.kind is not float:
            raise SpecError(f"{where}: a range is for numbers; give a list")
        else:
            lo, hi = (check_value(a, _num(v, where), where) for v in (lo, hi))
            if "n" not in value:
                return Range(lo, hi)
            if isinstance(value["n"], bool) or not isinstance(value["n"], int):
                raise SpecError(f"{where}: n must be an integer")
            return linspace(a, lo, hi, value["n"])
    else:
        vals = tuple(value) if isinstance(value, list) else (value,)
    if a.kind is float:
        vals = tuple(_num(v, where) for v in vals)
    for v in vals:
        check_value(a, v, where)
    if not vals:
        raise SpecError(f"{where}: no values")
    return vals


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SpecError(f"{where}: expected a number, got {v!r}")
    return float(v)


#: Top-level keys of a campaign file besides [axes], with their types.
FILE_KEYS = {"preset": str, "duration_s": float, "detector": bool, "healthy": bool, "samples": int, "seed": int}


def load_campaign_file(path: Path) -> dict[str, Any]:
    """The settings of a campaign TOML file (docs/campaigns.md) as keyword arguments of ``Campaign``.

    SpecError (one line, naming the file and the key) for a missing file, malformed TOML, an unknown key, a
    wrong type or a value out of bounds."""
    where = f"campaign file {path}"
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SpecError(f"{where}: not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SpecError(f"{where}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise SpecError(f"{where}: {exc.strerror}") from None
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key == "axes":
            if not isinstance(value, dict):
                raise SpecError(f"{where}: [axes] must be a table")
            axes = {}
            for name, v in value.items():
                if name not in AXIS:
                    raise SpecError(f"{where}: unknown axis {name!r}; valid: {', '.join(AXIS)}")
                axes[name] = toml_values(AXIS[name], v, f"{where}: axes.{name}")
            out["axes"] = axes
        elif key in FILE_KEYS:
            kind = FILE_KEYS[key]
            if kind is float:
                value = _num(value, f"{where}: {key}")
            elif isinstance(value, bool) != (kind is bool) or not isinstance(value, kind):
                raise SpecError(f"{where}: {key} must be a {kind.__name__}, got {value!r}")
            out[key] = value
        else:
            raise SpecError(f"{where}: unknown key {key!r}; valid: axes, {', '.join(FILE_KEYS)}")
    return out


# ---- the plant of a run --------------------------------------------------------------------------------------


def plant_airframe(af: Airframe, spec: RunSpec) -> Airframe:
    """The plant's airframe: the autopilot's ``af`` with the run's mismatch factors applied (``af`` itself when
    there is none, so a matched run is the same objects as ``python -m sitl.run``). Hub scaling moves x and y of
    every hub (the arm), not the rotor plane's height."""
    if not spec.mismatched:
        return af
    changes: dict[str, Any] = {
        "body_mass_kg": af.body_mass_kg * spec.mass_scale,
        "body_roll_kg_m2": af.body_roll_kg_m2 * spec.roll_inertia_scale,
        "body_pitch_kg_m2": af.body_pitch_kg_m2 * spec.pitch_inertia_scale,
        "body_yaw_kg_m2": af.body_yaw_kg_m2 * spec.yaw_inertia_scale,
        "thrust_coefficient_N_s2": af.thrust_coefficient_N_s2 * spec.thrust_scale,
        "drag_area_frd_m2": tuple(d * spec.drag_scale for d in af.drag_area_frd_m2),
        "position_frd_m": tuple((x * spec.hub_scale, y * spec.hub_scale, z) for x, y, z in af.position_frd_m),
    }
    return af.replace(**changes)


def mismatch_label(spec: RunSpec) -> str:
    """'nominal', or the factors that differ from 1, e.g. 'mass x1.1, thrust x0.95'."""
    parts = [f"{k.removesuffix('_scale').replace('_', ' ')} x{getattr(spec, k):g}"
             for k in MISMATCH_FIELDS if getattr(spec, k) != 1.0]
    return ", ".join(parts) or "nominal"
