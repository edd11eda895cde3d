"""Failure status and the rho scheduler of eq. (3); time-varying input limits of eq. (14).

Inputs:  a ``FailureStatus`` (which motor lost power and how much is left: from the scenario while
         the failure is assumed known, from the fault detector otherwise) and the measured rotor
         speeds n (6,) rad/s.
Outputs: rho in [1, rho(r)] (eq. 3, clamped to the failure's own equilibrium, with a flag) and
         the input bounds u in [0, u_max] (6,) rad/s^2 for every rotor, healthy and failed (eq. 13-14).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evtol.airframe import Airframe
from evtol.dynamics import input_limit, pack_params
from evtol.lpv import rho_from_speed
from evtol.messages import N_ROTORS, FailureStatus


@dataclass(frozen=True)
class Schedule:
    """rho and input limits for one control step. u_max has shape (6,), rad/s^2."""

    rho: float
    rho_clamped: bool
    u_max: np.ndarray


class RhoScheduler:
    """rho (eq. 3) from the failed rotor's measured speed, and u_max (eq. 14) for all rotors.

    Uses the autopilot's own airframe copy (never the plant's): hover speed n_h, hover power P_h,
    the healthy peak power and the torque cap.
    """

    def __init__(self, airframe: Airframe) -> None:
        self._af = airframe
        self._p = pack_params(airframe)
        self._n_h = airframe.hover_speed_rad_s
        self._p_peak_W = airframe.peak_power_ratio * airframe.hover_power_W
        self._avail_for: tuple[FailureStatus, np.ndarray] | None = None  # last status and its powers

    def available_power_W(self, status: FailureStatus) -> np.ndarray:
        """Believed available power per motor, W, shape (6,) (a fresh array)."""
        return self._available(status).copy()

    def _available(self, status: FailureStatus) -> np.ndarray:
        cached = self._avail_for
        if cached is not None and cached[0] == status:
            return cached[1]
        p = np.full(N_ROTORS, self._p_peak_W)
        if status.motor is not None:
            p[status.motor - 1] = status.power_fraction * self._af.hover_power_W
        self._avail_for = (status, p)
        return p

    def schedule(self, status: FailureStatus, rotor_speed_rad_s: np.ndarray) -> Schedule:
        """rho and u_max for the measured rotor speeds (6,) under ``status``."""
        n = np.asarray(rotor_speed_rad_s, dtype=float)
        if status.motor is None:
            rho, clamped = 1.0, False
        else:
            rho, clamped = rho_from_speed(float(n[status.motor - 1]), self._n_h)
            # The failed motor's own equilibrium bounds the schedule: a rotor slower than
            # n_h r^(1/3) is the controller's choice, not the failure. Without this cap the schedule
            # rides down the continuum of trims (x0 and u0 follow the slowing rotor, which slows it
            # further) toward rho = 4; see docs/model.md, "Scheduling".
            rho_eq = 1.0 + 3.0 * (1.0 - status.power_fraction)
            if rho > rho_eq:
                rho, clamped = rho_eq, True
        u_max = input_limit(np.maximum(n, 0.0), self._available(status), self._p)
        return Schedule(rho=rho, rho_clamped=clamped, u_max=u_max)
