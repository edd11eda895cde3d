"""A live terminal view of the vehicle (python -m gcs_tools watch).

``render(state, ...)`` is pure: it turns a ``TelemetryState`` into the lines of one frame. ``watch`` polls
the link and redraws a few times a second: on a terminal with an ANSI clear-and-home, otherwise (a pipe,
a file, a test) frame after frame separated by a blank line, so the output stays readable. ``--once``
waits (bounded) until the frame has its main fields and prints it once.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import TextIO

from gcs_tools.commands import Session, ToolError
from gcs_tools.flightlog import MOTOR_TAGS
from gcs_tools.link import LinkStats, SequenceCounter, mavlink, severity_name
from gcs_tools.telemetry import N_MOTORS, TelemetryState

__all__ = ["render", "watch", "frame_ready", "battery_line"]

CLEAR = "\x1b[H\x1b[2J"
_STATUS = {v: e.name.removeprefix("MAV_STATE_") for v, e in mavlink.enums["MAV_STATE"].items()}


def _f(x: float | None, fmt: str) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, fmt)


def frame_ready(s: TelemetryState) -> bool:
    """The frame has mode, landed state, position, attitude and all rotor speeds, and, once the vehicle has
    shown it has a pack (BAT_V at the ESC rate), the pack's BATTERY_STATUS (1 Hz) too."""
    battery_ok = s.battery_remaining_pct is not None or math.isnan(s.battery_voltage_V)
    return (s.heartbeats > 0 and s.landed_state is not None and s.position_ned_m is not None
            and s.rates_rad_s is not None and not any(math.isnan(n) for n in s.rotor_speed_rad_s) and battery_ok)


def render(s: TelemetryState, hover_power_W: float | None = None, link: LinkStats | None = None,
           seq: SequenceCounter | None = None, title: str = "") -> list[str]:
    """The lines of one frame (no ANSI codes)."""
    armed = "?" if s.armed is None else ("ARMED" if s.armed else "disarmed")
    status = _STATUS.get(s.system_status, "?") if s.system_status is not None else "?"
    lines = [title or "eVTOL ground station",
             f"t {_f(s.time_s, '9.3f')} s   mode {s.mode}   {armed}   landed {s.landed}   status {status}"]
    alt = s.altitude_m
    vel = s.velocity_ned_m_s
    vb = s.body_velocity
    lines.append(f"altitude {_f(alt, '8.3f')} m   NED velocity "
                 + ("-" if vel is None else f"N {vel[0]:+.3f} E {vel[1]:+.3f} D {vel[2]:+.3f} m/s"))
    lines.append("body velocity " + ("-" if vb is None else
                                     f"Vx {vb[0]:+.3f} (lateral)  Vy {vb[1]:+.3f} (longitudinal)  Vz {vb[2]:+.3f} "
                                     "(up) m/s"))
    if s.rates_rad_s is not None:
        p, q, r = (math.degrees(v) for v in s.rates_rad_s)
        eul = s.euler_rad or (math.nan,) * 3
        lines.append(f"rates    pitch {q:+7.3f}  roll {p:+7.3f}  yaw {r:+7.3f} deg/s   attitude roll "
                     f"{math.degrees(eul[0]):+6.2f} pitch {math.degrees(eul[1]):+6.2f} "
                     f"yaw {math.degrees(eul[2]):+7.2f} deg")
    else:
        lines.append("rates    -")
    lines.append("motor        " + " ".join(f"{i + 1} {MOTOR_TAGS[i]:>2}".rjust(9) for i in range(N_MOTORS)))
    lines.append("speed rad/s  " + " ".join(_f(n, "9.1f") for n in s.rotor_speed_rad_s))
    lines.append("power kW     " + " ".join(_f(p / 1000.0 if p == p else None, "9.1f") for p in s.motor_power_W))
    if hover_power_W:
        lines.append("power %hover " + " ".join(_f(100.0 * p / hover_power_W if p == p else None, "9.1f")
                                                for p in s.motor_power_W))
    if s.power_limited_mask:
        lim = [str(i + 1) for i in range(N_MOTORS) if s.power_limited_mask >> i & 1]
        lines.append(f"at power limit: motor {', '.join(lim)}")
    f = s.failure
    if f is None:
        lines.append("detected failure: none")
    else:
        lines.append(f"detected failure: motor {f[0]} ({MOTOR_TAGS[f[0] - 1] if 1 <= f[0] <= 6 else '?'}), "
                     f"{_f(100.0 * f[1], '.0f')}% power left")
    lines.append(battery_line(s))
    if s.endurance_at_failure_min is not None:
        now = s.battery_endurance_min
        since = s.time_s - s.failure_detected_at_s if s.failure_detected_at_s is not None else math.nan
        lines.append(f"hover endurance at the failure {s.endurance_at_failure_min:.1f} min, now {_f(now, '.1f')} min "
                     f"({_f(since, '.1f')} s later)")
    if s.last_text:
        sev = severity_name(s.last_text_severity) if s.last_text_severity is not None else ""
        lines.append(f"last message [{sev}]: {s.last_text}")
    else:
        lines.append("last message: -")
    if link is not None:
        gaps = seq.total_gaps if seq is not None else 0
        lines.append(f"link: {link.messages} messages, {gaps} sequence gaps, {link.bad_data} bad")
    return lines


_CHARGE = {v: e.name.removeprefix("MAV_BATTERY_CHARGE_STATE_") for v, e in
           mavlink.enums["MAV_BATTERY_CHARGE_STATE"].items()}


def battery_line(s: TelemetryState) -> str:
    """The pack: remaining %, charge state, voltage, current, power, energy used, hover endurance left."""
    if s.battery_remaining_pct is None and math.isnan(s.battery_voltage_V):
        return "battery -"
    state = _CHARGE.get(s.battery_charge_state, "?") if s.battery_charge_state is not None else "?"
    v, a = s.battery_voltage_V, s.battery_current_A
    kw = v * a / 1000.0 if v == v and a == a else None
    return (f"battery {_f(s.battery_remaining_pct, 'd')}% {state}   {_f(v, '.1f')} V {_f(a, '.1f')} A "
            f"{_f(kw, '.1f')} kW   used {_f(s.battery_energy_used_Wh / 1000.0, '.3f')} kWh   hover endurance "
            f"{_f(s.battery_endurance_min, '.1f')} min")


def watch(session: Session, *, rate_hz: float = 4.0, once: bool = False, timeout_s: float = 10.0,
          frames: int | None = None, hover_power_W: float | None = None, out: TextIO | None = None,
          is_tty: bool | None = None, stop: Callable[[], bool] | None = None) -> int:
    """Run the view; returns the number of frames drawn. ``frames`` bounds it (None: until interrupted)."""
    out = out or sys.stdout
    tty = out.isatty() if is_tty is None else is_tty
    link, st = session.link, session.state
    title = f"eVTOL ground station — udp {link.host}:{link.port}"

    def draw(first: bool) -> None:
        text = "\n".join(render(st, hover_power_W, link.stats, link.seq, title))
        if tty:
            out.write(CLEAR + text + "\n")
        else:
            out.write(("" if first else "\n") + text + "\n")
        out.flush()

    if once:
        if not session.wait_state(frame_ready, timeout_s):
            raise ToolError(f"incomplete telemetry after {timeout_s:g} s (have: {', '.join(sorted(st.counts))})")
        draw(True)
        return 1
    period = 1.0 / rate_hz
    n = 0
    last_msgs = -1
    quiet_since = link.clock()
    while frames is None or n < frames:
        if stop is not None and stop():
            break
        link.run_for(period)
        if link.stats.messages != last_msgs:
            last_msgs = link.stats.messages
            quiet_since = link.clock()
        elif link.clock() - quiet_since > timeout_s:
            st.note_text(mavlink.MAV_SEVERITY_WARNING, f"no data for {link.clock() - quiet_since:.0f} s")
        draw(n == 0)
        n += 1
    return n
