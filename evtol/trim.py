"""Minimum-power hover trim at a motor-failure condition (paper Table 2).

Given a failed motor m (1..6) left with a fraction r of hover power, the failed rotor settles where
its spin equation (12) balances the power limit (14): K n_f^2 = r P_h / (I_p n_f), so
n_f = n_h r^(1/3). The other five rotor speeds and the roll and pitch angles are then chosen to
make every body acceleration vanish while the five healthy rotors draw the least total power
(sum n^3, eq. 10). Complete loss (r = 0) forces the central-symmetric partner to zero as well
(DESIGN.md section 4); the optimizer finds that by itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from evtol.airframe import Airframe
from evtol.dynamics import design_derivative, pack_params
from evtol.frames import N_DESIGN_STATES, X_PITCH, X_ROLL, X_ROTOR, X_VX, X_YAW_RATE
from evtol.messages import N_ROTORS


class TrimError(ValueError):
    """Bad trim arguments or no hover equilibrium exists."""


@dataclass(frozen=True)
class Trim:
    """A hover equilibrium.

    Attributes:
        motor: failed motor 1..6, or None for the healthy aircraft.
        power: remaining fraction r of hover power on the failed motor, in [0, 1].
        rho: scheduling parameter of eq. (3) at the failed rotor's speed (1 when healthy).
        x0: Table 3 design vector at equilibrium, shape (18,).
        u0: propeller-acceleration inputs at equilibrium, rad/s^2, shape (6,) (u0_i = K n_i^2).
        rotor_speeds_rad_s: shape (6,), motor order 1..6.
        motor_power_pct: shaft power of each motor in % of healthy hover power, shape (6,).
        residual: max |f(x0, u0)| over all 18 components (SI units).
    """

    motor: int | None
    power: float
    rho: float
    x0: np.ndarray
    u0: np.ndarray
    rotor_speeds_rad_s: np.ndarray
    motor_power_pct: np.ndarray
    residual: float


def failed_rotor_speed(af: Airframe, power: float) -> float:
    """n_f = n_h r^(1/3), rad/s: where eq. (12) meets the power limit eq. (14)."""
    return af.hover_speed_rad_s * power ** (1.0 / 3.0)


def rho_of_speed(n_rad_s: float, hover_speed_rad_s: float) -> float:
    """Eq. (3) without clamping: rho = 1 + 3 (1 - (n / n_h)^3)."""
    return 1.0 + 3.0 * (1.0 - (n_rad_s / hover_speed_rad_s) ** 3)


def _validate(motor: int | None, power: float) -> None:
    if motor is not None and (not isinstance(motor, int | np.integer) or not 1 <= motor <= N_ROTORS):
        raise TrimError(f"motor must be 1..{N_ROTORS} (or None for healthy), got {motor!r}")
    if not np.isfinite(power) or not 0.0 <= power <= 1.0:
        raise TrimError(f"power must be a fraction in [0, 1], got {power!r}")


def trim(af: Airframe, motor: int | None, power: float) -> Trim:
    """Minimum-power hover trim with motor ``motor`` (1..6) at fraction ``power`` of hover power.

    ``motor=None`` (or power = 1) is the healthy hover. Raises TrimError for bad arguments or when
    the healthy motors cannot hold hover within their peak power.
    """
    _validate(motor, power)
    p = pack_params(af)
    n_h = af.hover_speed_rad_s
    K = af.resistant_coefficient_1_rad
    failed = None if motor is None else motor - 1
    n_fail = n_h if failed is None else failed_rotor_speed(af, float(power))
    free = [i for i in range(N_ROTORS) if i != failed]

    def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = np.empty(N_ROTORS)
        if failed is not None:
            n[failed] = n_fail
        n[free] = z[: len(free)]
        x = np.zeros(N_DESIGN_STATES)
        x[X_ROLL] = z[len(free)]
        x[X_PITCH] = z[len(free) + 1]
        x[X_ROTOR] = n
        return x, K * n * n

    def accel(z: np.ndarray) -> np.ndarray:
        x, u = unpack(z)
        return design_derivative(x, u, p)[X_VX:X_YAW_RATE + 1]

    # Scale: accelerations in m/s^2 and rad/s^2 are O(10) per 1 rad/s of rotor speed.
    def power_cost(z: np.ndarray) -> float:
        return float(np.sum((z[: len(free)] / n_h) ** 3))

    total_sq = N_ROTORS * n_h**2 - (0.0 if failed is None else n_fail**2)
    z0 = np.concatenate([np.full(len(free), np.sqrt(total_sq / len(free))), [0.0, 0.0]])
    bounds = [(0.0, 3.0 * n_h)] * len(free) + [(-0.5, 0.5), (-0.5, 0.5)]
    res = minimize(
        power_cost,
        z0,
        method="SLSQP",
        bounds=bounds,
        constraints=[{"type": "eq", "fun": accel}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    z = res.x
    # Newton polish onto the equilibrium manifold (min-norm steps), then clip speeds at zero.
    for _ in range(20):
        r = accel(z)
        if np.max(np.abs(r)) < 1e-12:
            break
        Jz = _jac(accel, z)
        z = z - np.linalg.lstsq(Jz, r, rcond=1e-10)[0]
        z[: len(free)] = np.maximum(z[: len(free)], 0.0)
    x0, u0 = unpack(z)
    residual = float(np.max(np.abs(design_derivative(x0, u0, p))))
    if residual > 1e-8:
        raise TrimError(f"no hover equilibrium for motor {motor} at power {power} (residual {residual:.2e})")
    n = x0[X_ROTOR].copy()
    pct = 100.0 * (n / n_h) ** 3
    if np.any(pct[free] > 100.0 * af.peak_power_ratio + 1e-9):
        raise TrimError(
            f"motor {motor} at power {power}: hover needs {pct.max():.1f}% on a healthy motor, "
            f"above the {100 * af.peak_power_ratio:.0f}% peak"
        )
    rho = 1.0 if failed is None else rho_of_speed(n_fail, n_h)
    return Trim(motor, float(power), float(rho), x0, u0, n, pct, residual)


def _jac(fun, z: np.ndarray, h: float = 1e-6) -> np.ndarray:
    f0 = fun(z)
    Jz = np.empty((f0.size, z.size))
    for j in range(z.size):
        dz = np.zeros_like(z)
        dz[j] = h * max(1.0, abs(z[j]))
        Jz[:, j] = (fun(z + dz) - fun(z - dz)) / (2 * dz[j])
    return Jz
