"""Ground-station side of the MAVLink command protocol, and the flight commands built on it.

``send_command`` is the protocol: send a COMMAND_LONG (or COMMAND_INT), wait for its COMMAND_ACK; with
no answer after ``ack_timeout_s`` resend it (COMMAND_LONG with ``confirmation`` + 1, as MAVLink asks),
at most ``retries`` times; MAV_RESULT_IN_PROGRESS means "keep waiting" (no resend) until the final
result or the overall ``timeout_s``. A refusal is usually followed by a STATUSTEXT saying why (the
autopilot sends the ACK first): the result carries the warnings that arrived during the exchange.

Flight commands (each bounded by its timeout, each raising ``ToolError`` with one line on refusal):

- ``hover``: wait for the vehicle's state; arm unless armed (MAV_CMD_COMPONENT_ARM_DISARM); take off with
  MAV_CMD_NAV_TAKEOFF as COMMAND_INT in MAV_FRAME_GLOBAL_RELATIVE_ALT (z = metres above home: no
  AMSL/relative ambiguity, docs/gcs.md §5; falls back to COMMAND_LONG if COMMAND_INT is UNSUPPORTED);
  then wait until EXTENDED_SYS_STATE says IN_AIR and LOCAL_POSITION_NED holds the altitude (within
  ``tolerance_m``, |climb| under ``max_climb_m_s``) for ``hold_s`` of sim time.
- ``land``: MAV_CMD_NAV_LAND; wait for ON_GROUND; wait for the auto-disarm (LND_DISARM_S), else disarm.
- ``take_control``: CHANGE_OPERATOR_CONTROL: take control from another ground station (docs/gcs.md).
- ``inject_failure``: MAV_CMD_INJECT_FAILURE (FAILURE_UNIT_SYSTEM_MOTOR; WRONG with param4 = remaining
  fraction, OFF for 0, OK to restore); optionally wait for the detector's STATUSTEXT.
"""

from __future__ import annotations

import contextlib
import math
import re
from collections.abc import Callable
from dataclasses import dataclass

from gcs_tools.link import LinkError, MavLink, mavlink, result_name
from gcs_tools.telemetry import TelemetryState

__all__ = [
    "ToolError",
    "CommandResult",
    "Session",
    "command_name",
    "send_command",
    "take_control",
    "hover",
    "land",
    "inject_failure",
    "HoverReport",
    "LandReport",
    "InjectReport",
]

MAV = mavlink


class ToolError(Exception):
    """The vehicle refused, or something did not happen in time (one line for the user, exit 1)."""


def command_name(cmd: int) -> str:
    e = mavlink.enums["MAV_CMD"].get(cmd)
    return e.name if e is not None else f"command {cmd}"


@dataclass(frozen=True)
class CommandResult:
    """Outcome of one command exchange. ``result`` None: no final COMMAND_ACK within the timeout."""

    command: int
    result: int | None
    in_progress_seen: bool
    attempts: int
    texts: tuple[str, ...]
    elapsed_s: float

    @property
    def accepted(self) -> bool:
        return self.result == MAV.MAV_RESULT_ACCEPTED

    @property
    def result_text(self) -> str:
        return "no answer" if self.result is None else result_name(self.result)

    def describe(self) -> str:
        """'DENIED: failure injection disabled: set SYS_FAILURE_EN to 1' (reason from the STATUSTEXT)."""
        why = "; ".join(self.texts)
        return f"{self.result_text}: {why}" if why else self.result_text


class Session:
    """A link to one vehicle plus the ``TelemetryState`` it feeds (every message updates it)."""

    def __init__(self, link: MavLink) -> None:
        self.link = link
        self.state = TelemetryState()
        link.add_handler("*", self.state.update)
        link.add_handler("STATUSTEXT", self._on_text)

    def _on_text(self, m) -> None:
        if self.link.texts:
            t = self.link.texts[-1]
            self.state.note_text(t.severity, t.text)

    @classmethod
    def connect(cls, port: int, timeout_s: float, host: str = "127.0.0.1", heartbeat_hz: float = 1.0,
                signing_key: bytes | None = None) -> Session:
        """Listen on host:port and wait (bounded) for the vehicle's heartbeat; with ``signing_key`` everything
        sent is signed (MAVLink 2) and only signed messages are taken."""
        link = MavLink(port, host, heartbeat_hz=heartbeat_hz, signing_key=signing_key)
        session = cls(link)  # attached first, so the state sees the heartbeat too
        try:
            link.wait_heartbeat(timeout_s)
        except LinkError:
            link.close()
            raise
        return session

    def close(self) -> None:
        """Give up control of the vehicle, if this session had it (CHANGE_OPERATOR_CONTROL release, not waited
        for: the vehicle ignores it from a ground station without control), and close the link; the next
        ground station, from any port, can then command at once instead of after the controller timeout."""
        if self.link.remote is not None and self.link.target_system is not None:
            with contextlib.suppress(Exception):  # noqa: BLE001 - closing must not fail
                self.link.send(MAV.MAVLink_change_operator_control_message(self.link.target_system, 1, 0, b""))
        self.link.close()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def target(self) -> tuple[int, int]:
        return (self.link.target_system or 1, self.link.target_component)

    def wait_state(self, pred: Callable[[TelemetryState], bool], timeout_s: float) -> bool:
        """Poll until ``pred(state)`` holds (True) or ``timeout_s`` passes (False)."""
        return self.link.run_for(timeout_s, until=lambda: pred(self.state))


def send_command(session: Session, cmd: int, params: tuple[float, ...] = (), *, frame: int | None = None,
                 timeout_s: float = 10.0, ack_timeout_s: float = 1.0, retries: int = 3,
                 text_linger_s: float = 0.3) -> CommandResult:
    """One command exchange (see the module docstring). ``frame`` given: COMMAND_INT, with params[4:6]
    as the int32 x, y and params[6] as z; else COMMAND_LONG. Never raises for a refusal."""
    link = session.link
    p = tuple(float(v) for v in params) + (0.0,) * (7 - len(params))
    if len(p) != 7:
        raise ValueError(f"a command has 7 parameters, got {len(params)}")
    tsys, tcomp = session.target
    mark = link.text_count
    t0 = link.clock()

    def send(confirmation: int) -> None:
        if frame is None:
            link.send(MAV.MAVLink_command_long_message(tsys, tcomp, cmd, confirmation, *p))
        else:
            x = 0 if math.isnan(p[4]) else int(p[4])
            y = 0 if math.isnan(p[5]) else int(p[5])
            link.send(MAV.MAVLink_command_int_message(tsys, tcomp, frame, cmd, 0, 0, p[0], p[1], p[2], p[3],
                                                      x, y, p[6]))

    ours = link.mav.srcSystem
    acks: list = []  # every ACK of this exchange, via the dispatch table (none is lost between waits)

    def on_ack(m) -> None:
        if m.command == cmd and getattr(m, "target_system", 0) in (0, ours):
            acks.append(m)

    def final_ack():
        return next((a for a in acks if a.result != MAV.MAV_RESULT_IN_PROGRESS), None)

    link.add_handler("COMMAND_ACK", on_ack)
    try:
        attempts = 1
        send(0)
        last_send = t0
        deadline = t0 + timeout_s
        while final_ack() is None and link.clock() < deadline:
            link.run_for(min(0.1, max(0.0, deadline - link.clock())), until=lambda: final_ack() is not None)
            progress = bool(acks)
            if (final_ack() is None and not progress and link.clock() - last_send >= ack_timeout_s
                    and attempts <= retries):
                send(attempts if frame is None else 0)
                attempts += 1
                last_send = link.clock()
    finally:
        link.remove_handler("COMMAND_ACK", on_ack)
    final = final_ack()
    progress = any(a.result == MAV.MAV_RESULT_IN_PROGRESS for a in acks)
    result = None if final is None else final.result
    if result != MAV.MAV_RESULT_ACCEPTED:
        # The autopilot sends the reason right after the ACK; give it a moment to arrive.
        link.run_for(text_linger_s, until=lambda: any(t.severity <= MAV.MAV_SEVERITY_WARNING
                                                      for t in link.texts_since(mark)))
    texts = tuple(t.text for t in link.texts_since(mark) if t.severity <= MAV.MAV_SEVERITY_WARNING)
    return CommandResult(cmd, result, progress, attempts, texts, link.clock() - t0)


def take_control(session: Session, timeout_s: float, *, release: bool = False) -> None:
    """Take control of the vehicle from whichever ground station has it (CHANGE_OPERATOR_CONTROL with
    control_request 0; 1 with ``release``) and wait for CHANGE_OPERATOR_CONTROL_ACK; ToolError unless ack 0."""
    link = session.link
    tsys, _ = session.target
    request = 1 if release else 0
    what = "release control" if release else "take control"
    for _attempt in range(3):
        link.send(MAV.MAVLink_change_operator_control_message(tsys, request, 0, b""))
        m = link.wait_for(lambda m: m.get_type() == "CHANGE_OPERATOR_CONTROL_ACK"
                          and m.control_request == request, min(1.0, timeout_s))
        if m is not None:
            if m.ack != 0:
                raise ToolError(f"{what}: refused by the vehicle (ack {m.ack})")
            return
    raise ToolError(f"{what}: no answer from the vehicle (signed with the right key?)")


def _require(res: CommandResult, what: str) -> None:
    if not res.accepted:
        raise ToolError(f"{what} refused by the vehicle: {res.describe()}")


# ------------------------------------------------------------------------------------------ hover
@dataclass(frozen=True)
class HoverReport:
    altitude_m: float
    target_m: float
    wall_s: float
    sim_s: float
    armed_here: bool


_BOOTING = (MAV.MAV_STATE_UNINIT, MAV.MAV_STATE_BOOT)


def _wait_initial_state(session: Session, timeout_s: float) -> None:
    """Wait until the vehicle has booted (a HEARTBEAT past MAV_STATE_BOOT: before its first state the
    autopilot reports BOOT, disarmed) and its landed state and position are known."""

    def known(s: TelemetryState) -> bool:
        return (s.armed is not None and s.system_status not in _BOOTING and s.landed_state is not None
                and s.position_ned_m is not None)

    if not session.wait_state(known, timeout_s):
        st = session.state
        missing = [n for n, ok in (("HEARTBEAT past BOOT", st.armed is not None and st.system_status not in _BOOTING),
                                   ("EXTENDED_SYS_STATE", st.landed_state is not None),
                                   ("LOCAL_POSITION_NED", st.position_ned_m is not None)) if not ok]
        raise ToolError(f"no {', '.join(missing)} from the vehicle within {timeout_s:g} s")


def hover(session: Session, altitude_m: float, timeout_s: float, *, tolerance_m: float = 0.5,
          max_climb_m_s: float = 0.2, hold_s: float = 2.0, log: Callable[[str], None] = print) -> HoverReport:
    """Arm (if needed), take off to ``altitude_m`` above home and wait until the vehicle holds it."""
    if not (math.isfinite(altitude_m) and altitude_m > 0):
        raise ToolError(f"altitude must be > 0 m above home, got {altitude_m}")
    link, st = session.link, session.state
    t0 = link.clock()
    deadline = t0 + timeout_s

    def left() -> float:
        return max(0.0, deadline - link.clock())

    _wait_initial_state(session, min(left(), 10.0))
    sim0 = st.time_s
    armed_here = False
    if st.armed:
        log(f"vehicle already armed ({st.mode}, {st.landed})")
    else:
        res = send_command(session, MAV.MAV_CMD_COMPONENT_ARM_DISARM, (1,), timeout_s=min(left(), 10.0))
        _require(res, "arm")
        armed_here = True
        if not session.wait_state(lambda s: bool(s.armed), min(left(), 5.0)):
            raise ToolError("arm was accepted but the heartbeat never showed the vehicle armed")
        log("armed")
    res = send_command(session, MAV.MAV_CMD_NAV_TAKEOFF, (math.nan, 0, 0, math.nan, 0, 0, altitude_m),
                       frame=MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, timeout_s=min(left(), 10.0))
    if res.result == MAV.MAV_RESULT_UNSUPPORTED:
        log("COMMAND_INT takeoff unsupported; sending COMMAND_LONG (altitude read as metres above home)")
        res = send_command(session, MAV.MAV_CMD_NAV_TAKEOFF, (math.nan, 0, 0, math.nan, math.nan, math.nan,
                                                              altitude_m), timeout_s=min(left(), 10.0))
    _require(res, f"takeoff to {altitude_m:g} m")
    log(f"taking off to {altitude_m:g} m above home")
    held_since: list[float] = []

    def holding(s: TelemetryState) -> bool:
        alt = s.altitude_m
        ok = (s.landed_state == MAV.MAV_LANDED_STATE_IN_AIR and alt is not None and s.velocity_ned_m_s is not None
              and abs(alt - altitude_m) <= tolerance_m and abs(s.velocity_ned_m_s[2]) <= max_climb_m_s)
        if not ok:
            held_since.clear()
            return False
        if not held_since:
            held_since.append(s.time_s)
        return s.time_s - held_since[0] >= hold_s

    if not session.wait_state(holding, left()):
        alt = st.altitude_m
        raise ToolError(f"did not hold {altitude_m:g} m within {timeout_s:g} s (altitude "
                          f"{'?' if alt is None else f'{alt:.2f}'} m, {st.landed}, mode {st.mode})")
    return HoverReport(st.altitude_m, altitude_m, link.clock() - t0, st.time_s - sim0, armed_here)


# ------------------------------------------------------------------------------------------- land
@dataclass(frozen=True)
class LandReport:
    wall_s: float
    sim_s: float
    disarmed_by: str  # "vehicle" (auto-disarm) or "us" or "already"


def land(session: Session, timeout_s: float, *, disarm_wait_s: float = 10.0,
         log: Callable[[str], None] = print) -> LandReport:
    """Land in place, wait for ON_GROUND and for the disarm (sending it ourselves if it does not come)."""
    link, st = session.link, session.state
    t0 = link.clock()
    deadline = t0 + timeout_s

    def left() -> float:
        return max(0.0, deadline - link.clock())

    _wait_initial_state(session, min(left(), 10.0))
    sim0 = st.time_s
    res = send_command(session, MAV.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan),
                       timeout_s=min(left(), 10.0))
    _require(res, "land")
    log("landing")
    if not session.wait_state(lambda s: s.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND, left()):
        alt = st.altitude_m
        raise ToolError(f"not on the ground within {timeout_s:g} s (altitude "
                          f"{'?' if alt is None else f'{alt:.2f}'} m, {st.landed})")
    log("on the ground")
    by = "already" if not st.armed else "vehicle"
    if st.armed and not session.wait_state(lambda s: s.armed is False, min(left(), disarm_wait_s)):
        res = send_command(session, MAV.MAV_CMD_COMPONENT_ARM_DISARM, (0,), timeout_s=min(left(), 5.0))
        _require(res, "disarm")
        by = "us"
        if not session.wait_state(lambda s: s.armed is False, min(left(), 5.0)):
            raise ToolError("disarm was accepted but the heartbeat still shows the vehicle armed")
    return LandReport(link.clock() - t0, st.time_s - sim0, by)


# ----------------------------------------------------------------------------------------- inject
@dataclass(frozen=True)
class InjectReport:
    result: CommandResult
    detection: str | None
    detection_wall_s: float | None


def failure_params(motor: int, power: float | None) -> tuple[float, ...]:
    """MAV_CMD_INJECT_FAILURE parameters: restore (power None) -> FAILURE_TYPE_OK; power 0 -> OFF;
    else WRONG with param4 = the remaining power fraction (docs/gcs.md §5)."""
    if power is None:
        ftype, p4 = MAV.FAILURE_TYPE_OK, 0.0
    elif power == 0.0:
        ftype, p4 = MAV.FAILURE_TYPE_OFF, 0.0
    else:
        ftype, p4 = MAV.FAILURE_TYPE_WRONG, float(power)
    return (MAV.FAILURE_UNIT_SYSTEM_MOTOR, ftype, motor, p4, 0, 0, 0)


def inject_failure(session: Session, motor: int, power: float | None, timeout_s: float, *,
                   wait_detect_s: float | None = None) -> InjectReport:
    """Send the injection and wait for its final ACK; with ``wait_detect_s`` also wait for the detector's
    STATUSTEXT ('motor M lost power: NN% left', or 'motor failure cleared' after a restore)."""
    link = session.link
    mark = link.text_count
    t0 = link.clock()
    res = send_command(session, MAV.MAV_CMD_INJECT_FAILURE, failure_params(motor, power), timeout_s=timeout_s)
    if not res.accepted or wait_detect_s is None:
        return InjectReport(res, None, None)
    if power is None:
        pattern = re.compile(r"motor failure cleared")
    elif motor == 0:
        pattern = re.compile(r"motor \d lost power")
    else:
        pattern = re.compile(rf"motor {motor} lost power")
    found: list[str] = []

    def seen() -> bool:
        for t in link.texts_since(mark):
            if pattern.search(t.text):
                found.append(t.text)
                return True
        return False

    link.run_for(wait_detect_s, until=seen)
    return InjectReport(res, found[0] if found else None, (link.clock() - t0) if found else None)
