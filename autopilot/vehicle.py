"""The autopilot's side of the GCS endpoint: VehicleAPI over the running Autopilot.

Inputs:  the Autopilot's latest state (Table 3 vector x, ESC reports, detector status), its
         parameter store, and (when present) the commander's phase.
Outputs: VehicleTelemetry snapshots for the endpoint; command outcomes. Failure injection is
         relayed to the plant over the HIL link and answered with the plant's COMMAND_ACK result
         (PendingCommand now, GcsEndpoint.complete later).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable

import numpy as np

from autopilot.params import ParamStore
from autopilot.vehicle_api import (
    CommandOutcome,
    CommandReply,
    DetectedFailure,
    FlightMode,
    PendingCommand,
    VehicleTelemetry,
)
from evtol.frames import design_to_plant
from evtol.wire.hil import mavlink


class AutopilotVehicle:
    """VehicleAPI implementation. ``complete`` is GcsEndpoint.complete (set after the endpoint exists)."""

    def __init__(self, app, params: ParamStore) -> None:
        self.app = app
        self.params = params
        self.complete: Callable[[object, int, str], bool] | None = None
        self._tokens = itertools.count(1)
        self._ground_up: float | None = None

    @property
    def commander(self):
        """The app's current commander (a new one after a plant restart), or None."""
        return self.app.commander

    # ---- telemetry --------------------------------------------------------------------------------
    def telemetry(self) -> VehicleTelemetry:
        app = self.app
        x = app.last_x
        t_us = int(round(app.now_s * 1e6))
        home = (self.params.get("HOME_LAT_DEG"), self.params.get("HOME_LON_DEG"), self.params.get("HOME_ALT_M"))
        st = app.detector.estimate if hasattr(app.detector, "estimate") else app.status
        failure = DetectedFailure(st.motor, float(st.power_fraction)) if st.motor is not None else None
        co = getattr(app, "last_commander", None)
        phase = None if co is None else (bool(co.armed), int(co.landed_state), co.flight_mode)
        # Home altitude: the commander's (set at arming); before that, the first measurement taken
        # on the ground (so altitudes do not jump at arming); none for an air start.
        home_up = 0.0
        if self.commander is not None and self.commander.home is not None:
            home_up = float(self.commander.home.up_m)
        elif self._ground_up is not None:
            home_up = self._ground_up
        elif x is not None and co is not None and int(co.landed_state) == mavlink.MAV_LANDED_STATE_ON_GROUND:
            self._ground_up = home_up = float(x[11])
        if x is None:  # no plant yet: booting (as PX4 before its estimator runs), not ready to arm
            return dataclasses.replace(VehicleTelemetry.idle_on_ground(t_us, *home), prearm_ok=False,
                                       system_status=mavlink.MAV_STATE_BOOT)
        s = design_to_plant(x)
        q = s[6:10] / np.linalg.norm(s[6:10])
        from evtol.frames import quat_to_dcm

        v_N = quat_to_dcm(q) @ s[3:6]
        powers = app.last_power if app.last_power is not None else np.zeros(6)
        limited = tuple(bool(f & 1) for f in (app.last_flags if app.last_flags is not None else np.zeros(6, int)))
        if phase is None:
            armed, landed, mode = (self.commander is None), mavlink.MAV_LANDED_STATE_UNDEFINED, FlightMode.IDLE
            if self.commander is None:
                landed, mode = mavlink.MAV_LANDED_STATE_IN_AIR, FlightMode.HOVER_HOLD
        else:
            armed, landed, mode = phase
        status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
        if co is not None:
            status = int(co.system_status)
        elif failure is not None:
            severe = failure.remaining_power_fraction < 0.2
            status = mavlink.MAV_STATE_EMERGENCY if severe else mavlink.MAV_STATE_CRITICAL
        if app.link_state.value == "failsafe":
            status = mavlink.MAV_STATE_CRITICAL
        out = app.last_output
        running = co is None or co.u is None  # the MPC computes the command (not a ground phase)
        refs = tuple(float(v) for v in out.dx_ref[2:6]) if (out is not None and running) else None
        elec = app.electrical
        volt = tuple(float(elec[i].voltage_V) if i in elec else math.nan for i in range(1, 7))
        curr = tuple(float(elec[i].current_A) if i in elec else math.nan for i in range(1, 7))
        temp = tuple(float(elec[i].temperature_C) if i in elec else math.nan for i in range(1, 7))
        return VehicleTelemetry(
            time_usec=t_us, armed=armed, landed_state=landed, system_status=status, flight_mode=mode,
            position_ned_m=(float(s[0]), float(s[1]), float(s[2]) + home_up),
            velocity_ned_m_s=(float(v_N[0]), float(v_N[1]), float(v_N[2])),
            attitude_q=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            roll_rad=float(x[6]), pitch_rad=float(x[7]), yaw_rad=float(x[8]),
            body_rates_rad_s=(float(s[10]), float(s[11]), float(s[12])),
            rotor_speed_rad_s=tuple(float(v) for v in x[12:18]),
            motor_power_W=tuple(float(v) for v in powers), motor_power_limited=limited,
            detected_failure=failure, home_lat_deg=home[0], home_lon_deg=home[1], home_alt_m=home[2],
            motor_voltage_V=volt, motor_current_A=curr, motor_temperature_degC=temp,
            load_fraction=float(min(1.0, max(0.0, app.load_fraction))),
            # Ready to arm: state measurements are coming from a connected plant.
            prearm_ok=bool(app.link_state.value == "connected"),
            mpc_references=refs,
        )

    # ---- commands ---------------------------------------------------------------------------------
    def arm(self, arm: bool, force: bool) -> CommandReply:
        if self.commander is None:
            return CommandOutcome(mavlink.MAV_RESULT_DENIED, "air start without a commander: always armed")
        ok, why = (self.commander.arm(self.app.now_s, force) if arm else self.commander.disarm(self.app.now_s, force))
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED, why)

    def takeoff(self, altitude_m: float) -> CommandReply:
        if self.commander is None:
            return CommandOutcome(mavlink.MAV_RESULT_DENIED, "no commander")
        ok, why = self.commander.takeoff(altitude_m, self.app.now_s)
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED, why)

    def land(self) -> CommandReply:
        if self.commander is None:
            return CommandOutcome(mavlink.MAV_RESULT_DENIED, "no commander")
        ok, why = self.commander.land(self.app.now_s)
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED, why)

    def set_mode(self, mode: FlightMode) -> CommandReply:
        if self.commander is None:
            ok = mode is FlightMode.HOVER_HOLD
            return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED, "")
        ok, why = self.commander.set_mode(mode, self.app.now_s)
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED, why)

    def inject_failure(self, motor: int, failure_type: int, power: float | None) -> CommandReply:
        token = next(self._tokens)

        def done(result: int) -> None:
            if self.complete is not None:
                self.complete(token, result, "plant: " + ("accepted" if result == 0 else f"result {result}"))

        if not self.app.relay_failure(motor, failure_type, power, done):
            return CommandOutcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "plant link down")
        return PendingCommand(token)
