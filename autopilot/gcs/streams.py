"""Telemetry streams: the stream table and the message builders, pure functions of a snapshot and the time.

Every builder is ``build(tel, now_us, inputs) -> list`` of pymavlink message objects: ``tel`` the
``VehicleTelemetry`` snapshot (None only for HEARTBEAT, before the first one), ``now_us`` the sim time,
``inputs`` the few values a builder needs from the endpoint rather than from the vehicle
(``StreamInputs``: receive counters for SYS_STATUS, the ESC telemetry counter). Nothing here holds
state, reads a clock or sends: ``stream_schedule.StreamScheduler`` schedules the streams of ``STREAMS``
at their rates on each destination of each link and sends what the builders return.

Rates: HEARTBEAT and SYSTEM_TIME at a fixed 1 Hz; every other stream at the rate of its ``GCS_RATE_*`` parameter
(``STREAM_RATE_PARAMS``; 0 disables), overridable per link by MAV_CMD_SET_MESSAGE_INTERVAL.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.params import to_float32
from autopilot.vehicle_api import N_MOTORS, FlightMode, VehicleTelemetry

EARTH_RADIUS_M = 6371000.0
"""Mean Earth radius used for the flat-earth NED -> lat/lon map (PX4's CONSTANTS_RADIUS_OF_EARTH)."""

STREAM_RATE_PARAMS = (
    "GCS_RATE_STATUS",
    "GCS_RATE_ATT",
    "GCS_RATE_POS",
    "GCS_RATE_HUD",
    "GCS_RATE_ESC",
    "GCS_RATE_HOME",
    "GCS_RATE_BAT",
)

_I32 = (-(2**31), 2**31 - 1)
_I16 = (-(2**15), 2**15 - 1)


# ---------------------------------------------------------------------------- conversions
def clamp_int(x: float, lo: int, hi: int, nan_value: int = 0) -> int:
    """Round ``x`` and clamp to [lo, hi]; NaN gives ``nan_value``, +-inf the bound."""
    if x != x:  # NaN
        return nan_value
    if x >= hi:
        return hi
    if x <= lo:
        return lo
    return int(round(x))


def float32_or_nan(x: float) -> float:
    """float32-rounded value for a float field; NaN stays NaN, overflow saturates to +-inf."""
    return x if x != x else to_float32(x)


def ned_to_global(
    north_m: float, east_m: float, down_m: float, home_lat_deg: float, home_lon_deg: float, home_alt_m: float
) -> tuple[float, float, float]:
    """Flat-earth map of a NED offset from home to (lat deg, lon deg, alt m AMSL).

    Equirectangular approximation on a sphere of radius ``EARTH_RADIUS_M``: good to millimetres over
    the few hundred metres a hover flight covers; not for long distances or near the poles (the
    longitude offset is dropped where cos(lat) < 1e-6).
    """
    lat0 = math.radians(home_lat_deg)
    dlat = north_m / EARTH_RADIUS_M
    c = math.cos(lat0)
    dlon = east_m / (EARTH_RADIUS_M * c) if abs(c) > 1e-6 else 0.0
    return home_lat_deg + math.degrees(dlat), home_lon_deg + math.degrees(dlon), home_alt_m - down_m


def time_boot_ms(tel: VehicleTelemetry) -> int:
    """The snapshot's time as MAVLink's uint32 time_boot_ms (wraps)."""
    return (tel.time_usec // 1000) & 0xFFFFFFFF


def heading_cdeg(yaw_rad: float) -> int:
    """Yaw as a heading in centidegrees, 0..35999."""
    return clamp_int(math.degrees(yaw_rad) % 360.0 * 100.0, 0, 35999) % 36000


# ---------------------------------------------------------------------------- builders
@dataclass(frozen=True)
class StreamInputs:
    """What a builder takes from the endpoint rather than from the snapshot.

    Attributes:
        rx_messages: valid MAVLink messages received on all links (``GcsStats.rx_messages``).
        rx_lost: packets the senders' sequence numbers say we never saw (sum of ``GcsStats.seq_gaps``).
        rx_bad_data: undecodable packets (``GcsStats.rx_bad_data``).
        esc_count: the ``count`` field of this ESC_TELEMETRY message (the endpoint advances it by one
            for each message of a stream with ``StreamDef.counts_esc``, 16 bits, wrapping).
        unix_time_us: the wall clock, us since the Unix epoch (SYSTEM_TIME.time_unix_usec); 0 = unknown.
    """

    rx_messages: int = 0
    rx_lost: int = 0
    rx_bad_data: int = 0
    esc_count: int = 0
    unix_time_us: int = 0


Builder = Callable[[VehicleTelemetry | None, int, StreamInputs], list]


def heartbeat(tel: VehicleTelemetry | None, now_us: int, inputs: StreamInputs | None = None) -> list:
    """HEARTBEAT; before the first snapshot (``tel`` None): MANUAL, disarmed, MAV_STATE_BOOT."""
    if tel is None:
        mode, armed, status = FlightMode.IDLE, False, mavlink.MAV_STATE_BOOT
    else:
        mode, armed, status = tel.flight_mode, tel.armed, tel.system_status
    base = mode.base_mode_flags | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return [mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_PX4, base, mode.custom_mode, status, 3)]


def system_time(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    """SYSTEM_TIME: the wall clock (the endpoint's) and the vehicle's time since boot (simulated time)."""
    return [mavlink.MAVLink_system_time_message(max(0, int(inputs.unix_time_us)), time_boot_ms(tel))]


def sys_status(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    s = mavlink
    sensors = (
        s.MAV_SYS_STATUS_SENSOR_3D_GYRO | s.MAV_SYS_STATUS_SENSOR_3D_ACCEL | s.MAV_SYS_STATUS_SENSOR_3D_MAG
        | s.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | s.MAV_SYS_STATUS_SENSOR_GPS | s.MAV_SYS_STATUS_AHRS
    )
    control = (
        s.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | s.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | s.MAV_SYS_STATUS_SENSOR_YAW_POSITION | s.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | s.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    )
    propulsion = s.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | s.MAV_SYS_STATUS_SENSOR_PROPULSION
    present = sensors | control | propulsion | s.MAV_SYS_STATUS_PREARM_CHECK
    enabled = sensors | s.MAV_SYS_STATUS_PREARM_CHECK | ((control | propulsion) if tel.armed else 0)
    # GEOFENCE: no fence, so never breached. Its health bit alone (not present, not enabled) says so, as
    # ArduPilot does; without it MAVProxy's fence module reports "fence breach" on connecting.
    health = sensors | control | s.MAV_SYS_STATUS_GEOFENCE
    if tel.detected_failure is None:
        health |= propulsion
    if tel.prearm_ok:
        health |= s.MAV_SYS_STATUS_PREARM_CHECK
    received = inputs.rx_messages
    lost = inputs.rx_lost
    drop = clamp_int(10000.0 * lost / (received + lost), 0, 10000) if received + lost else 0
    if tel.battery_remaining == tel.battery_remaining:  # known: the battery sensor is present and enabled
        present |= s.MAV_SYS_STATUS_SENSOR_BATTERY
        enabled |= s.MAV_SYS_STATUS_SENSOR_BATTERY
        if tel.battery_charge_state < mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL:
            health |= s.MAV_SYS_STATUS_SENSOR_BATTERY
    volt_mV, curr_cA, remaining = _battery_units(tel)
    return [mavlink.MAVLink_sys_status_message(
        present, enabled, health, clamp_int(1000.0 * tel.load_fraction, 0, 1000),
        volt_mV, curr_cA, remaining, drop, clamp_int(inputs.rx_bad_data, 0, 65535), 0, 0, 0, 0)]


def _battery_units(tel: VehicleTelemetry) -> tuple[int, int, int]:
    """SYS_STATUS's battery fields: voltage mV (uint16: UINT16_MAX when unknown or above 65.534 V, as an
    800 V pack is), current cA (int16: -1 when unknown or above 327.67 A), remaining % (-1 unknown)."""
    v, a, r = tel.battery_voltage_V, tel.battery_current_A, tel.battery_remaining
    volt = clamp_int(1000.0 * v, 0, 65534) if (v == v and 1000.0 * v <= 65534) else 65535
    curr = clamp_int(100.0 * a, 0, 32767) if (a == a and 100.0 * a <= 32767) else -1
    rem = clamp_int(100.0 * r, 0, 100) if r == r else -1
    return volt, curr, rem


def battery_status(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    """BATTERY_STATUS of the pack (id 0). The pack voltage is split over the cell slots as the message
    says for a battery above 65.534 V (slot i: 65534 mV until the rest is below it; cells 11-14 in
    voltages_ext; unused slots UINT16_MAX in voltages, 0 in voltages_ext);
    current_battery is -1 above 327.67 A (the field's range: the pack current is in NAMED_VALUE_FLOAT BAT_A
    and in ESC_TELEMETRY per motor); consumed charge mAh, energy hJ, remaining %, time remaining s."""
    if tel.battery_remaining != tel.battery_remaining:
        return []
    v_mV = max(0, int(round(1000.0 * tel.battery_voltage_V))) if tel.battery_voltage_V == tel.battery_voltage_V else 0
    slots = []
    for _ in range(14):  # cells 1-10 (voltages), 11-14 (voltages_ext): 14 x 65.534 V carries up to 917 V
        if v_mV > 65534:
            slots.append(65534)
            v_mV -= 65534
        else:
            slots.append(v_mV)
            v_mV = 0
    cells = [v if v > 0 else 65535 for v in slots[:10]]  # unused: UINT16_MAX in voltages, 0 in voltages_ext
    ext = slots[10:]
    _, curr_cA, remaining = _battery_units(tel)
    temp = clamp_int(100.0 * tel.battery_temperature_degC, -32767, 32767, 32767)
    t_left = tel.battery_time_remaining_s
    t_left = clamp_int(t_left, 1, 2**31 - 1) if math.isfinite(t_left) else 0  # 0: not provided (not drawing)
    return [mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LION, temp, cells, curr_cA,
        clamp_int(tel.battery_consumed_mAh, 0, 2**31 - 1), clamp_int(tel.battery_energy_J / 100.0, 0, 2**31 - 1),
        remaining, t_left, tel.battery_charge_state or mavlink.MAV_BATTERY_CHARGE_STATE_UNDEFINED, ext)]


def extended_sys_state(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    return [mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, tel.landed_state)]


def attitude(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    p, q, r = tel.body_rates_rad_s
    return [mavlink.MAVLink_attitude_message(time_boot_ms(tel), tel.roll_rad, tel.pitch_rad, tel.yaw_rad, p, q, r)]


def attitude_quaternion(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    w, x, y, z = tel.attitude_q
    p, q, r = tel.body_rates_rad_s
    return [mavlink.MAVLink_attitude_quaternion_message(time_boot_ms(tel), w, x, y, z, p, q, r, [0.0] * 4)]


def local_position_ned(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    n, e, d = tel.position_ned_m
    vn, ve, vd = tel.velocity_ned_m_s
    return [mavlink.MAVLink_local_position_ned_message(time_boot_ms(tel), n, e, d, vn, ve, vd)]


def global_position_int(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    n, e, d = tel.position_ned_m
    vn, ve, vd = tel.velocity_ned_m_s
    lat, lon, alt = ned_to_global(n, e, d, tel.home_lat_deg, tel.home_lon_deg, tel.home_alt_m)
    return [mavlink.MAVLink_global_position_int_message(
        time_boot_ms(tel), clamp_int(lat * 1e7, *_I32), clamp_int(lon * 1e7, *_I32),
        clamp_int(alt * 1000.0, *_I32), clamp_int(-d * 1000.0, *_I32),
        clamp_int(vn * 100.0, *_I16), clamp_int(ve * 100.0, *_I16), clamp_int(vd * 100.0, *_I16),
        heading_cdeg(tel.yaw_rad))]


def vfr_hud(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    vn, ve, vd = tel.velocity_ned_m_s
    ground_speed = math.hypot(vn, ve)
    heading = clamp_int(math.degrees(tel.yaw_rad) % 360.0, 0, 359) % 360
    throttle = clamp_int(100.0 * tel.throttle_fraction, 0, 100)
    alt = tel.home_alt_m - tel.position_ned_m[2]
    # No airspeed sensor and no wind model: airspeed is reported as the ground speed.
    return [mavlink.MAVLink_vfr_hud_message(ground_speed, ground_speed, heading, throttle, alt, -vd)]


def _esc_fields(tel: VehicleTelemetry, motors: range, count: int) -> list:
    """ESC_TELEMETRY fields of four motors from ``motors.start`` (motors beyond N_MOTORS are zero)."""
    temp, volt, curr, rpm = [], [], [], []
    for i in range(4):
        k = motors.start + i
        if k < N_MOTORS:
            v = tel.motor_voltage_V[k]
            c = tel.motor_current_A[k]
            if c != c and v == v and v > 0.0:
                c = tel.motor_power_W[k] / v
            temp.append(clamp_int(tel.motor_temperature_degC[k], 0, 255))
            volt.append(clamp_int(v * 100.0, 0, 65534))  # 65535 would read as unknown: an 800 V bus saturates
            curr.append(clamp_int(c * 100.0, 0, 65535))
            rpm.append(clamp_int(abs(tel.rotor_speed_rad_s[k]) * 60.0 / (2.0 * math.pi), 0, 65535))
        else:
            temp.append(0)
            volt.append(0)
            curr.append(0)
            rpm.append(0)
    return [temp, volt, curr, [0] * 4, rpm, [count] * 4]


def esc_telemetry_1_to_4(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    return [mavlink.MAVLink_esc_telemetry_1_to_4_message(*_esc_fields(tel, range(0, 4), inputs.esc_count))]


def esc_telemetry_5_to_8(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    return [mavlink.MAVLink_esc_telemetry_5_to_8_message(*_esc_fields(tel, range(4, 8), inputs.esc_count))]


def named_value_floats(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    """MOTk_PWR (W), FD_PWR (remaining power fraction of the detected failure, 1 without one) and, when
    the controller has them, the MPC references REF_VZ, REF_Q, REF_P, REF_R."""
    t = time_boot_ms(tel)
    out = [mavlink.MAVLink_named_value_float_message(t, f"MOT{k + 1}_PWR".encode(), float32_or_nan(p))
           for k, p in enumerate(tel.motor_power_W)]
    fraction = 1.0 if tel.detected_failure is None else tel.detected_failure.remaining_power_fraction
    out.append(mavlink.MAVLink_named_value_float_message(t, b"FD_PWR", fraction))
    if tel.mpc_references is not None:
        for name, v in zip((b"REF_VZ", b"REF_Q", b"REF_P", b"REF_R"), tel.mpc_references, strict=True):
            out.append(mavlink.MAVLink_named_value_float_message(t, name, float32_or_nan(v)))
    if tel.battery_remaining == tel.battery_remaining:  # the pack, in units MAVLink's battery fields cannot carry
        out.append(mavlink.MAVLink_named_value_float_message(t, b"BAT_V", float32_or_nan(tel.battery_voltage_V)))
        out.append(mavlink.MAVLink_named_value_float_message(t, b"BAT_A", float32_or_nan(tel.battery_current_A)))
        out.append(mavlink.MAVLink_named_value_float_message(t, b"BAT_WH",
                                                             float32_or_nan(tel.battery_energy_J / 3600.0)))
        out.append(mavlink.MAVLink_named_value_float_message(t, b"BAT_MIN", float32_or_nan(
            tel.battery_time_remaining_s / 60.0)))
    return out


def named_value_ints(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    """MOT_PLIM (bit k: motor k+1 power-limited) and FD_MOTOR (detected failed motor, 0 none)."""
    t = time_boot_ms(tel)
    mask = sum(1 << k for k, limited in enumerate(tel.motor_power_limited) if limited)
    motor = 0 if tel.detected_failure is None else tel.detected_failure.motor
    return [mavlink.MAVLink_named_value_int_message(t, b"MOT_PLIM", mask),
            mavlink.MAVLink_named_value_int_message(t, b"FD_MOTOR", motor)]


def home_position(tel: VehicleTelemetry, now_us: int, inputs: StreamInputs) -> list:
    return [mavlink.MAVLink_home_position_message(
        clamp_int(tel.home_lat_deg * 1e7, *_I32), clamp_int(tel.home_lon_deg * 1e7, *_I32),
        clamp_int(tel.home_alt_m * 1000.0, *_I32), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        tel.time_usec)]


# ---------------------------------------------------------------------------- the table
@dataclass(frozen=True)
class StreamDef:
    """One stream: its message id, its rate (parameter ``rate_param`` in Hz, or ``fixed_hz`` if that is
    None), its builder, and whether each message it builds takes the next ESC telemetry count."""

    msg_id: int
    rate_param: str | None  # None: fixed_hz
    fixed_hz: float
    build: Builder
    counts_esc: bool = False


STREAMS: tuple[StreamDef, ...] = (
    StreamDef(mavlink.MAVLINK_MSG_ID_HEARTBEAT, None, 1.0, heartbeat),
    # BATTERY_STATUS before SYS_STATUS: a client that takes the battery from SYS_STATUS until it has heard a
    # BATTERY_STATUS (MAVSDK) hears it first.
    StreamDef(mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, "GCS_RATE_BAT", 0.0, battery_status),
    StreamDef(mavlink.MAVLINK_MSG_ID_SYS_STATUS, "GCS_RATE_STATUS", 0.0, sys_status),
    StreamDef(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "GCS_RATE_STATUS", 0.0, extended_sys_state),
    StreamDef(mavlink.MAVLINK_MSG_ID_ATTITUDE, "GCS_RATE_ATT", 0.0, attitude),
    StreamDef(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, "GCS_RATE_ATT", 0.0, attitude_quaternion),
    StreamDef(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "GCS_RATE_POS", 0.0, local_position_ned),
    StreamDef(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, "GCS_RATE_POS", 0.0, global_position_int),
    StreamDef(mavlink.MAVLINK_MSG_ID_VFR_HUD, "GCS_RATE_HUD", 0.0, vfr_hud),
    StreamDef(mavlink.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4, "GCS_RATE_ESC", 0.0, esc_telemetry_1_to_4, True),
    StreamDef(mavlink.MAVLINK_MSG_ID_ESC_TELEMETRY_5_TO_8, "GCS_RATE_ESC", 0.0, esc_telemetry_5_to_8, True),
    StreamDef(mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, "GCS_RATE_ESC", 0.0, named_value_floats),
    StreamDef(mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT, "GCS_RATE_ESC", 0.0, named_value_ints),
    StreamDef(mavlink.MAVLINK_MSG_ID_HOME_POSITION, "GCS_RATE_HOME", 0.0, home_position),
    StreamDef(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, None, 1.0, system_time),
)
"""Every stream, in the order the messages of one poll are sent."""
