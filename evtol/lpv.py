"""The LPV model family of the paper (eq. 2-5) for each failed motor.

For a failed motor m the family holds discrete models at rho = 1, 2, 3, 4. Grid point rho_i is
the trim at remaining power r_i = (4 - rho_i) / 3, i.e. 100%, 66.7%, 33.3% and 0%: with the failed
rotor at n_f = n_h r^(1/3), eq. (3) gives rho(n_f) = 1 + 3 (1 - r) exactly, so the model at rho = i
is the equilibrium whose failed-rotor speed maps to rho = i. (The paper labels these 100/66/33% and
its Table 2 uses 0.66 and 0.33, which sit at rho = 2.02 and 3.01; see docs/model.md.)

Between grid points A, B, x0 and u0 are interpolated affinely in rho (eq. 4):
A(rho) = A_i + (rho - i) (A_{i+1} - A_i). rho outside [1, 4] is clamped and reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from evtol.airframe import Airframe
from evtol.dynamics import pack_params
from evtol.linearize import discretize_zoh, jacobians
from evtol.messages import N_ROTORS, STEP_S
from evtol.trim import trim

RHO_MIN = 1.0
RHO_MAX = 4.0
RHO_GRID = (1.0, 2.0, 3.0, 4.0)


def power_of_rho(rho: float) -> float:
    """Remaining power fraction r whose equilibrium has scheduling parameter rho: r = (4 - rho) / 3."""
    return (4.0 - rho) / 3.0


@njit(cache=True)
def rho_of_speed(n_rad_s: float, hover_speed_rad_s: float) -> tuple[float, bool]:
    """Eq. (3), the one implementation: rho = 1 + 3 (1 - (n / n_h)^3) clamped to [1, 4] (non-finite -> 1).

    Returns (rho, clamped). Compiled, so that the controller's kernel calls it too; ``math.pow`` is the C
    library's pow, as CPython's ``**``."""
    rho = 1.0 + 3.0 * (1.0 - math.pow(n_rad_s / hover_speed_rad_s, 3.0))
    if not math.isfinite(rho):
        return RHO_MIN, True
    if rho < RHO_MIN:
        return RHO_MIN, True
    if rho > RHO_MAX:
        return RHO_MAX, True
    return rho, False


@njit(cache=True)
def rho_of_power_fraction(r: float) -> float:
    """Eq. (3) at a failed motor's own equilibrium n = n_h r^(1/3): rho = 1 + 3 (1 - r)."""
    return 1.0 + 3.0 * (1.0 - r)


def rho_from_speed(n_rad_s: float, hover_speed_rad_s: float) -> tuple[float, bool]:
    """Eq. (3) for Python callers (``rho_of_speed``): (rho as a Python float, clamped)."""
    rho, clamped = rho_of_speed(float(n_rad_s), float(hover_speed_rad_s))
    return float(rho), bool(clamped)


@dataclass(frozen=True)
class LPVPoint:
    """The LPV model evaluated at one rho (eq. 4-5). Shapes: A (18, 18), B (18, 6), x0 (18,), u0 (6,)."""

    rho: float
    clamped: bool
    A: np.ndarray
    B: np.ndarray
    x0: np.ndarray
    u0: np.ndarray


@dataclass(frozen=True)
class LPVFamily:
    """Discrete LTI models at the rho grid for one failed motor.

    Shapes: rho_grid (G,), A (G, 18, 18), B (G, 18, 6), x0 (G, 18), u0 (G, 6); G = 4.
    """

    motor: int
    dt_s: float
    rho_grid: np.ndarray
    A: np.ndarray
    B: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    Ac: np.ndarray = field(repr=False)
    Bc: np.ndarray = field(repr=False)

    def _weight(self, rho: float) -> tuple[float, bool, int, float]:
        """(rho clamped to the grid, clamped?, left grid index i, weight w of point i + 1)."""
        clamped = False
        if not np.isfinite(rho) or rho < self.rho_grid[0]:
            rho, clamped = float(self.rho_grid[0]), True
        elif rho > self.rho_grid[-1]:
            rho, clamped = float(self.rho_grid[-1]), True
        i = int(np.searchsorted(self.rho_grid, rho, side="right") - 1)
        i = min(max(i, 0), len(self.rho_grid) - 2)
        w = (rho - self.rho_grid[i]) / (self.rho_grid[i + 1] - self.rho_grid[i])
        return float(rho), clamped, i, w

    def evaluate(self, rho: float) -> LPVPoint:
        """A(rho), B(rho), x0(rho), u0(rho) by affine interpolation between neighbours (eq. 4)."""
        rho, clamped, i, w = self._weight(rho)
        return LPVPoint(
            rho=rho,
            clamped=clamped,
            # (1 - w) M_i + w M_{i+1} is eq. (4)'s A_i + (rho - i)(A_{i+1} - A_i) rearranged so that it is
            # bit-exact at both ends (w = 0 and w = 1), including the last grid point rho = 4.
            A=(1.0 - w) * self.A[i] + w * self.A[i + 1],
            B=(1.0 - w) * self.B[i] + w * self.B[i + 1],
            x0=(1.0 - w) * self.x0[i] + w * self.x0[i + 1],
            u0=(1.0 - w) * self.u0[i] + w * self.u0[i + 1],
        )

    def operating_point(self, rho: float) -> tuple[np.ndarray, np.ndarray]:
        """x0(rho) (18,), u0(rho) (6,) alone: the same interpolation as ``evaluate`` without A and B
        (what a control step needs when it does not re-condense the QP)."""
        _rho, _clamped, i, w = self._weight(rho)
        return (1.0 - w) * self.x0[i] + w * self.x0[i + 1], (1.0 - w) * self.u0[i] + w * self.u0[i + 1]


def build_family(af: Airframe, motor: int, dt_s: float = STEP_S, rho_grid=RHO_GRID) -> LPVFamily:
    """Trim, linearize and discretize (ZOH, dt_s) at every rho of the grid for failed motor 1..6."""
    if not 1 <= motor <= N_ROTORS:
        raise ValueError(f"motor must be 1..{N_ROTORS}, got {motor}")
    p = pack_params(af)
    As, Bs, Acs, Bcs, x0s, u0s = [], [], [], [], [], []
    for rho in rho_grid:
        t = trim(af, motor, power_of_rho(rho))
        Ac, Bc = jacobians(t.x0, t.u0, p)
        A, B = discretize_zoh(Ac, Bc, dt_s)
        As.append(A)
        Bs.append(B)
        Acs.append(Ac)
        Bcs.append(Bc)
        x0s.append(t.x0)
        u0s.append(t.u0)
    return LPVFamily(
        motor=motor,
        dt_s=dt_s,
        rho_grid=np.asarray(rho_grid, dtype=float),
        A=np.array(As),
        B=np.array(Bs),
        x0=np.array(x0s),
        u0=np.array(u0s),
        Ac=np.array(Acs),
        Bc=np.array(Bcs),
    )


def build_all_families(af: Airframe, dt_s: float = STEP_S) -> dict[int, LPVFamily]:
    """Families for every motor 1..6, keyed by motor number."""
    return {m: build_family(af, m, dt_s) for m in range(1, N_ROTORS + 1)}
