"""Typed, validated autopilot parameters, exposed over the MAVLink parameter protocol.

What this module is
-------------------
- ``ParamDef``: one parameter's definition (PX4-style name of at most 16 characters, kind "float" or
  "int", default, inclusive min/max, unit, one-line description, group). Validated on construction.
- ``ParamStore(defs, checks)``: the live values. ``set`` refuses NaN/inf, out-of-range values,
  non-integral values for int parameters, unknown names and anything a cross-parameter check rejects;
  a refusal keeps the old value and says why (``SetResult.reason``). Subscribers are called with
  ``(name, new_value)`` after every accepted set.
- ``DEFAULT_PARAMS``: the paper's Table 4 defaults (MPC weights and horizons, the reference
  compensation of eq. (15)), the failure-injection gate, telemetry rates, home position and the
  takeoff/landing tunables. ``DEFAULT_CHECKS``: cross-parameter rules (MPC_NC <= MPC_N).

Values are held as the float32 the MAVLink wire carries (PARAM_VALUE.param_value is a float32), so a
value read over MAVLink and written back is exactly a no-op and the controller uses exactly what a
ground station shows. Int parameters are limited to |value| <= 2**24 so that every one of them is an
exact float32. Ranges are checked in float64 first, then again on the float32-rounded value against
float32-rounded bounds (rounding is monotonic, so a value equal to a bound stays accepted).

Adding parameters (for example the fault detector's FD_*): append ``ParamDef`` entries to
``DEFAULT_PARAMS`` (or pass ``DEFAULT_PARAMS + MORE`` to ``ParamStore``); names must be unique, the
wire index is the position in the tuple, and ``python -m autopilot.params --markdown`` regenerates
docs/parameters.md.

Indices of the paper's Table 3 state vector (x1..x18) are used in the descriptions: x1 lateral
speed Vx, x2 longitudinal speed Vy, x3 vertical speed Vz, x4 pitch rate, x5 roll rate, x6 minus yaw
rate, x7..x9 Euler angles, x10..x12 positions, x13..x18 rotor speeds; u1..u6 propeller accelerations
(rad/s^2).
"""

from __future__ import annotations

import argparse
import math
import re
import struct
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

__all__ = [
    "ParamDef",
    "SetResult",
    "ParamStore",
    "CrossCheck",
    "DEFAULT_PARAMS",
    "DEFAULT_CHECKS",
    "check_control_horizon",
    "to_float32",
    "default_store",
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


# ---------------------------------------------------------------------------- definitions
def _f(name: str, default: float, lo: float, hi: float, unit: str, description: str, group: str) -> ParamDef:
    return ParamDef(name, "float", default, lo, hi, unit, description, group)


def _i(name: str, default: int, lo: int, hi: int, unit: str, description: str, group: str) -> ParamDef:
    return ParamDef(name, "int", default, lo, hi, unit, description, group)


_Q_MAX = 1e12
_RATE_MAX_HZ = 1000.0  # the autopilot loop runs at 1 kHz; a faster stream is not possible

DEFAULT_PARAMS: tuple[ParamDef, ...] = (
    # --- MPC: Table 4 (horizons, weights), eqs. (5)-(9)
    _i("MPC_N", 20, 1, 100, "steps", "Prediction horizon N of the condensed QP, steps of 1 ms (Table 4: 20)", "MPC"),
    _i("MPC_NC", 4, 1, 100, "steps",
       "Control horizon: moves applied before re-solving, must be <= MPC_N (Table 4: 4)", "MPC"),
    _i("MPC_MODE", 0, 0, 1, "enum",
       "0 adaptive LPV-MPC (model scheduled by rho, eq. 2-4), 1 conventional MPC with the model fixed at rho = 1 "
       "(u0 still scheduled, Fig. 9)", "MPC"),
    _f("MPC_Q_VX", 1.0, 0.0, _Q_MAX, "1/(m/s)^2", "Q[1,1]: weight on x1 lateral speed Vx (Table 4: 1)", "MPC"),
    _f("MPC_Q_VY", 1.0, 0.0, _Q_MAX, "1/(m/s)^2", "Q[2,2]: weight on x2 longitudinal speed Vy (Table 4: 1)", "MPC"),
    _f("MPC_Q_VZ", 1e6, 0.0, _Q_MAX, "1/(m/s)^2", "Q[3,3]: weight on x3 vertical speed Vz (Table 4: 1000^2)", "MPC"),
    _f("MPC_Q_PITCHRT", 4e8, 0.0, _Q_MAX, "1/(rad/s)^2", "Q[4,4]: weight on x4 pitch rate (Table 4: 20000^2)", "MPC"),
    _f("MPC_Q_ROLLRT", 4e8, 0.0, _Q_MAX, "1/(rad/s)^2", "Q[5,5]: weight on x5 roll rate (Table 4: 20000^2)", "MPC"),
    _f("MPC_Q_YAWRT", 1e6, 0.0, _Q_MAX, "1/(rad/s)^2",
       "Q[6,6]: weight on x6 minus yaw rate (Table 4: 1000^2)", "MPC"),
    _f("MPC_Q_ATT", 0.0, 0.0, _Q_MAX, "1/rad^2", "Q[7..9]: weight on x7..x9 Euler angles (Table 4: 0)", "MPC"),
    _f("MPC_Q_POS", 0.0, 0.0, _Q_MAX, "1/m^2", "Q[10..12]: weight on x10..x12 positions (Table 4: 0)", "MPC"),
    _f("MPC_Q_ROTOR", 0.0, 0.0, _Q_MAX, "1/(rad/s)^2",
       "Q[13..18]: weight on x13..x18 rotor speeds (Table 4: 0)", "MPC"),
    _f("MPC_R", 0.01, 1e-6, 1e6, "1/(rad/s^2)^2",
       "R = MPC_R * I6 on the propeller accelerations u1..u6, must be > 0 (Table 4: 0.1^2)", "MPC"),
    _i("MPC_SOLVER", 1, 0, 1, "enum",
       "QP solver: 0 PIQP for every solve, 1 KKT-checked active-set fast path with PIQP fallback", "MPC"),
    _f("MPC_RHO_TOL", 1e-3, 0.0, 3.0, "",
       "Re-condense the QP only when the model's rho moved more than this since the last build (0 = every solve)",
       "MPC"),
    # --- Reference compensation, eq. (15) and Table 4
    _f("RC_A16", -0.3, -100.0, 100.0, "1/s", "Eq. (15) a16: dx3_ref (vertical speed) from dx12 (vertical position)",
       "RC"),
    _f("RC_A22", 0.1, -100.0, 100.0, "rad/m", "Eq. (15) a22: dx4_ref (pitch rate) from dx2 (longitudinal speed)",
       "RC"),
    _f("RC_A24", -1.5, -100.0, 100.0, "1/s", "Eq. (15) a24: dx4_ref (pitch rate) from dx8 (pitch angle)", "RC"),
    _f("RC_A31", -0.1, -100.0, 100.0, "rad/m", "Eq. (15) a31: dx5_ref (roll rate) from dx1 (lateral speed)", "RC"),
    _f("RC_A33", -1.5, -100.0, 100.0, "1/s", "Eq. (15) a33: dx5_ref (roll rate) from dx7 (roll angle)", "RC"),
    _f("RC_A45", -1.0, -100.0, 100.0, "1/s", "Eq. (15) a45: dx6_ref (minus yaw rate) from dx9 (minus yaw angle)",
       "RC"),
    _f("RC_TAU", 0.2, 0.001, 10.0, "s", "Time constant of the reference filter H(s) = 1/(tau s + 1) (Table 4: 0.2)",
       "RC"),
    _f("RC_DX_MAX", 5.0, 0.0, 100.0, "m/s", "Saturation of dx1, dx2 entering eq. (15) (Table 4: [-5, 5])", "RC"),
    _f("RC_ANG_MAX", 0.5, 0.0, 1.5, "rad", "Saturation of dx7, dx8 entering eq. (15) (Table 4: [-0.5, 0.5])", "RC"),
    _f("RC_RATE_MAX", 0.03, 0.0, 1.0, "rad/s",
       "Saturation of the x4..x6 references from eq. (15) (Table 4: [-0.03, 0.03])", "RC"),
    # --- System
    _i("SYS_FAILURE_EN", 0, 0, 1, "bool",
       "Failure-injection gate as in PX4: MAV_CMD_INJECT_FAILURE is DENIED while 0", "SYS"),
    _f("SYS_FAIL_PWR", 0.33, 0.0, 1.0, "",
       "Remaining power fraction for an INJECT_FAILURE of type WRONG that carries no param4 (e.g. MAVSDK)", "SYS"),
    # --- Takeoff / landing
    _f("MIS_TAKEOFF_ALT", 10.0, 0.5, 300.0, "m",
       "Takeoff altitude above home when MAV_CMD_NAV_TAKEOFF gives none (PX4 name; MAVSDK reads it)", "TKO"),
    _f("TKO_SPEED_M_S", 1.0, 0.1, 5.0, "m/s", "Climb speed during takeoff", "TKO"),
    _f("LND_SPEED_M_S", 0.5, 0.1, 3.0, "m/s", "Descent speed during landing", "TKO"),
    _f("LND_DISARM_S", 2.0, 0.0, 60.0, "s", "Disarm this long after touchdown is detected (0 disables auto-disarm)",
       "TKO"),
    # --- Home position (PX4 SITL's default home)
    _f("HOME_LAT_DEG", 47.397742, -90.0, 90.0, "deg", "Home latitude (WGS84) for GLOBAL_POSITION_INT/HOME_POSITION",
       "HOME"),
    _f("HOME_LON_DEG", 8.545594, -180.0, 180.0, "deg",
       "Home longitude (WGS84) for GLOBAL_POSITION_INT/HOME_POSITION", "HOME"),
    _f("HOME_ALT_M", 488.0, -500.0, 9000.0, "m", "Home altitude above mean sea level", "HOME"),
    # --- Telemetry rates on each GCS link (0 disables; SET_MESSAGE_INTERVAL overrides per link)
    _f("GCS_RATE_STATUS", 2.0, 0.0, _RATE_MAX_HZ, "Hz", "SYS_STATUS and EXTENDED_SYS_STATE rate", "GCS"),
    _f("GCS_RATE_ATT", 50.0, 0.0, _RATE_MAX_HZ, "Hz", "ATTITUDE and ATTITUDE_QUATERNION rate", "GCS"),
    _f("GCS_RATE_POS", 50.0, 0.0, _RATE_MAX_HZ, "Hz", "LOCAL_POSITION_NED and GLOBAL_POSITION_INT rate", "GCS"),
    _f("GCS_RATE_HUD", 4.0, 0.0, _RATE_MAX_HZ, "Hz", "VFR_HUD rate", "GCS"),
    _f("GCS_RATE_ESC", 50.0, 0.0, _RATE_MAX_HZ, "Hz",
       "Per-motor telemetry rate: ESC_TELEMETRY_1_TO_4/5_TO_8 and NAMED_VALUE_FLOAT/INT motor values", "GCS"),
    _f("GCS_RATE_HOME", 0.5, 0.0, _RATE_MAX_HZ, "Hz", "HOME_POSITION rate", "GCS"),
)


def default_store(extra: Iterable[ParamDef] = (), checks: Sequence[CrossCheck] = DEFAULT_CHECKS) -> ParamStore:
    """A ``ParamStore`` with ``DEFAULT_PARAMS`` followed by ``extra`` (e.g. the detector's FD_*)."""
    return ParamStore(DEFAULT_PARAMS + tuple(extra), checks)


# ---------------------------------------------------------------------------- docs
def _fmt(d: ParamDef, v: float) -> str:
    return str(int(v)) if d.is_int else f"{v:g}"


def markdown_table(defs: Sequence[ParamDef] = DEFAULT_PARAMS) -> str:
    """The parameter reference as Markdown: one table per group, in definition order."""
    lines = [
        "# Autopilot parameters",
        "",
        "Generated by `python -m autopilot.params --markdown` from `autopilot/params.py`; do not edit by hand.",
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
    lines += ["Cross-parameter checks: " + "; ".join((c.__doc__ or c.__name__).strip() for c in DEFAULT_CHECKS), ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m autopilot.params --markdown`` prints docs/parameters.md."""
    parser = argparse.ArgumentParser(prog="python -m autopilot.params", description=__doc__.splitlines()[0])
    parser.add_argument("--markdown", action="store_true", help="print the parameter reference as Markdown")
    args = parser.parse_args(argv)
    if not args.markdown:
        for d in DEFAULT_PARAMS:
            print(f"{d.name:16s} {_fmt(d, d.default):>12s} {d.unit}")
        return 0
    sys.stdout.write(markdown_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
