"""The rho scheduler of eq. (3) and the time-varying input limits of eq. (13)-(14), from the failure status.

Inputs:  a ``FailureStatus`` (which motor lost power and how much is left: from the scenario while
         the failure is assumed known, from the fault detector otherwise) and the measured rotor
         speeds n (6,) rad/s (or the whole Table 3 state, whose x13..x18 they are).
Outputs: rho in [1, rho(r)] (eq. 3, capped at the failure's own equilibrium, with a flag) and the
         input bounds u in [0, u_max] (6,) rad/s^2 for every rotor, healthy and failed (eq. 13-14).

The flight core computes u_max once per step (``InputLimits.u_max``) and gives it to whichever
controller flies; the adaptive MPC's kernel evaluates the same eq. (3) (``evtol.lpv.rho_of_speed``).
Everything uses the autopilot's own airframe copy (never the plant's): hover speed n_h, hover power
P_h, the healthy peak power and the torque cap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, types

from evtol.airframe import Airframe
from evtol.dynamics import P_IP, P_UCAP, motor_input_limit, pack_params
from evtol.frames import X_N1, X_ROTOR
from evtol.lpv import rho_of_power_fraction, rho_of_speed
from evtol.messages import N_ROTORS, FailureStatus

_ANY_F64_VECTOR = types.Array(types.float64, 1, "A", readonly=True, aligned=False)


# An explicit signature (any float64 vector, read-only or strided included): compiled at import, and a call
# skips the dispatcher's type inference (about 2 us of a 1 ms step otherwise).
@njit(types.float64[::1](_ANY_F64_VECTOR, _ANY_F64_VECTOR, _ANY_F64_VECTOR), cache=True)
def measured_input_limit(x: np.ndarray, p_avail_W: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Eq. (14) at the measured rotor speeds x[12:18] of a Table 3 state x (18,): u_max (6,) rad/s^2.

    A non-finite speed counts as 0 (the torque-capped limit), a negative one as 0."""
    out = np.empty(6)
    ucap = p[P_UCAP]
    ip = p[P_IP]
    for i in range(6):
        n = x[X_N1 + i]
        n = n if math.isfinite(n) else 0.0
        n = n if n >= 0.0 else 0.0
        out[i] = motor_input_limit(n, p_avail_W[i], ucap, ip)
    return out


@njit(cache=True)
def scheduled_rho(n_failed_rad_s: float, hover_speed_rad_s: float, power_fraction: float) -> tuple[float, bool]:
    """Eq. (3) from the failed rotor's measured speed (non-finite counts as 0), capped at the failure's own
    equilibrium rho(r) = 1 + 3 (1 - r): a rotor slower than n_h r^(1/3) is the controller's choice, not
    the failure. Without this cap the schedule rides down the continuum of trims (x0 and u0 follow the
    slowing rotor, which slows it further) toward rho = 4; see docs/model.md, "Scheduling"."""
    n = n_failed_rad_s if math.isfinite(n_failed_rad_s) else 0.0
    rho, clamped = rho_of_speed(n, hover_speed_rad_s)
    rho_eq = rho_of_power_fraction(power_fraction)
    if rho > rho_eq:
        return rho_eq, True
    return rho, clamped


@dataclass(frozen=True)
class Schedule:
    """rho and input limits for one control step. u_max has shape (6,), rad/s^2."""

    rho: float
    rho_clamped: bool
    u_max: np.ndarray


class InputLimits:
    """Eq. (13)-(14) for a failure status, and eq. (3) capped (``rho``); see the module docstring."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        #: The packed parameter vector of the airframe (evtol.dynamics.pack_params), read-only.
        self.packed_params = pack_params(airframe)
        self.packed_params.flags.writeable = False
        self.hover_speed_rad_s = airframe.hover_speed_rad_s
        self._p_peak_W = airframe.peak_power_ratio * airframe.hover_power_W
        self._avail_for: tuple[FailureStatus, np.ndarray] | None = None  # last status and its powers

    def available_power_W(self, status: FailureStatus) -> np.ndarray:
        """Believed available power per motor, W, shape (6,): the healthy peak, r P_h for the failed one.

        Cached per status; the array is read-only (copy it to modify)."""
        cached = self._avail_for
        if cached is not None and (cached[0] is status or cached[0] == status):
            return cached[1]
        p = np.full(N_ROTORS, self._p_peak_W)
        if status.motor is not None:
            p[status.motor - 1] = status.power_fraction * self.airframe.hover_power_W
        p.flags.writeable = False
        self._avail_for = (status, p)
        return p

    def u_max(self, status: FailureStatus, x: np.ndarray) -> np.ndarray:
        """u_max (6,) rad/s^2 of eq. (14) at the measured state x (18,) (rotor speeds x13..x18) under ``status``."""
        return measured_input_limit(x, self.available_power_W(status), self.packed_params)

    def rho(self, status: FailureStatus, x: np.ndarray) -> tuple[float, bool]:
        """(rho, clamped): eq. (3) from the failed rotor's speed in x (18,), capped at the failure's equilibrium;
        (1, False) when healthy."""
        if status.motor is None:
            return 1.0, False
        rho, clamped = scheduled_rho(float(x[X_ROTOR][status.motor - 1]), self.hover_speed_rad_s,
                                     status.power_fraction)
        return float(rho), bool(clamped)

    def schedule(self, status: FailureStatus, x: np.ndarray) -> Schedule:
        """rho and u_max together (the numpy-free reference of what the controller's kernel computes)."""
        rho, clamped = self.rho(status, x)
        return Schedule(rho=rho, rho_clamped=clamped, u_max=self.u_max(status, x))
