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

from autopilot.params import check_tunables, tunable
from evtol.frames import N_DESIGN_STATES


@dataclass(frozen=True)
class ReferenceConfig:
    """Gains and limits of eq. (15), each a MAVLink parameter (RC_*) declared here once; defaults are Table 4."""

    a16: float = tunable(-0.3, "RC_A16", "1/s", -100.0, 100.0,
                         "Eq. (15) a16: dx3_ref (vertical speed) from dx12 (vertical position)")
    a22: float = tunable(0.1, "RC_A22", "rad/m", -100.0, 100.0,
                         "Eq. (15) a22: dx4_ref (pitch rate) from dx2 (longitudinal speed)")
    a24: float = tunable(-1.5, "RC_A24", "1/s", -100.0, 100.0,
                         "Eq. (15) a24: dx4_ref (pitch rate) from dx8 (pitch angle)")
    a31: float = tunable(-0.1, "RC_A31", "rad/m", -100.0, 100.0,
                         "Eq. (15) a31: dx5_ref (roll rate) from dx1 (lateral speed)")
    a33: float = tunable(-1.5, "RC_A33", "1/s", -100.0, 100.0,
                         "Eq. (15) a33: dx5_ref (roll rate) from dx7 (roll angle)")
    a45: float = tunable(-1.0, "RC_A45", "1/s", -100.0, 100.0,
                         "Eq. (15) a45: dx6_ref (minus yaw rate) from dx9 (minus yaw angle)")
    tau_s: float = tunable(0.2, "RC_TAU", "s", 0.001, 10.0,
                           "Time constant of the reference filter H(s) = 1/(tau s + 1) (Table 4: 0.2)")
    dx_speed_max_m_s: float = tunable(5.0, "RC_DX_MAX", "m/s", 0.0, 100.0,
                                      "Saturation of dx1, dx2 entering eq. (15) (Table 4: [-5, 5])")
    dx_angle_max_rad: float = tunable(0.5, "RC_ANG_MAX", "rad", 0.0, 1.5,
                                      "Saturation of dx7, dx8 entering eq. (15) (Table 4: [-0.5, 0.5])")
    rate_ref_max_rad_s: float = tunable(0.03, "RC_RATE_MAX", "rad/s", 0.0, 1.0,
                                        "Saturation of the x4..x6 references from eq. (15) (Table 4: [-0.03, 0.03])")
    #: Saturation of the vertical-speed reference (not in Table 4, not a parameter: unlimited).
    vz_ref_max_m_s: float = math.inf

    def __post_init__(self) -> None:
        check_tunables(self)
        if math.isnan(self.vz_ref_max_m_s) or self.vz_ref_max_m_s <= 0:
            raise ValueError(f"ReferenceConfig.vz_ref_max_m_s must be > 0, got {self.vz_ref_max_m_s!r}")


class ReferenceCompensator:
    """Eq. (15) with saturations and the first-order reference filter. State: the filtered reference."""

    def __init__(self, config: ReferenceConfig, dt_s: float) -> None:
        self.config = config
        self.dt_s = dt_s
        #: Discrete pole of the filter, exp(-dt / tau) (exact zero-order hold).
        self.alpha = math.exp(-dt_s / config.tau_s)
        #: The filtered references (4,) for x3..x6: the filter's state (the controller's kernel advances it).
        self.state = np.zeros(4)

    def reset(self) -> None:
        self.state[:] = 0.0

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
        self.state[:] = self.alpha * self.state + (1.0 - self.alpha) * self.raw(dx)
        out = np.zeros(N_DESIGN_STATES)
        out[2:6] = self.state
        return out
