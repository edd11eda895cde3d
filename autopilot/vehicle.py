"""The autopilot's side of the GCS endpoint: VehicleAPI over the running Autopilot.

Inputs:  the flight core's last step (``FlightCore.last``: the measured Table 3 state, the ESC report, the
         detector's estimate, the commander's and the controller's outputs), the shell's link status,
         and the parameter store.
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
from evtol.frames import (
    QUAT_NB,
    VEL_B,
    X_DZ,
    X_PITCH,
    X_ROLL,
    X_ROTOR,
    X_VZ,
    X_YAW,
    X_YAW_RATE,
    design_to_plant,
    quat_to_dcm,
)
from evtol.messages import N_ROTORS, EscFlags
from evtol.wire.hil import mavlink


class AutopilotVehicle:
    """VehicleAPI implementation over the autopilot shell: telemetry rendered from the flight core's last
    step (``FlightCore.last``) and the shell's link status; commands go to the core's commander.
    ``complete`` is GcsEndpoint.complete (set after the endpoint exists)."""

    def __init__(self, app, params: ParamStore) -> None:
        self.app = app
        self.params = params
        self.complete: Callable[[object, int, str], bool] | None = None
        self._tokens = itertools.count(1)
        self._ground_up: float | None = None

    @property
    def commander(self):
        """The flight core's current commander (a new one after a plant restart)."""
        return self.app.core.commander

    @property
    def _now_s(self) -> float:
        return self.app.core.t_s

    # ---- telemetry --------------------------------------------------------------------------------
    def telemetry(self) -> VehicleTelemetry:
        step = self.app.core.last
        link = self.app.link_status()
        home = (self.params.get("HOME_LAT_DEG"), self.params.get("HOME_LON_DEG"), self.params.get("HOME_ALT_M"))
        if step is None or step.x is None:  # no plant yet: booting (as PX4 before its estimator runs)
            t_us = int(round(self.app.now_s * 1e6))
            return dataclasses.replace(VehicleTelemetry.idle_on_ground(t_us, *home), prearm_ok=False,
                                       system_status=mavlink.MAV_STATE_BOOT)
        x = step.x
        t_us = int(round(step.t_s * 1e6))
        st = step.estimate
        failure = DetectedFailure(st.motor, float(st.power_fraction)) if st.motor is not None else None
        co = step.commander
        # Home altitude: the commander's (set at arming); before that, the first measurement taken
        # on the ground (so altitudes do not jump at arming); none for an air start.
        home_up = 0.0
        if self.commander.home is not None:
            home_up = float(self.commander.home.up_m)
        elif self._ground_up is not None:
            home_up = self._ground_up
        elif int(co.landed_state) == mavlink.MAV_LANDED_STATE_ON_GROUND:
            self._ground_up = home_up = float(x[X_DZ])
        s = design_to_plant(x)
        q = s[QUAT_NB] / np.linalg.norm(s[QUAT_NB])
        v_N = quat_to_dcm(q) @ s[VEL_B]
        esc = step.esc
        powers = esc.power_W if esc is not None else np.zeros(N_ROTORS)
        flags = esc.flags.tolist() if esc is not None else [0] * N_ROTORS
        limited = tuple(bool(int(f) & EscFlags.POWER_LIMIT) for f in flags)
        status = int(co.system_status)
        if link.state.value == "failsafe":
            status = mavlink.MAV_STATE_CRITICAL
        ctrl = step.control
        refs = None
        if ctrl is not None and ctrl.dx_ref is not None:
            refs = tuple(float(v) for v in ctrl.dx_ref[X_VZ:X_YAW_RATE + 1])
        elec = link.electrical
        volt = tuple(float(elec[i].voltage_V) if i in elec else math.nan for i in range(1, N_ROTORS + 1))
        curr = tuple(float(elec[i].current_A) if i in elec else math.nan for i in range(1, N_ROTORS + 1))
        temp = tuple(float(elec[i].temperature_C) if i in elec else math.nan for i in range(1, N_ROTORS + 1))
        return VehicleTelemetry(
            time_usec=t_us, armed=bool(co.armed), landed_state=int(co.landed_state), system_status=status,
            flight_mode=co.flight_mode,
            position_ned_m=(float(s[0]), float(s[1]), float(s[2]) + home_up),
            velocity_ned_m_s=(float(v_N[0]), float(v_N[1]), float(v_N[2])),
            attitude_q=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            roll_rad=float(x[X_ROLL]), pitch_rad=float(x[X_PITCH]), yaw_rad=float(x[X_YAW]),
            body_rates_rad_s=(float(s[10]), float(s[11]), float(s[12])),
            rotor_speed_rad_s=tuple(float(v) for v in x[X_ROTOR]),
            motor_power_W=tuple(float(v) for v in powers), motor_power_limited=limited,
            detected_failure=failure, home_lat_deg=home[0], home_lon_deg=home[1], home_alt_m=home[2],
            motor_voltage_V=volt, motor_current_A=curr, motor_temperature_degC=temp,
            load_fraction=link.load_fraction,
            # Ready to arm: state measurements are coming from a connected plant.
            prearm_ok=bool(link.state.value == "connected"),
            mpc_references=refs,
            **_battery_fields(step.battery),
        )

    # ---- commands ---------------------------------------------------------------------------------
    @staticmethod
    def _outcome(res) -> CommandOutcome:
        ok, why = res
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED, why)

    def arm(self, arm: bool, force: bool) -> CommandReply:
        c = self.commander
        return self._outcome(c.arm(self._now_s, force) if arm else c.disarm(self._now_s, force))

    def takeoff(self, altitude_m: float) -> CommandReply:
        return self._outcome(self.commander.takeoff(altitude_m, self._now_s))

    def land(self) -> CommandReply:
        return self._outcome(self.commander.land(self._now_s))

    def set_mode(self, mode: FlightMode) -> CommandReply:
        return self._outcome(self.commander.set_mode(mode, self._now_s))

    def inject_failure(self, motor: int, failure_type: int, power: float | None) -> CommandReply:
        token = next(self._tokens)

        def done(result: int) -> None:
            if self.complete is not None:
                self.complete(token, result, "plant: " + ("accepted" if result == 0 else f"result {result}"))

        if not self.app.relay_failure(motor, failure_type, power, done):
            return CommandOutcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "plant link down")
        return PendingCommand(token)


def _battery_fields(b) -> dict:
    """VehicleTelemetry's battery fields from the core's ``BatteryStatus`` (NaN until the first report)."""
    known = b.remaining == b.remaining  # not NaN
    return {"battery_voltage_V": float(b.voltage_V), "battery_current_A": float(b.current_A),
            "battery_consumed_mAh": 1000.0 * float(b.charge_used_Ah), "battery_energy_J": 3600.0 * b.energy_used_Wh,
            "battery_remaining": float(b.remaining), "battery_time_remaining_s": float(b.endurance_s),
            "battery_temperature_degC": float(b.temperature_C),
            "battery_charge_state": int(b.level) if known else 0}
