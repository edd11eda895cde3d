"""A gain-scheduled LQR hover controller: the baseline every control researcher asks for first.

Implements the controller seam (``autopilot.control.Controller``), with the same model, weights, references,
limits and clipping as the MPC, so that the comparison isolates what the receding horizon and the input
constraints buy:

- model: the LPV family of the failed motor (eq. 2-4) evaluated at the failure's own trim,
  rho = 1 + 3 (1 - r) (the "gain-scheduled at the failure trim" of the baseline), healthy: rho = 1;
- state: the deviation dx = x - x0(rho) of the 14 states that feed the dynamics (Table 3's body speeds
  x1..x3, rates x4..x6, roll and pitch x7..x8, rotor speeds x13..x18). The positions x10..x12 and the yaw
  angle x9 are pure integrators that act on nothing else; they enter through eq. (15)'s references as
  for the MPC;
- cost: sum (dz - dz_ref)' Q (dz - dz_ref) + du' R du with Table 4's Q and R (the MPC_Q_* and MPC_R
  parameters) on those 14 states, infinite horizon: the discrete algebraic Riccati equation at the
  1 ms step (scipy.linalg.solve_discrete_are), K = (R + B'PB)^-1 B'PA;
- references: eq. (15) with Table 4's saturations and filter (``ReferenceCompensator``, the RC_*
  parameters), for x3..x6;
- command: u = u0(rho) - K (dz - dz_ref), clipped to [0, u_max] (eq. 14); a non-finite state gives the
  clipped trim input u0 (counted as a fallback).

Gains are computed when the failure status changes (a few ms; cached per status, so the detector's probe
pulses cost nothing after the first). No constraint is known to the gain: it saturates where the MPC
plans around the limits, which is the point of the comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from autopilot.control import ControllerContext, ControlOutput, HoldPoint
from autopilot.mpc import MpcWeights
from autopilot.params import config_from_values, config_values
from autopilot.reference import ReferenceCompensator, ReferenceConfig
from evtol.frames import N_DESIGN_STATES, X_DX, X_DY, X_DZ, X_PITCH, X_ROTOR, X_YAW
from evtol.lpv import rho_of_power_fraction
from evtol.messages import STEP_S, FailureStatus

#: Table 3 indices of the LQR state: x1..x8 (speeds, rates, roll, pitch) and x13..x18 (rotor speeds).
LQR_STATES = np.array([*range(X_PITCH + 1), *range(X_ROTOR.start, X_ROTOR.stop)])


@dataclass(frozen=True)
class LqrGain:
    """The gain for one failure status: K (6, 14), the trim x0 (18,) and u0 (6,), rho of the trim."""

    K: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    rho: float
    closed_loop_spectral_radius: float
    #: Empty when K is the LQR gain; else why there is none (K is zero: the trim input, a fallback).
    note: str = ""


def lqr_gain(A: np.ndarray, B: np.ndarray, q_diag: np.ndarray, r_diag: np.ndarray) -> tuple[np.ndarray, float]:
    """Discrete infinite-horizon LQR: K (m, n) for x(k+1) = A x + B u, cost x'Qx + u'Ru, and the spectral
    radius of A - B K (below 1: stable)."""
    Q = np.diag(q_diag)
    R = np.diag(r_diag)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, float(np.max(np.abs(np.linalg.eigvals(A - B @ K))))


class LqrController:
    """Gain-scheduled LQR at the failure trim (module docstring); an ``autopilot.control.Controller``."""

    def __init__(self, context: ControllerContext) -> None:
        self.airframe = context.airframe
        self.families = context.families
        self.weights = config_from_values(MpcWeights, context.params)
        self.reference_config = config_from_values(ReferenceConfig, context.params)
        self.reference = ReferenceCompensator(self.reference_config, context.step_s)
        if abs(context.step_s - STEP_S) > 1e-15:
            raise ValueError(f"the LQR runs at the loop step {STEP_S} s")
        self._q = np.asarray(self.weights.q_diag, dtype=float)[LQR_STATES]
        self._r = np.asarray(self.weights.r_diag, dtype=float)
        self._gains: dict[tuple[int | None, float], LqrGain] = {}
        self._hold = HoldPoint(0.0, 0.0, 0.0, 0.0)
        self.fallback_steps = 0

    # ---- the seam -----------------------------------------------------------------------------------
    def reset(self) -> None:
        self.reference.reset()

    def set_hold(self, hold: HoldPoint) -> None:
        vals = np.array(hold, dtype=float)
        if vals.shape != (4,) or not np.all(np.isfinite(vals)):
            raise ValueError(f"hold point must be 4 finite numbers (east, north, up, yaw), got {hold!r}")
        self._hold = HoldPoint(*hold)

    def parameter_values(self) -> dict[str, float]:
        """The MAVLink parameters this controller uses, name -> value."""
        return {**config_values(self.weights), **config_values(self.reference_config)}

    def gain(self, status: FailureStatus) -> LqrGain:
        """The gain at ``status``'s failure trim (computed once per status)."""
        key = (status.motor, float(status.power_fraction))
        g = self._gains.get(key)
        if g is None:
            motor = status.motor if status.motor is not None else 1
            rho = 1.0 if status.motor is None else rho_of_power_fraction(status.power_fraction)
            m = self.families[motor].evaluate(rho)
            sel = LQR_STATES
            A, B = m.A[np.ix_(sel, sel)], m.B[sel]
            note = ""
            try:
                K, radius = lqr_gain(A, B, self._q, self._r)
            except (np.linalg.LinAlgError, ValueError):
                # A total loss: the failed rotor's speed is no longer controllable and, stopped (and the
                # opposite rotor nearly so at the trim), sits on the unit circle (drag ~ n^2 has no slope at
                # n = 0), where solve_discrete_are often finds no solution. Design without the failed rotor's
                # state and input (its gain row and column zero; its u_max is 0 anyway); if that fails too,
                # no gain: the trim input, reported as a fallback on every step.
                keep_x = np.array([i for i, j in enumerate(sel) if j != X_ROTOR.start + motor - 1])
                keep_u = np.array([i for i in range(B.shape[1]) if i != motor - 1])
                K = np.zeros((B.shape[1], len(sel)))
                try:
                    K_r, radius = lqr_gain(A[np.ix_(keep_x, keep_x)], B[np.ix_(keep_x, keep_u)],
                                           self._q[keep_x], self._r[keep_u])
                    K[np.ix_(keep_u, keep_x)] = K_r
                except (np.linalg.LinAlgError, ValueError) as exc:
                    radius = float(np.max(np.abs(np.linalg.eigvals(A))))
                    note = f"no LQR gain at this trim (Riccati equation: {exc}); holding the trim input"
            g = LqrGain(K, m.x0.copy(), m.u0.copy(), float(m.rho), radius, note)
            self._gains[key] = g
        return g

    def update(self, t_s: float, x: np.ndarray, status: FailureStatus, u_max: np.ndarray) -> ControlOutput:
        x = np.asarray(x, dtype=float)
        if x.shape != (N_DESIGN_STATES,):
            raise ValueError(f"state x must have shape ({N_DESIGN_STATES},), got {x.shape}")
        u_max = np.asarray(u_max, dtype=float)
        g = self.gain(status)
        if not np.all(np.isfinite(x)):
            self.fallback_steps += 1
            u = np.clip(g.u0, 0.0, u_max)
            return ControlOutput(u=u, u_max=u_max, u0=g.u0, rho=g.rho, dx_ref=np.zeros(N_DESIGN_STATES),
                                 fallback=True, qp_status="bad measurement")
        if g.note:
            self.fallback_steps += 1
            return ControlOutput(u=np.clip(g.u0, 0.0, u_max), u_max=u_max, u0=g.u0, rho=g.rho,
                                 dx_ref=np.zeros(N_DESIGN_STATES), fallback=True, qp_status=g.note)
        x0 = g.x0.copy()
        x0[X_DX], x0[X_DY], x0[X_DZ], x0[X_YAW] = self._hold
        dx = x - x0
        dx_ref = self.reference.step(dx)
        du = -g.K @ (dx[LQR_STATES] - dx_ref[LQR_STATES])
        u = np.clip(g.u0 + du, 0.0, u_max)
        if not np.all(np.isfinite(u)):
            self.fallback_steps += 1
            return ControlOutput(u=np.clip(g.u0, 0.0, u_max), u_max=u_max, u0=g.u0, rho=g.rho, dx_ref=dx_ref,
                                 fallback=True, qp_status="non-finite gain")
        return ControlOutput(u=u, u_max=u_max, u0=g.u0, rho=g.rho, dx_ref=dx_ref, qp_status="lqr")

