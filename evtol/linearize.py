"""Linearization about a trim and exact zero-order-hold discretization (paper eq. 1).

Continuous Jacobians of the design model xdot = f(x, u) (Table 3 order) are computed by
complex-step differentiation, which is exact to machine precision (no subtractive cancellation);
tests cross-check them against central finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from evtol.dynamics import design_derivative
from evtol.frames import N_DESIGN_STATES, N_INPUTS

_H_COMPLEX = 1e-30


def jacobians(x0: np.ndarray, u0: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time A_c = df/dx (18, 18) and B_c = df/du (18, 6) at (x0, u0) by complex step."""
    x0c = np.asarray(x0, dtype=complex)
    u0c = np.asarray(u0, dtype=complex)
    Ac = np.empty((N_DESIGN_STATES, N_DESIGN_STATES))
    Bc = np.empty((N_DESIGN_STATES, N_INPUTS))
    for j in range(N_DESIGN_STATES):
        xp = x0c.copy()
        xp[j] += 1j * _H_COMPLEX
        Ac[:, j] = design_derivative(xp, u0c, p).imag / _H_COMPLEX
    for j in range(N_INPUTS):
        up = u0c.copy()
        up[j] += 1j * _H_COMPLEX
        Bc[:, j] = design_derivative(x0c, up, p).imag / _H_COMPLEX
    return Ac, Bc


def jacobians_fd(x0: np.ndarray, u0: np.ndarray, p: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """The same Jacobians by central finite differences (for cross-checks)."""
    x0 = np.asarray(x0, dtype=float)
    u0 = np.asarray(u0, dtype=float)
    Ac = np.empty((N_DESIGN_STATES, N_DESIGN_STATES))
    Bc = np.empty((N_DESIGN_STATES, N_INPUTS))
    for j in range(N_DESIGN_STATES):
        d = np.zeros(N_DESIGN_STATES)
        d[j] = h * max(1.0, abs(x0[j]))
        Ac[:, j] = (design_derivative(x0 + d, u0, p) - design_derivative(x0 - d, u0, p)) / (2 * d[j])
    for j in range(N_INPUTS):
        d = np.zeros(N_INPUTS)
        d[j] = h * max(1.0, abs(u0[j]))
        Bc[:, j] = (design_derivative(x0, u0 + d, p) - design_derivative(x0, u0 - d, p)) / (2 * d[j])
    return Ac, Bc


def discretize_zoh(Ac: np.ndarray, Bc: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH: [[A, B], [0, I]] = expm([[Ac, Bc], [0, 0]] dt). Returns A (n, n), B (n, m)."""
    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = Ac
    M[:n, n:] = Bc
    E = expm(M * dt_s)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class LinearModel:
    """A discrete LTI model about an equilibrium (eq. 1): dx(k+1) = A dx(k) + B du(k), y = C x.

    Shapes: A (18, 18), B (18, 6), x0 (18,), u0 (6,); C is the identity (all states measured).
    """

    A: np.ndarray
    B: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    dt_s: float

    @property
    def C(self) -> np.ndarray:
        return np.eye(N_DESIGN_STATES)
