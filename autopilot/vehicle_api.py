"""What the GCS endpoint needs from the vehicle: a telemetry snapshot and a few commands.

The endpoint (``autopilot.gcs.GcsEndpoint``) never reaches into the flight software: it reads one
``VehicleTelemetry`` per poll and calls the ``VehicleAPI`` methods for commands. The autopilot's
commander implements ``VehicleAPI``; tests use a fake (tests/test_gcs_endpoint.py).

Conventions (see docs/gcs.md): NED world frame relative to home (m), FRD body frame, Hamilton
quaternion q_NB = (w, x, y, z) rotating body vectors into NED, Euler ZYX (roll, pitch, yaw) in rad,
body rates (p, q, r) in rad/s, motors numbered as in the paper (1 FR, 2 FL, 3 MR, 4 ML, 5 RR, 6 RL),
sim time in microseconds.

Commands return either a final ``CommandOutcome(result, text)`` (result is a MAV_RESULT_* value) or
a ``PendingCommand(token)`` when the answer comes later (for example the failure-injection relay to
the plant takes a few steps); the endpoint answers MAV_RESULT_IN_PROGRESS at once and the final
result when the commander calls ``GcsEndpoint.complete(token, result, text)``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from evtol.messages import N_ROTORS

__all__ = [
    "N_MOTORS",
    "FlightMode",
    "DetectedFailure",
    "VehicleTelemetry",
    "CommandOutcome",
    "PendingCommand",
    "CommandReply",
    "VehicleAPI",
]

N_MOTORS = N_ROTORS  # the rotor count of evtol.messages

# PX4 custom-mode numbers (PX4 src/modules/commander/px4_custom_mode.h; also pymavlink.mavutil).
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_LAND = 6

_MANUAL_FLAGS = (
    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
)
_AUTO_FLAGS = (
    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
)


class FlightMode(enum.Enum):
    """Flight phases of the commander, each reported to ground stations as a PX4 custom mode.

    Value: (PX4 main mode, PX4 sub mode, HEARTBEAT base_mode flags without the armed bit, PX4 name).
    The base_mode flags follow pymavlink's ``mavutil.px4_map``.

    - IDLE: on the ground, no position control (PX4 MANUAL).
    - TAKEOFF: climbing to the takeoff altitude (PX4 AUTO.TAKEOFF).
    - HOVER_HOLD: hover hold with the adaptive MPC (PX4 AUTO.LOITER, QGC/MAVSDK "Hold").
    - LAND: descending and landing in place (PX4 AUTO.LAND).
    """

    IDLE = (PX4_MAIN_MANUAL, 0, _MANUAL_FLAGS, "MANUAL")
    TAKEOFF = (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF, _AUTO_FLAGS, "AUTO.TAKEOFF")
    HOVER_HOLD = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER, _AUTO_FLAGS, "AUTO.LOITER")
    LAND = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND, _AUTO_FLAGS, "AUTO.LAND")

    @property
    def px4_main_mode(self) -> int:
        return self.value[0]

    @property
    def px4_sub_mode(self) -> int:
        return self.value[1]

    @property
    def base_mode_flags(self) -> int:
        """HEARTBEAT base_mode for this mode, without MAV_MODE_FLAG_SAFETY_ARMED."""
        return self.value[2]

    @property
    def px4_name(self) -> str:
        return self.value[3]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode: PX4 packs the main mode in bits 16..23 and the sub mode in 24..31."""
        return (self.px4_main_mode << 16) | (self.px4_sub_mode << 24)

    @classmethod
    def from_px4(cls, main_mode: int, sub_mode: int) -> FlightMode | None:
        """The mode a PX4 (main, sub) request selects, or None if we do not implement it.

        POSCTL (position control) is accepted as an alias of HOVER_HOLD: it is what PX4 users pick
        for "hold position"; heartbeats then report AUTO.LOITER. For non-AUTO main modes the sub
        mode is ignored, as PX4 does.
        """
        if main_mode == PX4_MAIN_AUTO:
            for m in cls:
                if m.px4_main_mode == PX4_MAIN_AUTO and m.px4_sub_mode == sub_mode:
                    return m
            return None
        if main_mode == PX4_MAIN_MANUAL:
            return cls.IDLE
        if main_mode == PX4_MAIN_POSCTL:
            return cls.HOVER_HOLD
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode | None:
        """Decode a PX4 custom_mode word (SET_MODE message, HEARTBEAT)."""
        return cls.from_px4((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


@dataclass(frozen=True)
class DetectedFailure:
    """The fault detector's finding: which motor lost power and how much is left.

    Attributes:
        motor: paper numbering 1..6.
        remaining_power_fraction: estimate of the available power as a fraction of the healthy
            motor's, in [0, 1] (0.33 for the paper's case 3).
    """

    motor: int
    remaining_power_fraction: float

    def __post_init__(self) -> None:
        if isinstance(self.motor, bool) or not isinstance(self.motor, int) or not 1 <= self.motor <= N_MOTORS:
            raise ValueError(f"DetectedFailure.motor must be an int in 1..{N_MOTORS}, got {self.motor!r}")
        r = self.remaining_power_fraction
        if not isinstance(r, (int, float)) or not math.isfinite(r) or not 0.0 <= r <= 1.0:
            raise ValueError(f"DetectedFailure.remaining_power_fraction must be in [0, 1], got {r!r}")


def _is_enum_value(value: object, enum_name: str) -> bool:
    """True if ``value`` is an int naming an entry of the MAVLink enum (its *_ENUM_END excluded)."""
    if isinstance(value, bool) or not isinstance(value, int):
        return False
    entry = mavlink.enums[enum_name].get(value)
    return entry is not None and not entry.name.endswith("_ENUM_END")


def _nan6() -> tuple[float, ...]:
    return (math.nan,) * N_MOTORS


def _check_vec(name: str, v: object, n: int, finite: bool) -> None:
    if not isinstance(v, tuple) or len(v) != n:
        raise ValueError(f"VehicleTelemetry.{name} must be a tuple of {n} numbers, got {v!r}")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ValueError(f"VehicleTelemetry.{name} must contain numbers, got {x!r}")
        if finite and not math.isfinite(x):
            raise ValueError(f"VehicleTelemetry.{name} must be finite, got {v!r}")


@dataclass(frozen=True)
class VehicleTelemetry:
    """One snapshot of the vehicle for the ground station. Tuples, not arrays, so it is immutable.

    Attributes:
        time_usec: simulated time, microseconds (>= 0).
        armed: motors armed.
        landed_state: MAV_LANDED_STATE_* (ON_GROUND, TAKEOFF, IN_AIR, LANDING, UNDEFINED).
        system_status: MAV_STATE_* (STANDBY disarmed, ACTIVE flying, CRITICAL / EMERGENCY after a
            detected failure: the commander decides which).
        flight_mode: the commander's ``FlightMode``.
        position_ned_m: (north, east, down) of the CG relative to home, m.
        velocity_ned_m_s: (north, east, down) velocity, m/s.
        attitude_q: q_NB = (w, x, y, z), unit norm (checked to 1e-3).
        roll_rad, pitch_rad, yaw_rad: ZYX Euler angles, rad.
        body_rates_rad_s: (p, q, r) about FRD body axes, rad/s.
        rotor_speed_rad_s: six rotor speeds n1..n6, rad/s, paper motor order.
        motor_power_W: six electrical (or shaft) powers, W.
        motor_power_limited: six flags, True while the motor is at its power limit.
        detected_failure: the detector's finding, or None.
        home_lat_deg, home_lon_deg, home_alt_m: home position (WGS84 deg, m AMSL); the NED origin.
        motor_voltage_V, motor_current_A, motor_temperature_degC: optional ESC measurements
            (NaN = not measured). ESC_TELEMETRY carries voltage and current but not power, so the
            endpoint derives current = power / voltage when only the voltage is known.
        prearm_ok: arming checks pass (SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK health bit).
        load_fraction: autopilot loop load in [0, 1] (SYS_STATUS.load), e.g. solve time / step.
        throttle_fraction: collective command as a fraction of its maximum (VFR_HUD.throttle), NaN
            if unknown.
    """

    time_usec: int
    armed: bool
    landed_state: int
    system_status: int
    flight_mode: FlightMode
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    attitude_q: tuple[float, float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    body_rates_rad_s: tuple[float, float, float]
    rotor_speed_rad_s: tuple[float, ...]
    motor_power_W: tuple[float, ...]
    motor_power_limited: tuple[bool, ...]
    detected_failure: DetectedFailure | None
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    motor_voltage_V: tuple[float, ...] = field(default_factory=_nan6)
    motor_current_A: tuple[float, ...] = field(default_factory=_nan6)
    motor_temperature_degC: tuple[float, ...] = field(default_factory=_nan6)
    prearm_ok: bool = True
    load_fraction: float = 0.0
    throttle_fraction: float = math.nan
    #: The MPC's references of eq. (15) for Table 3's x3..x6 (vertical speed m/s, pitch, roll and yaw
    #: rate rad/s), streamed as NAMED_VALUE_FLOAT REF_VZ, REF_Q, REF_P, REF_R; None when the MPC is idle.
    mpc_references: tuple[float, float, float, float] | None = None
    #: The battery as the autopilot estimates it (autopilot.battery): pack voltage V and current A, charge
    #: used mAh, energy used J, remaining fraction [0, 1], hover endurance left s, the hottest motor degC,
    #: MAV_BATTERY_CHARGE_STATE (OK 1, LOW 2, CRITICAL 3). NaN / 0: not known yet (no supply report).
    battery_voltage_V: float = math.nan
    battery_current_A: float = math.nan
    battery_consumed_mAh: float = 0.0
    battery_energy_J: float = 0.0
    battery_remaining: float = math.nan
    battery_time_remaining_s: float = math.nan
    battery_temperature_degC: float = math.nan
    battery_charge_state: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.time_usec, bool) or not isinstance(self.time_usec, int) or self.time_usec < 0:
            raise ValueError(f"VehicleTelemetry.time_usec must be an int >= 0, got {self.time_usec!r}")
        if not isinstance(self.armed, bool):
            raise ValueError("VehicleTelemetry.armed must be a bool")
        if self.mpc_references is not None and len(self.mpc_references) != 4:
            raise ValueError("VehicleTelemetry.mpc_references must be None or 4 numbers (vz, q, p, r)")
        if not _is_enum_value(self.landed_state, "MAV_LANDED_STATE"):
            raise ValueError(f"VehicleTelemetry.landed_state {self.landed_state!r} is not a MAV_LANDED_STATE")
        if not _is_enum_value(self.system_status, "MAV_STATE"):
            raise ValueError(f"VehicleTelemetry.system_status {self.system_status!r} is not a MAV_STATE")
        if not isinstance(self.flight_mode, FlightMode):
            raise ValueError(f"VehicleTelemetry.flight_mode must be a FlightMode, got {self.flight_mode!r}")
        _check_vec("position_ned_m", self.position_ned_m, 3, True)
        _check_vec("velocity_ned_m_s", self.velocity_ned_m_s, 3, True)
        _check_vec("attitude_q", self.attitude_q, 4, True)
        norm = math.sqrt(sum(c * c for c in self.attitude_q))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"VehicleTelemetry.attitude_q must have unit norm, got |q| = {norm}")
        _check_vec("euler", (self.roll_rad, self.pitch_rad, self.yaw_rad), 3, True)
        _check_vec("body_rates_rad_s", self.body_rates_rad_s, 3, True)
        _check_vec("rotor_speed_rad_s", self.rotor_speed_rad_s, N_MOTORS, True)
        _check_vec("motor_power_W", self.motor_power_W, N_MOTORS, False)
        if not isinstance(self.motor_power_limited, tuple) or len(self.motor_power_limited) != N_MOTORS or not all(
            isinstance(b, bool) for b in self.motor_power_limited
        ):
            raise ValueError(f"VehicleTelemetry.motor_power_limited must be a tuple of {N_MOTORS} bools")
        if self.detected_failure is not None and not isinstance(self.detected_failure, DetectedFailure):
            raise ValueError("VehicleTelemetry.detected_failure must be a DetectedFailure or None")
        _check_vec("home", (self.home_lat_deg, self.home_lon_deg, self.home_alt_m), 3, True)
        if not -90.0 <= self.home_lat_deg <= 90.0 or not -180.0 <= self.home_lon_deg <= 180.0:
            raise ValueError("VehicleTelemetry home latitude/longitude out of range")
        _check_vec("motor_voltage_V", self.motor_voltage_V, N_MOTORS, False)
        _check_vec("motor_current_A", self.motor_current_A, N_MOTORS, False)
        _check_vec("motor_temperature_degC", self.motor_temperature_degC, N_MOTORS, False)
        if not isinstance(self.prearm_ok, bool):
            raise ValueError("VehicleTelemetry.prearm_ok must be a bool")
        _check_vec("load_fraction", (self.load_fraction,), 1, False)
        _check_vec("throttle_fraction", (self.throttle_fraction,), 1, False)

    @classmethod
    def idle_on_ground(
        cls, time_usec: int, home_lat_deg: float, home_lon_deg: float, home_alt_m: float
    ) -> VehicleTelemetry:
        """A disarmed vehicle at rest on the ground at home (STANDBY, IDLE, level, rotors stopped)."""
        return cls(
            time_usec=time_usec,
            armed=False,
            landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND,
            system_status=mavlink.MAV_STATE_STANDBY,
            flight_mode=FlightMode.IDLE,
            position_ned_m=(0.0, 0.0, 0.0),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
            attitude_q=(1.0, 0.0, 0.0, 0.0),
            roll_rad=0.0,
            pitch_rad=0.0,
            yaw_rad=0.0,
            body_rates_rad_s=(0.0, 0.0, 0.0),
            rotor_speed_rad_s=(0.0,) * N_MOTORS,
            motor_power_W=(0.0,) * N_MOTORS,
            motor_power_limited=(False,) * N_MOTORS,
            detected_failure=None,
            home_lat_deg=home_lat_deg,
            home_lon_deg=home_lon_deg,
            home_alt_m=home_alt_m,
        )


@dataclass(frozen=True)
class CommandOutcome:
    """Final answer to a command: ``result`` is a MAV_RESULT_* value, ``text`` an optional one-line
    explanation that the endpoint sends as STATUSTEXT when the result is not ACCEPTED."""

    result: int
    text: str = ""

    def __post_init__(self) -> None:
        if not _is_enum_value(self.result, "MAV_RESULT") or self.result == mavlink.MAV_RESULT_IN_PROGRESS:
            raise ValueError(f"CommandOutcome.result must be a final MAV_RESULT, got {self.result!r}")


@dataclass(frozen=True)
class PendingCommand:
    """The command was accepted for processing; the final result comes later through
    ``GcsEndpoint.complete(token, result, text)``. ``token`` must be hashable and unique among the
    commands still pending."""

    token: Hashable
    text: str = ""


CommandReply = CommandOutcome | PendingCommand


@runtime_checkable
class VehicleAPI(Protocol):
    """What the GCS endpoint calls. All methods are called from the autopilot loop (inside
    ``GcsEndpoint.poll``), never from another thread, and must not block."""

    def telemetry(self) -> VehicleTelemetry:
        """The latest snapshot (cheap: called once per poll in which something is due)."""
        ...

    def arm(self, arm: bool, force: bool) -> CommandReply:
        """Arm (True) or disarm (False); ``force`` = MAVLink's 21196 magic (skip checks, disarm in
        flight)."""
        ...

    def takeoff(self, altitude_m: float) -> CommandReply:
        """Take off and climb to ``altitude_m`` above home (> 0, finite), then hover hold."""
        ...

    def land(self) -> CommandReply:
        """Land in place (then disarm after LND_DISARM_S)."""
        ...

    def set_mode(self, mode: FlightMode) -> CommandReply:
        """Switch to ``mode`` (the vehicle decides whether the transition is allowed now)."""
        ...

    def inject_failure(self, motor: int, failure_type: int, power: float | None) -> CommandReply:
        """Relay a failure to the plant: ``motor`` 1..6 (0 = all), ``failure_type`` FAILURE_TYPE_OK
        (restore, power None), FAILURE_TYPE_OFF (power 0.0) or FAILURE_TYPE_WRONG (power = remaining
        fraction in [0, 1]). Usually returns ``PendingCommand`` and completes when the plant answers."""
        ...
