"""Dynamic reference compensation, eq. (15) and Table 4.

Inputs:  the state deviation dx = x - x0(rho), shape (18,), Table 3 order.
Outputs: the reference dx_ref, shape (18,): entries x3..x6 (vertical speed, pitch, roll and
         yaw-rate references) from eq. (15), all others zero.

    dx3_ref = a16 dx12                 (vertical speed from altitude error)
    dx4_ref = a22 dx2 + a24 dx8        (pitch rate from longitudinal speed and pitch angle)
    dx5_ref = a31 dx1 + a33 dx7        (roll rate from lateral speed and roll angle)
    dx6_ref = a45 dx9                  (minus-yaw rate from minus-yaw angle)

Saturations (Table 4): dx1, dx2 in [-5, 5] m/s and dx7, dx8 in [-0.5, 0.5] rad before the gains;
the x4..x6 references in [-0.03, 0.03] rad/s. The references then pass a first-order low-pass
H(s) = 1 / (tau s + 1), tau = 0.2 s, discretized exactly (zero-order hold) at the control step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evtol.frames import N_DESIGN_STATES


@dataclass(frozen=True)
class ReferenceConfig:
    """Gains and limits of eq. (15) (Table 4 defaults). Units: a16 1/s, a22 rad/m, a24, a31 rad/m ..."""

    a16: float = -0.3
    a22: float = 0.1
    a24: float = -1.5
    a31: float = -0.1
    a33: float = -1.5
    a45: float = -1.0
    tau_s: float = 0.2
    dx_speed_max_m_s: float = 5.0
    dx_angle_max_rad: float = 0.5
    rate_ref_max_rad_s: float = 0.03
    vz_ref_max_m_s: float = math.inf

    def __post_init__(self) -> None:
        for name in ("a16", "a22", "a24", "a31", "a33", "a45"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"ReferenceConfig.{name} must be finite, got {v!r}")
        for name in ("tau_s", "dx_speed_max_m_s", "dx_angle_max_rad", "rate_ref_max_rad_s", "vz_ref_max_m_s"):
            v = getattr(self, name)
            if math.isnan(v) or v <= 0:
                raise ValueError(f"ReferenceConfig.{name} must be > 0, got {v!r}")


class ReferenceCompensator:
    """Eq. (15) with saturations and the first-order reference filter. State: the filtered reference."""

    def __init__(self, config: ReferenceConfig, dt_s: float) -> None:
        self.config = config
        self.dt_s = dt_s
        self._alpha = math.exp(-dt_s / config.tau_s)
        self._filtered = np.zeros(4)

    def reset(self) -> None:
        self._filtered[:] = 0.0

    def raw(self, dx: np.ndarray) -> np.ndarray:
        """Unfiltered, saturated references (4,) for x3..x6."""
        c = self.config
        v1 = min(max(dx[0], -c.dx_speed_max_m_s), c.dx_speed_max_m_s)
        v2 = min(max(dx[1], -c.dx_speed_max_m_s), c.dx_speed_max_m_s)
        a7 = min(max(dx[6], -c.dx_angle_max_rad), c.dx_angle_max_rad)
        a8 = min(max(dx[7], -c.dx_angle_max_rad), c.dx_angle_max_rad)
        r = np.array([c.a16 * dx[11], c.a22 * v2 + c.a24 * a8, c.a31 * v1 + c.a33 * a7, c.a45 * dx[8]])
        r[0] = min(max(r[0], -c.vz_ref_max_m_s), c.vz_ref_max_m_s)
        r[1:] = np.clip(r[1:], -c.rate_ref_max_rad_s, c.rate_ref_max_rad_s)
        return r

    def step(self, dx: np.ndarray) -> np.ndarray:
        """Advance the filter one step with deviation dx (18,); returns dx_ref (18,)."""
        self._filtered = self._alpha * self._filtered + (1.0 - self._alpha) * self.raw(dx)
        out = np.zeros(N_DESIGN_STATES)
        out[2:6] = self._filtered
        return out
