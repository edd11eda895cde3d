"""A recorded flight as time series, and the paper's metrics of it (python -m gcs_tools report/plot FILE.tlog).

Time base: simulated time in seconds, from the ``time_boot_ms`` the autopilot stamps on ATTITUDE,
LOCAL_POSITION_NED and NAMED_VALUE_* (docs/gcs.md §4: it is sim time). Messages without a time field
(ESC_TELEMETRY, STATUSTEXT, HEARTBEAT, EXTENDED_SYS_STATE) take the last time seen before them (they are
sent within a few ms of the timed ones). A jump back in time (the autopilot restarted) starts a new
session; the flight is the last session in the file.

The state on the position samples, ``x`` (K, 18) in the paper's Table 3 order (same columns as the
controller's design vector, so evtol/plots.py draws it):

- x1..x3 body velocities (lateral, longitudinal, vertical up, m/s): LOCAL_POSITION_NED's NED velocity
  rotated into the body with ATTITUDE_QUATERNION (linearly interpolated to the position time and
  normalized): v_B = R_NB^T v_N; Vx = v_B right, Vy = v_B forward, Vz = -v_B down;
- x4..x6 pitch rate q, roll rate p, yaw rate r (rad/s, FRD; x6 is the paper's minus yaw rate in its
  axes), x7..x9 roll, pitch, yaw (rad): ATTITUDE interpolated to the position time;
- x10..x12 east, north, up (m) from LOCAL_POSITION_NED;
- x13..x18 rotor speeds (rad/s) from ESC_TELEMETRY rpm (1 rpm = 0.105 rad/s resolution), interpolated.

Motor powers (W) keep their own time base (NAMED_VALUE_FLOAT MOT1_PWR..MOT6_PWR), as do rotor speeds
(``esc_t_s``, ``rotor_speed_rad_s``) for the rotor-speed figure.

Metrics (``flight_metrics``) follow ``sitl.harness.metrics`` (Table 5): RMSE with zero references of x1..x6
over the window (speeds m/s, rates deg/s) and their sum, peak motor power in % of hover power and which
motor, max |Vx|, |Vy|, |Vz|, altitude loss = altitude at the window start - lowest altitude in it.
They are computed from the telemetry samples (50 Hz by default), not the 1 kHz control loop: for the
slow transients of a hover they agree with the in-process numbers to a few per cent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from evtol.frames import (
    N_DESIGN_STATES,
    X_DX,
    X_DY,
    X_DZ,
    X_PITCH_RATE,
    X_ROTOR,
    X_VX,
    X_VY,
    X_VZ,
    X_YAW,
    X_YAW_RATE,
)
from evtol.metrics import table5_rmse
from gcs_tools.link import StatusTextAssembler, mavlink
from gcs_tools.telemetry import N_MOTORS, RPM_TO_RAD_S, quat_to_dcm
from gcs_tools.tlog import TlogRecord, TlogStats, read_tlog

__all__ = ["FlightLog", "FlightEvent", "load_flight", "build_flight", "flight_metrics", "flight_energy",
           "FlightLogError"]

_SESSION_RESET_S = 1.0
_TEXT_MARGIN_S = 0.05
MOTOR_TAGS = ("FR", "FL", "MR", "ML", "RR", "RL")


class FlightLogError(Exception):
    """The log does not hold what is needed (one-line message)."""


@dataclass(frozen=True)
class FlightEvent:
    """Something that happened at sim time ``t_s``: a STATUSTEXT, or a detector finding."""

    t_s: float
    kind: str  # "text" | "detected" | "cleared" | "mode" | "armed" | "landed"
    text: str
    severity: int | None = None


@dataclass
class FlightLog:
    """Time series of a recorded flight (shapes in the module docstring); see ``build_flight``."""

    t_s: np.ndarray
    x: np.ndarray
    vel_ned_m_s: np.ndarray
    esc_t_s: np.ndarray
    rotor_speed_rad_s: np.ndarray
    power_t_s: np.ndarray
    motor_power_W: np.ndarray
    events: list[FlightEvent] = field(default_factory=list)
    stats: TlogStats | None = None
    sessions: int = 1
    message_counts: dict[str, int] = field(default_factory=dict)
    #: The MPC's references (NAMED_VALUE_FLOAT REF_*): times (R,) and (R, 4) = vz m/s, q, p, r rad/s.
    ref_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    refs: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    #: The pack (NAMED_VALUE_FLOAT BAT_V, BAT_A, BAT_WH, BAT_MIN): times (B,) and (B, 4) = voltage V,
    #: current A, energy used Wh, hover endurance left min (inf when not drawing power).
    bat_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    battery: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.t_s.size else 0.0

    def first_detection(self) -> FlightEvent | None:
        return next((e for e in self.events if e.kind == "detected"), None)


_REF_NAMES = ("REF_VZ", "REF_Q", "REF_P", "REF_R")
_BAT_NAMES = ("BAT_V", "BAT_A", "BAT_WH", "BAT_MIN")


class _Builder:
    def __init__(self) -> None:
        self.reset()
        self.sessions = 0
        self.counts: dict[str, int] = {}

    def reset(self) -> None:
        self.t = math.nan
        self.pos: list[tuple] = []  # (t, n, e, d, vn, ve, vd)
        self.att: list[tuple] = []  # (t, roll, pitch, yaw, p, q, r)
        self.quat: list[tuple] = []  # (t, w, x, y, z)
        self.esc: list[tuple] = []  # (t, n1..n6)
        self.pwr: list[tuple] = []  # (t, p1..p6)
        self.refs: list[tuple] = []  # (t, vz_ref, q_ref, p_ref, r_ref): the MPC's eq. (15) references
        self.ref_now: dict[str, float] = {}
        self.bat: list[tuple] = []  # (t, V, A, Wh used, endurance min)
        self.bat_now: dict[str, float] = {}
        self.n_now = [math.nan] * N_MOTORS
        self.p_now: dict[int, float] = {}
        self.p_time = math.nan
        self.events: list[FlightEvent] = []
        self.texts = StatusTextAssembler()
        self.last_mode: tuple | None = None
        self.last_fd = 0
        self.last_landed: int | None = None

    def time(self, ms: int) -> None:
        t = ms / 1000.0
        if not math.isnan(self.t) and t < self.t - _SESSION_RESET_S:
            self.reset()
            self.sessions += 1
        self.t = t

    def add(self, m) -> None:
        ty = m.get_type()
        self.counts[ty] = self.counts.get(ty, 0) + 1
        if hasattr(m, "time_boot_ms"):
            self.time(m.time_boot_ms)
        if ty == "LOCAL_POSITION_NED":
            self.pos.append((self.t, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif ty == "ATTITUDE":
            self.att.append((self.t, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed))
        elif ty == "ATTITUDE_QUATERNION":
            self.quat.append((self.t, m.q1, m.q2, m.q3, m.q4))
        elif ty == "ESC_TELEMETRY_1_TO_4":
            for i in range(4):
                self.n_now[i] = m.rpm[i] * RPM_TO_RAD_S
        elif ty == "ESC_TELEMETRY_5_TO_8":
            for i in range(N_MOTORS - 4):
                self.n_now[4 + i] = m.rpm[i] * RPM_TO_RAD_S
            if not math.isnan(self.t):
                self.esc.append((self.t, *self.n_now))
        elif ty == "NAMED_VALUE_FLOAT":
            self._named_float(m)
        elif ty == "NAMED_VALUE_INT" and m.name == "FD_MOTOR":
            motor = int(m.value)
            if motor != self.last_fd:
                kind = "detected" if motor else "cleared"
                self.events.append(FlightEvent(self.t, kind, f"detector: motor {motor}" if motor else "detector: none"))
                self.last_fd = motor
        elif ty == "STATUSTEXT":
            text = self.texts.feed(m.get_srcSystem(), getattr(m, "id", 0), getattr(m, "chunk_seq", 0), m.text)
            if text is not None:
                self.events.append(FlightEvent(self.t, "text", text, m.severity))
        elif ty == "HEARTBEAT" and m.type != mavlink.MAV_TYPE_GCS:
            mode = (mavutil.mode_string_v10(m), bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
            if mode != self.last_mode:
                self.events.append(FlightEvent(self.t, "mode", f"mode {mode[0]}, {'armed' if mode[1] else 'disarmed'}"))
                self.last_mode = mode

    def _named_float(self, m) -> None:
        name = m.name
        if name in _REF_NAMES:
            self.ref_now[name] = float(m.value)
            if len(self.ref_now) == len(_REF_NAMES) and not math.isnan(self.t):
                self.refs.append((self.t, *(self.ref_now[n] for n in _REF_NAMES)))
                self.ref_now = {}
            return
        if name in _BAT_NAMES:
            self.bat_now[name] = float(m.value)
            if len(self.bat_now) == len(_BAT_NAMES) and not math.isnan(self.t):
                self.bat.append((self.t, *(self.bat_now[n] for n in _BAT_NAMES)))
                self.bat_now = {}
            return
        if not (name.startswith("MOT") and name.endswith("_PWR") and name[3:-4].isdigit()):
            return
        k = int(name[3:-4])
        if not 1 <= k <= N_MOTORS:
            return
        if self.p_now and self.t != self.p_time:
            self._flush_power()
        self.p_time = self.t
        self.p_now[k] = float(m.value)
        if len(self.p_now) == N_MOTORS:
            self._flush_power()

    def _flush_power(self) -> None:
        if len(self.p_now) == N_MOTORS and not math.isnan(self.p_time):
            self.pwr.append((self.p_time, *(self.p_now[k] for k in range(1, N_MOTORS + 1))))
        self.p_now = {}


def _interp(t: np.ndarray, tp: np.ndarray, yp: np.ndarray) -> np.ndarray:
    """Columns of yp (M, C) at times t (K,), linear; NaN when there are no samples."""
    if tp.size == 0:
        return np.full((t.size, yp.shape[1] if yp.ndim == 2 else 1), np.nan)
    order = np.argsort(tp, kind="stable")
    tp, yp = tp[order], yp[order]
    return np.column_stack([np.interp(t, tp, yp[:, c]) for c in range(yp.shape[1])])


def build_flight(records: list[TlogRecord], stats: TlogStats | None = None) -> FlightLog:
    """Time series of the last session in ``records`` (see the module docstring)."""
    b = _Builder()
    for r in records:
        b.add(r.msg)
    if not b.pos:
        raise FlightLogError("no LOCAL_POSITION_NED in the log: nothing to analyse")
    pos = np.array(b.pos, float)
    t = pos[:, 0]
    K = t.size
    x = np.full((K, N_DESIGN_STATES), np.nan)
    vel_ned = pos[:, 4:7]
    att = np.array(b.att, float).reshape(-1, 7)
    quat = np.array(b.quat, float).reshape(-1, 5)
    if quat.shape[0]:
        q = _interp(t, quat[:, 0], quat[:, 1:5])
    elif att.shape[0]:
        eul = _interp(t, att[:, 0], np.unwrap(att[:, 1:4], axis=0))
        q = np.array([_euler_q(*e) for e in eul])
    else:
        raise FlightLogError("no ATTITUDE or ATTITUDE_QUATERNION in the log: body velocities need the attitude")
    for k in range(K):
        v_B = quat_to_dcm(q[k]).T @ vel_ned[k]
        x[k, X_VX], x[k, X_VY], x[k, X_VZ] = v_B[1], v_B[0], -v_B[2]
    if att.shape[0]:
        a = _interp(t, att[:, 0], np.column_stack([att[:, 5], att[:, 4], att[:, 6], att[:, 1], att[:, 2],
                                                    np.unwrap(att[:, 3])]))
        x[:, X_PITCH_RATE:X_YAW + 1] = a
    x[:, X_DX], x[:, X_DY], x[:, X_DZ] = pos[:, 2], pos[:, 1], -pos[:, 3]
    esc = np.array(b.esc, float).reshape(-1, 1 + N_MOTORS)
    if esc.shape[0]:
        x[:, X_ROTOR] = _interp(t, esc[:, 0], esc[:, 1:])
    b._flush_power()
    pwr = np.array(b.pwr, float).reshape(-1, 1 + N_MOTORS)
    refs = np.array(b.refs, float).reshape(-1, 5)
    bat = np.array(b.bat, float).reshape(-1, 5)
    return FlightLog(t_s=t, x=x, vel_ned_m_s=vel_ned, esc_t_s=esc[:, 0], rotor_speed_rad_s=esc[:, 1:],
                     power_t_s=pwr[:, 0], motor_power_W=pwr[:, 1:], events=b.events, stats=stats,
                     sessions=b.sessions + 1, message_counts=dict(b.counts), ref_t_s=refs[:, 0], refs=refs[:, 1:],
                     bat_t_s=bat[:, 0], battery=bat[:, 1:])


def _euler_q(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy])


def load_flight(path: str | Path) -> FlightLog:
    """Read a tlog and build its time series (FlightLogError when it holds no flight)."""
    p = Path(path)
    if not p.is_file():
        raise FlightLogError(f"{p}: no such file")
    records, stats = read_tlog(p)
    if not records:
        raise FlightLogError(f"{p}: no MAVLink records (is it a .tlog?)")
    return build_flight(records, stats)


def _window(t: np.ndarray, t_from: float | None, t_to: float | None) -> np.ndarray:
    lo = -math.inf if t_from is None else t_from
    hi = math.inf if t_to is None else t_to
    return (t >= lo) & (t <= hi)


def flight_metrics(log: FlightLog, hover_power_W: float, t_from: float | None = None,
                   t_to: float | None = None) -> dict:
    """The paper's Table 5 metrics of the window [t_from, t_to] (sim seconds; None = open), JSON-able.

    Keys follow ``sitl.harness.metrics``: rmse {vx_m_s, vy_m_s, vz_m_s, pitch_rate_deg_s, roll_rate_deg_s,
    yaw_rate_deg_s, sum}, peak_motor_power_pct (of ``hover_power_W``), peak_power_motor (1..6),
    max_abs_vx/vy/vz_m_s, altitude_loss_m; plus the window, sample counts and rates actually used.
    """
    if not (math.isfinite(hover_power_W) and hover_power_W > 0):
        raise FlightLogError(f"hover power must be > 0 W, got {hover_power_W}")
    sel = _window(log.t_s, t_from, t_to)
    if sel.sum() < 2:
        raise FlightLogError(f"fewer than 2 position samples in the window [{t_from}, {t_to}] s "
                             f"(the log covers {log.t_s[0]:.3f} .. {log.t_s[-1]:.3f} s)")
    x = log.x[sel]
    t = log.t_s[sel]
    if np.isnan(x[:, X_VX:X_YAW_RATE + 1]).any():
        raise FlightLogError("the window has samples without attitude or rates")

    rmse = table5_rmse(x)
    psel = _window(log.power_t_s, t_from, t_to)
    if psel.any():
        pct = 100.0 * log.motor_power_W[psel] / hover_power_W
        i, j = np.unravel_index(np.nanargmax(pct), pct.shape)
        peak, peak_motor = float(pct[i, j]), int(j) + 1
    else:
        peak, peak_motor = math.nan, 0
    alt = x[:, X_DZ]
    det = [e for e in log.events if e.kind == "detected" and t[0] <= e.t_s <= t[-1]]
    dt = np.diff(t)
    return {
        "window_s": [float(t[0]), float(t[-1])],
        "samples": int(sel.sum()),
        "sample_rate_hz": float(1.0 / np.median(dt)) if dt.size and np.median(dt) > 0 else math.nan,
        "rmse": rmse,
        "peak_motor_power_pct": peak,
        "peak_power_motor": peak_motor,
        "peak_power_motor_tag": MOTOR_TAGS[peak_motor - 1] if peak_motor else "",
        "hover_power_W": float(hover_power_W),
        "max_abs_vx_m_s": float(np.max(np.abs(x[:, X_VX]))),
        "max_abs_vy_m_s": float(np.max(np.abs(x[:, X_VY]))),
        "max_abs_vz_m_s": float(np.max(np.abs(x[:, X_VZ]))),
        "altitude_start_m": float(alt[0]),
        "altitude_loss_m": float(max(0.0, alt[0] - alt.min())),
        "final_altitude_error_m": float(alt[-1] - alt[0]),
        "detected_at_s": det[0].t_s if det else None,
        # texts carry the last time seen before them: allow one telemetry period before the window
        "failure_texts": [e.text for e in log.events if e.kind == "text" and "lost power" in e.text
                          and t[0] - _TEXT_MARGIN_S <= e.t_s <= t[-1]],
        "energy": flight_energy(log, float(t[0]), float(t[-1]), det[0].t_s if det else None),
    }


#: Seconds of telemetry averaged for the power before the failure (just before it) and after it (the window's end).
ENERGY_AVERAGE_S = 2.0


def flight_energy(log: FlightLog, t0_s: float, t1_s: float, t_fail_s: float | None) -> dict | None:
    """Energy and hover endurance over [t0_s, t1_s] from the pack's telemetry (BAT_*), like
    ``sitl.metrics.energy_metrics``: energy used in the window (Wh); the electrical power (V I, kW) over the
    ``ENERGY_AVERAGE_S`` before the failure ``t_fail_s`` (None: the window's first seconds) and over the window's
    last ``ENERGY_AVERAGE_S``; the hover endurance the autopilot reported at the failure and at the window's end
    (min); the endurance the failure cost = endurance at the failure - time since - endurance at the end.
    None when the log has no battery telemetry in the window."""
    sel = _window(log.bat_t_s, t0_s, t1_s)
    if sel.sum() < 2:
        return None
    tb, b = log.bat_t_s[sel], log.battery[sel]
    power_kW = b[:, 0] * b[:, 1] / 1000.0
    t_before = t_fail_s if t_fail_s is not None else float(tb[0]) + ENERGY_AVERAGE_S
    pre = (tb >= t_before - ENERGY_AVERAGE_S) & (tb < t_before)
    post = tb > float(tb[-1]) - ENERGY_AVERAGE_S
    i_fail = int(np.searchsorted(tb, t_before, side="left")) - 1 if t_fail_s is not None else 0
    i_fail = max(i_fail, 0)

    def finite(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    end_before, end_after = finite(b[i_fail, 3]), finite(b[-1, 3])
    lost = (end_before - (tb[-1] - tb[i_fail]) / 60.0 - end_after
            if end_before is not None and end_after is not None else None)
    p_before = float(np.mean(power_kW[pre])) if pre.any() else None
    p_after = float(np.mean(power_kW[post]))
    return {"energy_used_Wh": float(b[-1, 2] - b[0, 2]),
            "power_before_kW": p_before, "power_after_kW": p_after,
            "power_increase_pct": 100.0 * (p_after / p_before - 1.0) if p_before else None,
            "endurance_before_min": end_before, "endurance_after_min": end_after,
            "endurance_lost_min": float(lost) if lost is not None else None,
            "at_failure_s": float(tb[i_fail]) if t_fail_s is not None else None}
