"""The vehicle as the ground station sees it: latest values from the autopilot's MAVLink stream.

``TelemetryState.update(msg)`` folds one message in (pure: no sockets, no clocks). What each field comes
from (see docs/gcs.md §4 for what the autopilot sends):

=====================  ==========================================  ==========================
field                  message                                     units / frame
=====================  ==========================================  ==========================
time_s                 time_boot_ms of the last timed message      s, simulated time
mode, armed, status    HEARTBEAT (PX4 custom mode, armed bit)      pymavlink PX4 name
landed_state           EXTENDED_SYS_STATE                          MAV_LANDED_STATE
position_ned_m         LOCAL_POSITION_NED x, y, z                  m, NED from home
velocity_ned_m_s       LOCAL_POSITION_NED vx, vy, vz               m/s, NED
euler_rad, rates       ATTITUDE roll, pitch, yaw, p, q, r          rad, rad/s, FRD body
q_NB                   ATTITUDE_QUATERNION (w, x, y, z)            body FRD -> NED, Hamilton
rotor_speed_rad_s      ESC_TELEMETRY_1_TO_4 / 5_TO_8 rpm           rad/s (1 rpm resolution)
motor_power_W          NAMED_VALUE_FLOAT MOT1_PWR .. MOT6_PWR      W (shaft power I_p u n)
detected_*             NAMED_VALUE_INT FD_MOTOR, FLOAT FD_PWR      motor 1..6 (0 none), fraction
battery_voltage_V ..   NAMED_VALUE_FLOAT BAT_V, BAT_A, BAT_WH,     V, A, Wh used, min of hover
                       BAT_MIN
battery_remaining_pct  BATTERY_STATUS battery_remaining, charge_state  %, MAV_BATTERY_CHARGE_STATE
endurance_at_failure   BAT_MIN when FD_MOTOR turns 0 -> non-zero   min (hover endurance then)
last_text              STATUSTEXT (reassembled by the link)        text
=====================  ==========================================  ==========================

Body velocities in the paper's axes (Table 3: x1 lateral Vx = v_B right, x2 longitudinal Vy = v_B forward,
x3 vertical Vz = up) are the NED velocity rotated into the body with q_NB: v_B = R_NB^T v_N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink import mavutil

from evtol.messages import N_ROTORS
from gcs_tools.link import landed_state_name, mavlink

__all__ = ["N_MOTORS", "TelemetryState", "body_velocity_paper", "quat_to_dcm", "CSV_COLUMNS", "csv_row"]

N_MOTORS = N_ROTORS  # the rotor count of evtol.messages
RPM_TO_RAD_S = 2.0 * math.pi / 60.0
_TIMED = ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "NAMED_VALUE_FLOAT",
          "NAMED_VALUE_INT")


_BATTERY_NAMES = {"BAT_V": "battery_voltage_V", "BAT_A": "battery_current_A", "BAT_WH": "battery_energy_used_Wh",
                  "BAT_MIN": "battery_endurance_min"}


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """R_NB (3, 3) from the Hamilton quaternion q_NB = (w, x, y, z), normalized here."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def body_velocity_paper(v_N: np.ndarray, q_NB: np.ndarray) -> np.ndarray:
    """(Vx lateral, Vy longitudinal, Vz vertical up) in m/s, the paper's x1..x3, from the NED velocity
    (3,) and q_NB (4,). v_B = R_NB^T v_N (FRD); Vx = v_B[1], Vy = v_B[0], Vz = -v_B[2]."""
    v_B = quat_to_dcm(q_NB).T @ np.asarray(v_N, float)
    return np.array([v_B[1], v_B[0], -v_B[2]])


@dataclass
class TelemetryState:
    """Latest known values; None / NaN until the message that carries them has arrived."""

    time_s: float = math.nan
    heartbeats: int = 0
    mode: str = "?"
    custom_mode: int | None = None
    armed: bool | None = None
    system_status: int | None = None
    landed_state: int | None = None
    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] | None = None
    euler_rad: tuple[float, float, float] | None = None
    rates_rad_s: tuple[float, float, float] | None = None
    q_NB: tuple[float, float, float, float] | None = None
    rotor_speed_rad_s: list[float] = field(default_factory=lambda: [math.nan] * N_MOTORS)
    motor_power_W: list[float] = field(default_factory=lambda: [math.nan] * N_MOTORS)
    power_limited_mask: int | None = None
    detected_motor: int | None = None
    detected_power_fraction: float | None = None
    relative_alt_m: float | None = None
    battery_voltage_V: float = math.nan
    battery_current_A: float = math.nan
    battery_energy_used_Wh: float = math.nan
    battery_endurance_min: float = math.nan
    battery_remaining_pct: int | None = None
    battery_charge_state: int | None = None
    #: Hover endurance (min) when the detector first named a motor, and the sim time then.
    endurance_at_failure_min: float | None = None
    failure_detected_at_s: float | None = None
    last_text: str = ""
    last_text_severity: int | None = None
    counts: dict[str, int] = field(default_factory=dict)

    def update(self, m) -> None:
        """Fold one pymavlink message in (unknown types are only counted)."""
        t = m.get_type()
        self.counts[t] = self.counts.get(t, 0) + 1
        if t in _TIMED:
            self.time_s = m.time_boot_ms / 1000.0
        if t == "HEARTBEAT":
            if m.type == mavlink.MAV_TYPE_GCS:
                return
            self.heartbeats += 1
            self.mode = mavutil.mode_string_v10(m)
            self.custom_mode = m.custom_mode
            self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.system_status = m.system_status
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = m.landed_state
        elif t == "LOCAL_POSITION_NED":
            self.position_ned_m = (m.x, m.y, m.z)
            self.velocity_ned_m_s = (m.vx, m.vy, m.vz)
        elif t == "GLOBAL_POSITION_INT":
            self.relative_alt_m = m.relative_alt / 1000.0
        elif t == "ATTITUDE":
            self.euler_rad = (m.roll, m.pitch, m.yaw)
            self.rates_rad_s = (m.rollspeed, m.pitchspeed, m.yawspeed)
        elif t == "ATTITUDE_QUATERNION":
            self.q_NB = (m.q1, m.q2, m.q3, m.q4)
        elif t == "ESC_TELEMETRY_1_TO_4":
            for i in range(4):
                self.rotor_speed_rad_s[i] = m.rpm[i] * RPM_TO_RAD_S
        elif t == "ESC_TELEMETRY_5_TO_8":
            for i in range(N_MOTORS - 4):
                self.rotor_speed_rad_s[4 + i] = m.rpm[i] * RPM_TO_RAD_S
        elif t == "NAMED_VALUE_FLOAT":
            name = m.name
            if name.startswith("MOT") and name.endswith("_PWR") and name[3:-4].isdigit():
                k = int(name[3:-4])
                if 1 <= k <= N_MOTORS:
                    self.motor_power_W[k - 1] = float(m.value)
            elif name == "FD_PWR":
                self.detected_power_fraction = float(m.value)
            elif name in _BATTERY_NAMES:
                setattr(self, _BATTERY_NAMES[name], float(m.value))
        elif t == "NAMED_VALUE_INT":
            if m.name == "FD_MOTOR":
                seen_none, self.detected_motor = self.detected_motor == 0, int(m.value)
                # Only a change seen from "none": connecting after the failure gives no endurance "at" it.
                if self.detected_motor and seen_none and self.failure_detected_at_s is None:
                    self.failure_detected_at_s = self.time_s
                    e = self.battery_endurance_min
                    self.endurance_at_failure_min = e if math.isfinite(e) else None
            elif m.name == "MOT_PLIM":
                self.power_limited_mask = int(m.value)
        elif t == "BATTERY_STATUS" and m.id == 0:
            self.battery_remaining_pct = None if m.battery_remaining < 0 else int(m.battery_remaining)
            self.battery_charge_state = int(m.charge_state)

    def note_text(self, severity: int, text: str) -> None:
        """Remember the last (reassembled) STATUSTEXT."""
        self.last_text, self.last_text_severity = text, severity

    # ---------------------------------------------------------------- derived values
    @property
    def altitude_m(self) -> float | None:
        """Height above home, m (up = -down of LOCAL_POSITION_NED; GLOBAL_POSITION_INT as fallback)."""
        if self.position_ned_m is not None:
            return -self.position_ned_m[2]
        return self.relative_alt_m

    @property
    def landed(self) -> str:
        return landed_state_name(self.landed_state)

    @property
    def body_velocity(self) -> np.ndarray | None:
        """Paper axes (Vx lateral, Vy longitudinal, Vz up), m/s, or None before position and attitude."""
        if self.velocity_ned_m_s is None:
            return None
        q = self.q_NB
        if q is None and self.euler_rad is not None:
            q = _euler_to_quat(*self.euler_rad)
        if q is None:
            return None
        return body_velocity_paper(np.array(self.velocity_ned_m_s), np.array(q))

    @property
    def failure(self) -> tuple[int, float] | None:
        """(motor, remaining power fraction) the detector reports, or None."""
        if not self.detected_motor:
            return None
        frac = self.detected_power_fraction if self.detected_power_fraction is not None else math.nan
        return self.detected_motor, frac


def _euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


CSV_COLUMNS = (
    ["time_s", "north_m", "east_m", "down_m", "alt_m", "vn_m_s", "ve_m_s", "vd_m_s",
     "vx_lateral_m_s", "vy_longitudinal_m_s", "vz_up_m_s", "roll_deg", "pitch_deg", "yaw_deg",
     "roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"]
    + [f"n{i}_rad_s" for i in range(1, N_MOTORS + 1)]
    + [f"p{i}_W" for i in range(1, N_MOTORS + 1)]
    + ["mode", "armed", "landed_state", "failure_motor", "failure_power_fraction"]
)
"""Columns of the flat telemetry CSV (one row per LOCAL_POSITION_NED): sim time, NED position and
velocity, body velocities in the paper's axes, Euler angles and body rates (deg, deg/s: p roll, q pitch,
r yaw), rotor speeds (rad/s), motor powers (W), PX4 mode name, armed (0/1), landed state name, the
detector's motor (0 = none) and remaining power fraction."""


def _fmt(x: float | None, nd: int = 6) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return f"{x:.{nd}g}"


def csv_row(s: TelemetryState) -> list[str]:
    """One CSV row (strings, CSV_COLUMNS order) from the current state; unknown values are empty."""
    pos = s.position_ned_m or (None, None, None)
    vel = s.velocity_ned_m_s or (None, None, None)
    vb = s.body_velocity
    vb = (None, None, None) if vb is None else tuple(float(v) for v in vb)
    eul = tuple(math.degrees(a) for a in s.euler_rad) if s.euler_rad else (None, None, None)
    rates = s.rates_rad_s
    rr = (math.degrees(rates[0]), math.degrees(rates[1]), math.degrees(rates[2])) if rates else (None,) * 3
    row = [_fmt(s.time_s, 9), *(_fmt(v) for v in pos), _fmt(s.altitude_m), *(_fmt(v) for v in vel),
           *(_fmt(v) for v in vb), *(_fmt(v) for v in eul), *(_fmt(v) for v in rr)]
    row += [_fmt(v) for v in s.rotor_speed_rad_s] + [_fmt(v) for v in s.motor_power_W]
    row += [s.mode, "" if s.armed is None else str(int(s.armed)), s.landed,
            "" if s.detected_motor is None else str(s.detected_motor), _fmt(s.detected_power_fraction)]
    return row
