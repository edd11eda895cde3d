"""An example of your own hover controller, flown through the same seam as the shipped ones.

    python -m sitl.run --case case3 --controller examples.my_controller:MyController
    python -m sitl.run --case case3 --controller examples/my_controller.py:MyController
    python -m autopilot --controller examples.my_controller:MyController      (with python -m sitl.plant)

(run from the repository root, so that ``examples`` is importable; the file-path form works anywhere.)

It is a small dynamic-inversion controller, about seventy lines: it asks for body accelerations that drive
the vertical speed and the three body rates to the references of the paper's eq. (15), turns them into
rotor-speed changes with the pseudo-inverse of the linear model's rotor-speed columns at the failure trim,
and reaches those speeds with a proportional rotor-speed loop (the inputs are rotor accelerations, eq. 12).
The point is the interface (autopilot/control.py, docs/controllers.md), not the performance: compare it
with ``--controller lqr`` and ``--controller ampc``.

The contract, in short:
- ``__init__(context)``: ``context.airframe`` (the autopilot's own copy), ``context.params`` (the MAVLink
  parameter values, name -> value), ``context.families`` (the LPV models of eq. 2-4, one per failed motor).
- ``update(t_s, x, status, u_max) -> ControlOutput``: x (18,) the measured Table 3 state, status the
  failure status (motor 1..6 or None, remaining power fraction r), u_max (6,) eq. (14)'s input limits;
  return the six propeller accelerations (rad/s^2). The core clips them to [0, u_max] before sending.
- ``reset()``: forget internal state. ``set_hold(hold)``: the point to hold (east, north, up, yaw).
"""

from __future__ import annotations

import numpy as np

from autopilot.control import ControllerContext, ControlOutput, HoldPoint
from autopilot.params import config_from_values
from autopilot.reference import ReferenceCompensator, ReferenceConfig
from evtol.frames import X_DX, X_DY, X_DZ, X_PITCH_RATE, X_ROLL_RATE, X_ROTOR, X_VZ, X_YAW, X_YAW_RATE
from evtol.lpv import rho_of_power_fraction
from evtol.messages import FailureStatus

#: Table 3 indices of the tracked quantities: vertical speed, pitch, roll and yaw rates (eq. 15's x3..x6).
TRACKED = [X_VZ, X_PITCH_RATE, X_ROLL_RATE, X_YAW_RATE]
#: Bandwidth of each tracked quantity, 1/s: the acceleration asked for is gain x (reference - measured).
GAINS_1_S = np.array([2.0, 8.0, 8.0, 2.0])
#: Rotor-speed loop gain, 1/s: du = gain x (speed wanted - speed measured).
ROTOR_GAIN_1_S = 40.0


class MyController:
    """Dynamic inversion of (vz, q, p, r) at the failure trim, with eq. (15)'s references."""

    def __init__(self, context: ControllerContext) -> None:
        self.families = context.families
        self.reference = ReferenceCompensator(config_from_values(ReferenceConfig, context.params), context.step_s)
        self.hold = HoldPoint(0.0, 0.0, 0.0, 0.0)
        self._trims: dict = {}

    def reset(self) -> None:
        self.reference.reset()

    def set_hold(self, hold: HoldPoint) -> None:
        self.hold = HoldPoint(*hold)

    def _trim(self, status: FailureStatus):
        """(x0 (18,), u0 (6,), pseudo-inverse (6, 4) of d(tracked accelerations)/d(rotor speeds)) at the
        failure's trim (the continuous-time model of the LPV family's nearest grid point below it)."""
        key = (status.motor, status.power_fraction)
        if key not in self._trims:
            family = self.families[status.motor or 1]
            rho = 1.0 if status.motor is None else rho_of_power_fraction(status.power_fraction)
            i = int(np.searchsorted(family.rho_grid, rho, side="right")) - 1
            i = min(max(i, 0), len(family.rho_grid) - 1)
            M = family.Ac[i][np.ix_(TRACKED, range(X_ROTOR.start, X_ROTOR.stop))]
            point = family.evaluate(rho)
            self._trims[key] = (point.x0, point.u0, np.linalg.pinv(M))
        return self._trims[key]

    def update(self, t_s: float, x: np.ndarray, status: FailureStatus, u_max: np.ndarray) -> ControlOutput:
        x0, u0, B_pinv = self._trim(status)
        x0 = x0.copy()
        x0[X_DX], x0[X_DY], x0[X_DZ], x0[X_YAW] = self.hold
        dx = np.asarray(x, dtype=float) - x0
        dx_ref = self.reference.step(dx)  # eq. (15): references for x3..x6
        accel = GAINS_1_S * (dx_ref[TRACKED] - dx[TRACKED])
        dn_wanted = B_pinv @ accel  # rotor-speed deviations that give those accelerations
        u = np.clip(u0 + ROTOR_GAIN_1_S * (dn_wanted - dx[X_ROTOR]), 0.0, u_max)
        if not np.all(np.isfinite(u)):
            return ControlOutput(u=np.clip(u0, 0.0, u_max), fallback=True, qp_status="non-finite")
        return ControlOutput(u=u, u_max=np.asarray(u_max), u0=u0, dx_ref=dx_ref, qp_status="inversion")
