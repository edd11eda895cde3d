"""Motor/ESC power availability and failures (paper eq. 13-14, Fig. 3).

A healthy motor may draw up to ``peak_power_ratio`` x P_h. A failure drops one motor's available
power to r x P_h at time ``at_s``, instantly (``ramp_s`` = 0) or linearly over ``ramp_s`` seconds.
The limit itself, u in [0, min(P_avail / (I_p n), u_cap)], is ``evtol.dynamics.esc_apply``, applied
inside every integrator stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evtol.airframe import Airframe
from evtol.messages import N_ROTORS


class FailureError(ValueError):
    """An invalid failure specification."""


@dataclass(frozen=True)
class MotorFailure:
    """Motor ``motor`` (1..6) keeps fraction ``power`` (0..1) of hover power from ``at_s`` on.

    ``ramp_s`` > 0 ramps the available power linearly from the healthy peak to r P_h.
    """

    motor: int
    power: float
    at_s: float = 0.0
    ramp_s: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.motor, int) or not 1 <= self.motor <= N_ROTORS:
            raise FailureError(f"motor must be 1..{N_ROTORS}, got {self.motor!r}")
        if not math.isfinite(self.power) or not 0.0 <= self.power <= 1.0:
            raise FailureError(f"power must be in [0, 1], got {self.power!r}")
        if not math.isfinite(self.at_s) or self.at_s < 0.0:
            raise FailureError(f"at must be >= 0 s, got {self.at_s!r}")
        if not math.isfinite(self.ramp_s) or self.ramp_s < 0.0:
            raise FailureError(f"ramp must be >= 0 s, got {self.ramp_s!r}")

    @classmethod
    def parse(cls, text: str) -> MotorFailure:
        """From 'motor=1,power=0.33,at=0.0[,ramp=0.5]' (the plant's --fail syntax)."""
        fields: dict[str, str] = {}
        for part in text.split(","):
            if "=" not in part:
                raise FailureError(f"bad failure spec {text!r}: expected key=value pairs")
            k, v = part.split("=", 1)
            fields[k.strip()] = v.strip()
        unknown = set(fields) - {"motor", "power", "at", "ramp"}
        if unknown or "motor" not in fields or "power" not in fields:
            raise FailureError(f"bad failure spec {text!r}: keys are motor, power, at, ramp")
        try:
            return cls(
                motor=int(fields["motor"]),
                power=float(fields["power"]),
                at_s=float(fields.get("at", 0.0)),
                ramp_s=float(fields.get("ramp", 0.0)),
            )
        except ValueError as exc:
            raise FailureError(f"bad failure spec {text!r}: {exc}") from None


def healthy_power_W(af: Airframe) -> np.ndarray:
    """Available power of six healthy motors, W, shape (6,)."""
    return np.full(N_ROTORS, af.peak_power_ratio * af.hover_power_W)


def available_power_W(af: Airframe, failures: tuple[MotorFailure, ...], t_s: float) -> np.ndarray:
    """Available power per motor at time t_s, W, shape (6,). Later failures of a motor win."""
    out = healthy_power_W(af)
    peak = af.peak_power_ratio * af.hover_power_W
    for f in failures:
        if t_s < f.at_s:
            continue
        target = f.power * af.hover_power_W
        if f.ramp_s > 0.0 and t_s < f.at_s + f.ramp_s:
            w = (t_s - f.at_s) / f.ramp_s
            out[f.motor - 1] = peak + w * (target - peak)
        else:
            out[f.motor - 1] = target
    return out
