"""The motor-bus frames as typed values: ``EscCommand``, ``EscStatus``, ``EscElectrical``.

Motor numbering is the paper's: 1 front-right, 2 front-left, 3 mid-right, 4 mid-left, 5 rear-right,
6 rear-left. All units are SI.

======================  ===========  ========  ======  ==========================================
frame                   id           bytes     period  direction
======================  ===========  ========  ======  ==========================================
``EscCommand``          0x100 + i    8 (FD)    1 ms    autopilot -> ESC i: u_i (rad/s^2), step, armed
``EscStatus``           0x200 + i    12 (FD)   1 ms    ESC i -> autopilot: n_i (rad/s), P_i (W), flags, step
``EscElectrical``       0x210 + i    12 (FD)   100 ms  ESC i -> autopilot: V, A, degC, step
======================  ===========  ========  ======  ==========================================

u_i is the paper's input (eq. 11-12: ndot = -K n^2 + u, u = motor torque / spin inertia). Every
frame carries the simulation step k; on the wire it is k modulo 2**32 (``STEP_MODULUS``).

Construction validates every field (ValueError): esc in 1..6, finite values, step >= 0, flags of
``EscFlags`` bits only (``evtol.messages``). The wire ranges are the DBC's (``evtol.wire.motor_bus.codec``).
"""

from __future__ import annotations

import math
import numbers
import operator
from dataclasses import dataclass
from typing import Any, Final

from evtol.messages import ESC_FLAGS_ALL as _ALL_FLAGS
from evtol.messages import N_ROTORS as N_ESC

STEP_MODULUS: Final = 2**32


def _check_esc(esc: Any) -> int:
    if type(esc) is int and 1 <= esc <= N_ESC:  # fast path
        return esc
    if isinstance(esc, bool):
        raise ValueError(f"esc must be an int in 1..{N_ESC}, got {esc!r}")
    try:
        i = operator.index(esc)
    except TypeError:
        raise ValueError(f"esc must be an int in 1..{N_ESC}, got {esc!r}") from None
    if not 1 <= i <= N_ESC:
        raise ValueError(f"esc must be in 1..{N_ESC}, got {i}")
    return i


def _check_step(step: Any) -> int:
    if type(step) is int and step >= 0:  # fast path
        return step
    if isinstance(step, bool):
        raise ValueError(f"step must be a non-negative int, got {step!r}")
    try:
        k = operator.index(step)
    except TypeError:
        raise ValueError(f"step must be a non-negative int, got {step!r}") from None
    if k < 0:
        raise ValueError(f"step must be >= 0, got {k}")
    return k


def _check_finite(name: str, value: Any) -> float:
    if type(value) is float and math.isfinite(value):  # fast path
        return value
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a finite real number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return x


def _finite_float(x: Any) -> bool:
    """True if ``x`` is already an exact, finite Python float (the fast path of validation)."""
    return type(x) is float and x - x == 0.0


@dataclass(frozen=True, slots=True)
class EscCommand:
    """Autopilot -> ESC ``esc``: propeller acceleration command for simulation step ``step``.

    esc: 1..6 (paper numbering). u_rad_s2: u_i = motor torque / spin inertia, rad/s^2 (eq. 11-12),
    finite; the wire range is the DBC's (see ``MotorBusCodec.signal_range``). step: k >= 0, sent
    modulo 2**32. armed: False makes the ESC apply zero torque.
    """

    esc: int
    u_rad_s2: float
    step: int
    armed: bool = True

    def __post_init__(self) -> None:
        if not (type(self.esc) is int and 1 <= self.esc <= N_ESC):
            object.__setattr__(self, "esc", _check_esc(self.esc))
        if not _finite_float(self.u_rad_s2):
            object.__setattr__(self, "u_rad_s2", _check_finite("u_rad_s2", self.u_rad_s2))
        if not (type(self.step) is int and self.step >= 0):
            object.__setattr__(self, "step", _check_step(self.step))
        if type(self.armed) is not bool:
            raise ValueError(f"armed must be a bool, got {self.armed!r}")


@dataclass(frozen=True, slots=True)
class EscStatus:
    """ESC ``esc`` -> autopilot, every step: rotor speed n_i (rad/s), shaft power (W), flags, step.

    flags: an int of ``EscFlags`` bits (0..15). step: the step k the values were sampled at.
    """

    esc: int
    rotor_speed_rad_s: float
    power_W: float
    flags: int
    step: int

    def __post_init__(self) -> None:
        if not (type(self.esc) is int and 1 <= self.esc <= N_ESC):
            object.__setattr__(self, "esc", _check_esc(self.esc))
        if not _finite_float(self.rotor_speed_rad_s):
            object.__setattr__(self, "rotor_speed_rad_s", _check_finite("rotor_speed_rad_s", self.rotor_speed_rad_s))
        if not _finite_float(self.power_W):
            object.__setattr__(self, "power_W", _check_finite("power_W", self.power_W))
        flags = self.flags
        if not (type(flags) is int and 0 <= flags <= _ALL_FLAGS):
            if isinstance(flags, bool):
                raise ValueError(f"flags must be an int of EscFlags bits, got {flags!r}")
            try:
                flags = int(operator.index(flags))
            except TypeError:
                raise ValueError(f"flags must be an int of EscFlags bits, got {self.flags!r}") from None
            if flags & ~_ALL_FLAGS or flags < 0:
                raise ValueError(f"flags must use bits 0..3 only (EscFlags), got {flags:#x}")
            object.__setattr__(self, "flags", flags)
        if not (type(self.step) is int and self.step >= 0):
            object.__setattr__(self, "step", _check_step(self.step))


@dataclass(frozen=True, slots=True)
class EscElectrical:
    """ESC ``esc`` -> autopilot at 10 Hz: DC bus voltage (V), DC current (A), motor temperature (degC)."""

    esc: int
    voltage_V: float
    current_A: float
    temperature_C: float
    step: int

    def __post_init__(self) -> None:
        if not (type(self.esc) is int and 1 <= self.esc <= N_ESC):
            object.__setattr__(self, "esc", _check_esc(self.esc))
        if not _finite_float(self.voltage_V):
            object.__setattr__(self, "voltage_V", _check_finite("voltage_V", self.voltage_V))
        if not _finite_float(self.current_A):
            object.__setattr__(self, "current_A", _check_finite("current_A", self.current_A))
        if not _finite_float(self.temperature_C):
            object.__setattr__(self, "temperature_C", _check_finite("temperature_C", self.temperature_C))
        if not (type(self.step) is int and self.step >= 0):
            object.__setattr__(self, "step", _check_step(self.step))


EscFrame = EscCommand | EscStatus | EscElectrical
