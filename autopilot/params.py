"""Typed, validated autopilot parameters, exposed over the MAVLink parameter protocol.

What this module is
-------------------
- ``ParamDef``: one parameter's definition (PX4-style name of at most 16 characters, kind "float" or
  "int", default, inclusive min/max, unit, one-line description, group). Validated on construction.
- ``ParamStore(defs, checks)``: the live values. ``set`` refuses NaN/inf, out-of-range values,
  non-integral values for int parameters, unknown names and anything a cross-parameter check rejects;
  a refusal keeps the old value and says why (``SetResult.reason``). Subscribers are called with
  ``(name, new_value)`` after every accepted set.
- ``tunable(...)``: a dataclass field that is also a parameter. Each tunable is declared once, on the
  configuration that uses it (``DetectorConfig``, ``ReferenceConfig``, ``CommanderConfig``, the MPC's);
  ``tunable_defs(Config, group)`` makes its ParamDefs, ``config_from_values(Config, values)`` the config,
  ``config_values(config)`` reads back the values a config carries, ``check_tunables`` validates ranges.
  ``autopilot.tunables`` collects every group in wire order and builds the store (``default_store``).
- ``DEFAULT_CHECKS``: the store's default cross-parameter rule (MPC_NC <= MPC_N).

Values are held as the float32 the MAVLink wire carries (PARAM_VALUE.param_value is a float32), so a
value read over MAVLink and written back is exactly a no-op and the controller uses exactly what a
ground station shows. Int parameters are limited to |value| <= 2**24 so that every one of them is an
exact float32. Ranges are checked in float64 first, then again on the float32-rounded value against
float32-rounded bounds (rounding is monotonic, so a value equal to a bound stays accepted).

Adding a parameter: declare the field with ``tunable(...)`` on the configuration that uses it (and, for a
new configuration, add its group to ``autopilot.tunables.all_param_defs``); names must be unique, the wire
index is the position in that order, and ``python -m autopilot.params --markdown`` regenerates
docs/parameters.md (a test checks that it is current).

Indices of the paper's Table 3 state vector (x1..x18) are used in the descriptions: x1 lateral
speed Vx, x2 longitudinal speed Vy, x3 vertical speed Vz, x4 pitch rate, x5 roll rate, x6 minus yaw
rate, x7..x9 Euler angles, x10..x12 positions, x13..x18 rotor speeds; u1..u6 propeller accelerations
(rad/s^2).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import struct
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "ParamDef",
    "SetResult",
    "ParamStore",
    "CrossCheck",
    "DEFAULT_CHECKS",
    "check_control_horizon",
    "to_float32",
    "tunable",
    "tunable_defs",
    "tunable_names",
    "config_from_values",
    "config_values",
    "check_tunables",
    "markdown_table",
]

NAME_MAX_LEN = 16
"""MAVLink param_id is char[16] (null-padded, no terminator when exactly 16 characters)."""

INT_ABS_MAX = 2**24
"""Largest |int| that a float32 represents exactly; every int parameter's range must lie inside."""

_NAME_RE = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
_KINDS = ("float", "int")


def to_float32(value: float) -> float:
    """Round a Python float to the nearest float32 and return it as a Python float.

    Values beyond the float32 range become +-inf (IEEE round-to-nearest), which callers treat as
    out of range.
    """
    try:
        return struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        return math.copysign(math.inf, value)


@dataclass(frozen=True)
class ParamDef:
    """One parameter definition.

    Attributes:
        name: PX4-style name, ``[A-Z][A-Z0-9_]*``, at most 16 characters.
        kind: "float" or "int". Int parameters travel as an exact float (see module docstring).
        default: value at start-up, within [min, max] (integral for int parameters).
        min: inclusive lower bound.
        max: inclusive upper bound.
        unit: SI unit string ("" for dimensionless, "steps", "bool", "enum" ...).
        description: one line, what the parameter does and where it enters (paper equation).
        group: group shown in docs/parameters.md (e.g. "MPC", "RC", "SYS", "GCS").
    """

    name: str
    kind: str
    default: float
    min: float
    max: float
    unit: str
    description: str
    group: str

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise ValueError(
                f"parameter name {self.name!r}: must match [A-Z][A-Z0-9_]* and be 1..{NAME_MAX_LEN} characters"
            )
        if self.kind not in _KINDS:
            raise ValueError(f"{self.name}: kind must be one of {_KINDS}, got {self.kind!r}")
        for field_name in ("default", "min", "max"):
            v = getattr(self, field_name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{self.name}: {field_name} must be a number, got {v!r}")
            if not math.isfinite(v):
                raise ValueError(f"{self.name}: {field_name} must be finite, got {v!r}")
        if self.min > self.max:
            raise ValueError(f"{self.name}: min {self.min} > max {self.max}")
        if not self.min <= self.default <= self.max:
            raise ValueError(f"{self.name}: default {self.default} outside [{self.min}, {self.max}]")
        if self.kind == "int":
            for field_name in ("default", "min", "max"):
                v = getattr(self, field_name)
                if float(v) != math.floor(v):
                    raise ValueError(f"{self.name}: int parameter {field_name} {v} is not integral")
                if abs(v) > INT_ABS_MAX:
                    raise ValueError(f"{self.name}: int parameter {field_name} {v} exceeds +-2**24 (float32-exact)")
        elif not math.isfinite(to_float32(self.max)) or not math.isfinite(to_float32(self.min)):
            raise ValueError(f"{self.name}: range [{self.min}, {self.max}] exceeds the float32 range")
        for field_name in ("unit", "description", "group"):
            if not isinstance(getattr(self, field_name), str):
                raise ValueError(f"{self.name}: {field_name} must be a string")
        if not self.description.strip() or "\n" in self.description:
            raise ValueError(f"{self.name}: description must be one non-empty line")
        if not self.group.strip():
            raise ValueError(f"{self.name}: group must be non-empty")

    @property
    def is_int(self) -> bool:
        """True for int parameters."""
        return self.kind == "int"


@dataclass(frozen=True)
class SetResult:
    """Outcome of ``ParamStore.set``.

    Attributes:
        name: the parameter name as given.
        ok: True when the value was accepted.
        value: the value now held (the new value if ok, the unchanged old value if refused; NaN for
            an unknown name).
        reason: empty when ok, else a one-line human-readable reason (sent to the GCS as STATUSTEXT).
    """

    name: str
    ok: bool
    value: float
    reason: str = ""


CrossCheck = Callable[[Mapping[str, float]], "str | None"]
"""A cross-parameter rule: given the candidate values (name -> value, after the proposed change),
return None if they are consistent, else a one-line reason."""


def check_control_horizon(values: Mapping[str, float]) -> str | None:
    """MPC_NC (moves applied before re-solving) must not exceed MPC_N (prediction horizon)."""
    if "MPC_NC" in values and "MPC_N" in values and values["MPC_NC"] > values["MPC_N"]:
        return f"MPC_NC ({values['MPC_NC']:g}) must be <= MPC_N ({values['MPC_N']:g})"
    return None


DEFAULT_CHECKS: tuple[CrossCheck, ...] = (check_control_horizon,)


class ParamStore:
    """Live parameter values with validation, indices for the MAVLink protocol and subscribers.

    Inputs: the definitions (their order is the MAVLink param_index order) and cross-parameter
    checks. Every default must also pass the checks, else construction fails with ValueError.
    Not thread-safe: it is owned by the autopilot loop.
    """

    def __init__(self, defs: Iterable[ParamDef], checks: Sequence[CrossCheck] = DEFAULT_CHECKS) -> None:
        self._defs: tuple[ParamDef, ...] = tuple(defs)
        for d in self._defs:
            if not isinstance(d, ParamDef):
                raise TypeError(f"expected ParamDef, got {type(d).__name__}")
        self._index: dict[str, int] = {}
        for i, d in enumerate(self._defs):
            if d.name in self._index:
                raise ValueError(f"duplicate parameter name {d.name}")
            self._index[d.name] = i
        self._checks: tuple[CrossCheck, ...] = tuple(checks)
        self._values: dict[str, float] = {d.name: self._quantize(d, d.default) for d in self._defs}
        self._subscribers: list[Callable[[str, float], None]] = []
        self.callback_errors = 0
        """Exceptions raised by subscribers (caught and counted; the set itself stands)."""
        for check in self._checks:
            reason = check(dict(self._values))
            if reason is not None:
                raise ValueError(f"default parameter values violate a cross-check: {reason}")

    # ------------------------------------------------------------------ queries
    @property
    def count(self) -> int:
        """Number of parameters (MAVLink param_count)."""
        return len(self._defs)

    def names(self) -> tuple[str, ...]:
        """All names in index order."""
        return tuple(d.name for d in self._defs)

    def definitions(self) -> tuple[ParamDef, ...]:
        """All definitions in index order."""
        return self._defs

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def definition(self, name: str) -> ParamDef:
        """The definition of ``name`` (KeyError if unknown)."""
        return self._defs[self._index[name]]

    def index(self, name: str) -> int:
        """MAVLink param_index of ``name`` (KeyError if unknown)."""
        return self._index[name]

    def by_index(self, i: int) -> ParamDef:
        """Definition at MAVLink param_index ``i`` (IndexError if out of range, including negative)."""
        if not 0 <= i < len(self._defs):
            raise IndexError(f"parameter index {i} out of range 0..{len(self._defs) - 1}")
        return self._defs[i]

    def get(self, name: str) -> float:
        """Current value (int for int parameters, float otherwise); KeyError if unknown."""
        v = self._values[name]
        return int(v) if self._defs[self._index[name]].is_int else v

    def as_dict(self) -> dict[str, float]:
        """Copy of all current values, name -> value (ints for int parameters)."""
        return {d.name: self.get(d.name) for d in self._defs}

    # ------------------------------------------------------------------ changes
    def subscribe(self, callback: Callable[[str, float], None]) -> None:
        """Register ``callback(name, new_value)``, called after every accepted set."""
        self._subscribers.append(callback)

    def validate(self, name: str, value: float) -> SetResult:
        """Check a proposed value without changing anything; ``value`` in the result is the
        float32-rounded value that ``set`` would store (or the current value if refused)."""
        if name not in self._index:
            return SetResult(name, False, math.nan, f"unknown parameter {name!r}")
        d = self._defs[self._index[name]]
        old = self.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return SetResult(name, False, old, f"{name}: {value!r} is not a number")
        value = float(value)
        if not math.isfinite(value):
            return SetResult(name, False, old, f"{name}: {value} is not finite")
        if d.is_int and value != math.floor(value):
            return SetResult(name, False, old, f"{name}: not an integer ({value:g})")
        if not d.min <= value <= d.max:
            return SetResult(name, False, old, f"{name}: {value:g} outside [{d.min:g}, {d.max:g}]")
        q = self._quantize(d, value)
        if not to_float32(d.min) <= q <= to_float32(d.max):
            return SetResult(
                name, False, old, f"{name}: {value:g} outside [{d.min:g}, {d.max:g}] (float32)"
            )
        candidate = dict(self._values)
        candidate[name] = q
        for check in self._checks:
            reason = check(candidate)
            if reason is not None:
                return SetResult(name, False, old, reason if reason.startswith(name) else f"{name}: {reason}")
        return SetResult(name, True, int(q) if d.is_int else q)

    def set(self, name: str, value: float) -> SetResult:
        """Set ``name`` to ``value`` if valid; otherwise keep the old value and say why.

        Refused: unknown names, non-numbers, NaN/inf, out of [min, max], non-integral values for int
        parameters, and anything a cross-check rejects. Subscribers run after an accepted set; their
        exceptions are caught and counted in ``callback_errors``.
        """
        result = self.validate(name, value)
        if not result.ok:
            return result
        self._values[name] = float(result.value)
        for callback in tuple(self._subscribers):
            try:
                callback(name, result.value)
            except Exception:  # noqa: BLE001 - a subscriber must not undo or block an accepted set
                self.callback_errors += 1
        return result

    @staticmethod
    def _quantize(d: ParamDef, value: float) -> float:
        return float(int(value)) if d.is_int else to_float32(float(value))


# ---------------------------------------------------------------------------- declared beside their configs
def tunable(default: Any, name: str, unit: str, lo: float, hi: float, description: str, *, kind: str = "float",
            choices: Sequence[Any] | None = None, scale: float = 1.0) -> Any:
    """A dataclass field that is also a MAVLink parameter: declare each tunable once, on the config that uses it.

    ``default`` is the field's default (in the field's own type and unit). The parameter ``name`` carries
    ``default * scale`` in ``unit`` within [lo, hi] (inclusive). ``kind`` "int" makes an integer parameter;
    ``choices`` makes an enum parameter whose value is the index into ``choices`` of the field's value
    (e.g. MPC_SOLVER: 0 "piqp", 1 "active_set"). ``scale`` converts the field to the parameter's unit
    (e.g. FD_DEBOUNCE_MS for a field in ms is 1; a field in s shown in ms would be 1e3).
    ``tunable_defs(Config, group)`` gives the ParamDefs, ``config_from_values(Config, values)`` the config,
    ``check_tunables(config)`` validates a config's tunable fields against the declared ranges.
    """
    if choices is not None:
        choices = tuple(choices)
        if default not in choices:
            raise ValueError(f"{name}: default {default!r} is not one of {choices}")
        kind, lo, hi = "int", 0, len(choices) - 1
    meta = {"param": {"name": name, "unit": unit, "min": lo, "max": hi, "description": description, "kind": kind,
                      "choices": choices, "scale": scale}}
    return field(default=default, metadata=meta)


def _tunable_fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if "param" in f.metadata]


def _to_param(meta: dict, value: Any) -> float:
    if meta["choices"] is not None:
        return float(meta["choices"].index(value))
    return float(value) * meta["scale"]


def _from_param(meta: dict, field_type: Any, value: float) -> Any:
    if meta["choices"] is not None:
        return meta["choices"][int(value)]
    v = value / meta["scale"] if meta["scale"] != 1.0 else value
    if meta["kind"] == "int":
        return int(v)
    return float(v)


def tunable_defs(cls: type, group: str) -> tuple[ParamDef, ...]:
    """The ParamDefs of a config dataclass's ``tunable`` fields, in field order, defaults from the fields."""
    out = []
    for f in _tunable_fields(cls):
        m = f.metadata["param"]
        default = _to_param(m, f.default)
        if m["kind"] == "int":
            default = int(default)
        out.append(ParamDef(m["name"], m["kind"], default, m["min"], m["max"], m["unit"], m["description"], group))
    return tuple(out)


def tunable_names(cls: type) -> tuple[str, ...]:
    """Parameter names of a config dataclass's tunable fields."""
    return tuple(f.metadata["param"]["name"] for f in _tunable_fields(cls))


def config_from_values(cls: type, values: Mapping[str, float], **fixed: Any) -> Any:
    """``cls(**fields)`` with every tunable field whose parameter is in ``values`` taken from it (others keep
    their defaults) and ``fixed`` fields given directly. The config's own validation runs as usual."""
    kw: dict[str, Any] = {}
    for f in _tunable_fields(cls):
        m = f.metadata["param"]
        if m["name"] in values:
            kw[f.name] = _from_param(m, f.type, float(values[m["name"]]))
    kw.update(fixed)
    return cls(**kw)


def config_values(config: Any) -> dict[str, float]:
    """Parameter name -> value of a config's tunable fields (what the config actually uses, in parameter units)."""
    return {f.metadata["param"]["name"]: _to_param(f.metadata["param"], getattr(config, f.name))
            for f in _tunable_fields(type(config))}


def check_tunables(config: Any, error: type[Exception] = ValueError) -> None:
    """Raise ``error`` naming the parameter when a tunable field is not finite, not integral (int) or out of range."""
    for f in _tunable_fields(type(config)):
        m = f.metadata["param"]
        v = getattr(config, f.name)
        what = f"{m['name']} ({type(config).__name__}.{f.name})"
        if m["choices"] is not None:
            if v not in m["choices"]:
                raise error(f"{what} must be one of {m['choices']}, got {v!r}")
            continue
        if m["kind"] == "int" and m["unit"] == "bool":
            if not isinstance(v, (bool, int)) or int(v) not in (0, 1):
                raise error(f"{what} must be 0 or 1, got {v!r}")
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise error(f"{what} must be a finite number, got {v!r}")
        if m["kind"] == "int" and v != int(v):
            raise error(f"{what} must be an integer, got {v!r}")
        pv = v * m["scale"]
        if not m["min"] <= pv <= m["max"]:
            raise error(f"{what} = {v!r} outside [{m['min']}, {m['max']}] {m['unit']}: {m['description']}")


# ---------------------------------------------------------------------------- definitions
def _fmt(d: ParamDef, v: float) -> str:
    return str(int(v)) if d.is_int else f"{v:g}"


def markdown_table(defs: Sequence[ParamDef] | None = None, checks: Sequence[CrossCheck] | None = None) -> str:
    """The parameter reference as Markdown: one table per group, in definition order (default: every
    parameter of the flight software, ``autopilot.tunables.all_param_defs``)."""
    if defs is None or checks is None:
        from autopilot import tunables

        defs = tunables.all_param_defs() if defs is None else defs
        checks = tunables.all_checks() if checks is None else checks
    lines = [
        "# Autopilot parameters",
        "",
        "Generated by `python -m autopilot.params --markdown` from the declarations (`autopilot/tunables.py` "
        "lists where each group is declared); do not edit by hand.",
        "",
        "Every parameter is sent over MAVLink as MAV_PARAM_TYPE_REAL32 (int parameters carry an exact float",
        "value and must be set to an integral value); values are held as that float32. Ranges are inclusive.",
        "A refused PARAM_SET is answered with the old value and a STATUSTEXT saying why (see docs/gcs.md).",
        "",
    ]
    groups: list[str] = []
    for d in defs:
        if d.group not in groups:
            groups.append(d.group)
    for g in groups:
        lines += [f"## {g}", "", "| Name | Type | Default | Min | Max | Unit | Description |"]
        lines += ["|---|---|---|---|---|---|---|"]
        for d in defs:
            if d.group != g:
                continue
            desc = d.description.replace("|", "\\|")
            lines.append(
                f"| `{d.name}` | {d.kind} | {_fmt(d, d.default)} | {_fmt(d, d.min)} | {_fmt(d, d.max)} | "
                f"{d.unit} | {desc} |"
            )
        lines.append("")
    lines += ["Cross-parameter checks: " + "; ".join((c.__doc__ or c.__name__).strip().splitlines()[0] for c in checks),
              ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m autopilot.params --markdown`` prints docs/parameters.md."""
    parser = argparse.ArgumentParser(prog="python -m autopilot.params", description=__doc__.splitlines()[0])
    parser.add_argument("--markdown", action="store_true", help="print the parameter reference as Markdown")
    args = parser.parse_args(argv)
    if not args.markdown:
        from autopilot import tunables

        for d in tunables.all_param_defs():
            print(f"{d.name:16s} {_fmt(d, d.default):>12s} {d.unit}")
        return 0
    sys.stdout.write(markdown_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
