"""MAVLink command protocol: COMMAND_LONG / COMMAND_INT / SET_MODE -> a command handler -> COMMAND_ACK.

Inputs: the command messages (through the endpoint's dispatch table); the ``VehicleAPI`` that carries
out the vehicle commands; ``complete`` calls for commands the vehicle answered with ``PendingCommand``.
Outputs: exactly one final COMMAND_ACK per command, to the ground station that sent it (IN_PROGRESS
first for a pending one, and for a retransmission while it is pending), the messages a handler returns
(sent after the ACK, to the sender), and a STATUSTEXT warning with the reason of every refusal that has
one (to the sender, rate-limited by the endpoint's ``refusal``).
Control: a flight-changing command (``FLIGHT_COMMANDS``) goes through ``gate(sender)`` first; refused (another
ground station has control) it is answered MAV_RESULT_DENIED and never reaches the vehicle.
State: the pending commands (token -> sender, command, source ids, start time).
Counters: commands_received, commands_ignored_other_target, commands_unsupported, duplicate_commands,
pending_timeouts, late_completions (and handler_errors through ``on_error``).

Handlers: ``(link, Command) -> (CommandOutcome | PendingCommand, messages to send after the ACK)``.
This module handles the vehicle commands (arm, takeoff, land, set mode, inject failure), AUTOPILOT_VERSION
and PROTOCOL_VERSION; the endpoint registers the stream commands (message intervals, REQUEST_MESSAGE).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.dialect import protocol_version
from autopilot.gcs.links import Sender, UdpLink
from autopilot.params import ParamStore
from autopilot.vehicle_api import (
    N_MOTORS,
    CommandOutcome,
    FlightMode,
    PendingCommand,
    VehicleAPI,
    VehicleTelemetry,
)

PX4_FORCE_MAGIC = 21196
"""MAV_CMD_COMPONENT_ARM_DISARM param2 value that forces arming/disarming (PX4 and MAVLink)."""

_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

MAVLINK2_X100 = 200
"""MAVLink 2 as PROTOCOL_VERSION counts versions (version number x 100): the only one this endpoint sends."""
NO_GIT_HASH = (0,) * 8
"""PROTOCOL_VERSION's 8 hash bytes when no git hash identifies what they stand for (unknown)."""

FLIGHT_COMMANDS = frozenset({
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink.MAV_CMD_NAV_TAKEOFF,
    mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_DO_SET_MODE,  # SET_MODE arrives as this one
    mavlink.MAV_CMD_INJECT_FAILURE,
})
"""Commands that change the flight: only the controlling ground station's are carried out."""


def as_int(x: float, tol: float = 1e-3) -> int | None:
    """The integer a float command parameter names, or None if it is not (nearly) integral."""
    if not math.isfinite(x) or abs(x - round(x)) > tol or abs(x) > 2**31:
        return None
    return int(round(x))


@dataclass(frozen=True)
class Command:
    """A COMMAND_LONG or COMMAND_INT normalized: p has 7 floats (COMMAND_INT x, y as raw ints)."""

    command: int
    p: tuple[float, float, float, float, float, float, float]
    frame: int | None
    src_sys: int
    src_comp: int


@dataclass
class Pending:
    """A command the vehicle answered with ``PendingCommand``: where its final ACK goes, and since when."""

    sender: Sender
    command: int
    src_sys: int
    src_comp: int
    started_us: int


CommandReply = tuple[object, list]
"""(CommandOutcome or PendingCommand, messages to send after the ACK)."""
CommandHandler = Callable[[Sender, Command], CommandReply]


def final(result: int, text: str = "") -> CommandReply:
    """A handler's reply with a final result and nothing else to send."""
    return CommandOutcome(result, text), []


def autopilot_version_message(config: GcsConfig) -> mavlink.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION: our capabilities, ``flight_sw_version`` as a DEV build, a uid from the system id."""
    caps = (
        mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    )
    major, minor, patch = config.flight_sw_version
    version = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
    uid = int.from_bytes(b"evtolsim", "big") ^ config.system_id
    return mavlink.MAVLink_autopilot_version_message(
        caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18
    )


def protocol_version_message() -> protocol_version.MAVLink_protocol_version_message:
    """PROTOCOL_VERSION (300, generated dialect ``autopilot.gcs.dialect``): MAVLink 2 now, at least, at most.

    - version, max_version: 200 (x100): every frame the endpoint sends is MAVLink 2 (its encoders are the v20
      dialect's; signing needs MAVLink 2). QGroundControl reads max_version and speaks MAVLink 2 at >= 200.
    - min_version: 200, not PX4's 100. The parser reads a MAVLink 1 frame from a ground station (signing off),
      but every answer is MAVLink 2, so a MAVLink 1 only peer could read none of them; PX4 says 100 because it
      can switch a link to MAVLink 1.
    - spec_version_hash: zeros (unknown). The definitions are pymavlink 2.4.50's copy of ArduPilot's XML plus
      ``protocol_version.xml``; no git commit of the MAVLink definitions names them (PX4 sends zeros here too).
    - library_version_hash: zeros (unknown). pymavlink comes from PyPI as version 2.4.50, without a git hash.
    """
    return protocol_version.MAVLink_protocol_version_message(
        MAVLINK2_X100, MAVLINK2_X100, MAVLINK2_X100, NO_GIT_HASH, NO_GIT_HASH
    )


class CommandProtocol:
    """The command handlers of the endpoint, the ACKs and the pending commands.

    Wiring (all from the endpoint): ``links`` by name, ``statustext(severity, text, link=None)`` (to every
    ground station), ``on_error(where, exc)`` (counts a handler error), ``clock()`` the sim time in us of
    the current poll, ``telemetry()`` the last good snapshot or None, ``refusal(sender, text)`` (a
    rate-limited text to one ground station), ``gate(sender) -> bool`` (may a flight-changing command go on).
    """

    def __init__(
        self,
        vehicle: VehicleAPI,
        params: ParamStore,
        config: GcsConfig,
        stats: GcsStats,
        links: dict[str, UdpLink],
        statustext: Callable[..., None],
        on_error: Callable[[str, BaseException], None],
        clock: Callable[[], int],
        telemetry: Callable[[], VehicleTelemetry | None],
        refusal: Callable[..., None] | None = None,
        gate: Callable[[Sender], bool] | None = None,
    ) -> None:
        self._vehicle = vehicle
        self._params = params
        self._cfg = config
        self._stats = stats
        self._links = links
        self._statustext = statustext
        self._on_error = on_error
        self._clock = clock
        self._telemetry = telemetry
        self._refusal = refusal or (lambda sender, text, severity=mavlink.MAV_SEVERITY_WARNING:
                                    statustext(severity, text, link=sender.name))
        self._gate = gate or (lambda sender: True)
        self._pending: dict[Hashable, Pending] = {}
        self._handlers: dict[int, CommandHandler] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_INJECT_FAILURE: self._cmd_inject_failure,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: self._cmd_request_protocol_version,
        }

    def register(self, command: int, handler: CommandHandler) -> None:
        """Handle MAV_CMD ``command`` with ``handler`` (replaces any handler it had)."""
        self._handlers[command] = handler

    # ------------------------------------------------------------------ messages -> commands
    def on_command_long(self, lk: Sender, m) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._dispatch(lk, m, Command(m.command, p, None, m.get_srcSystem(), m.get_srcComponent()))

    def on_command_int(self, lk: Sender, m) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        self._dispatch(lk, m, Command(m.command, p, m.frame, m.get_srcSystem(), m.get_srcComponent()))

    def on_set_mode(self, lk: Sender, m) -> None:
        """SET_MODE (deprecated, still sent by some tools): handled as MAV_CMD_DO_SET_MODE with
        param1 = base_mode, custom_mode unpacked as PX4 does; acknowledged as MAV_CMD_DO_SET_MODE."""
        if not self._cfg.is_target(m.target_system, None):
            self._stats.not_for_us += 1
            return
        main = (m.custom_mode >> 16) & 0xFF
        sub = (m.custom_mode >> 24) & 0xFF
        p = (float(m.base_mode), float(main), float(sub), 0.0, 0.0, 0.0, 0.0)
        self.run(lk, Command(mavlink.MAV_CMD_DO_SET_MODE, p, None, m.get_srcSystem(), m.get_srcComponent()))

    def _dispatch(self, lk: Sender, m, cmd: Command) -> None:
        if not self._cfg.is_target(m.target_system, m.target_component):
            # MAVLink: a command for another system/component is not ours to acknowledge.
            self._stats.commands_ignored_other_target += 1
            return
        self.run(lk, cmd)

    def run(self, lk: Sender, cmd: Command) -> None:
        """Run ``cmd`` from ``lk`` and acknowledge it (a handler's exception is a FAILED ack)."""
        self._stats.commands_received += 1
        if cmd.command in FLIGHT_COMMANDS and not self._gate(lk):
            self._ack(lk, cmd.command, mavlink.MAV_RESULT_DENIED, cmd.src_sys, cmd.src_comp)
            return
        for p in self._pending.values():
            if (p.sender.peer, p.src_sys, p.src_comp, p.command) == (lk.peer, cmd.src_sys, cmd.src_comp,
                                                                     cmd.command):
                # A retransmission of a command still being executed: tell the sender to keep waiting.
                self._stats.duplicate_commands += 1
                self._ack(lk, cmd.command, mavlink.MAV_RESULT_IN_PROGRESS, cmd.src_sys, cmd.src_comp, progress=255)
                return
        handler = self._handlers.get(cmd.command)
        after: list = []
        if handler is None:
            self._stats.commands_unsupported += 1
            reply: object = CommandOutcome(mavlink.MAV_RESULT_UNSUPPORTED)
        else:
            try:
                reply, after = handler(lk, cmd)
                if not isinstance(reply, (CommandOutcome, PendingCommand)):
                    raise TypeError(f"vehicle returned {type(reply).__name__}, not CommandOutcome/PendingCommand")
            except Exception as exc:  # noqa: BLE001 - every command gets exactly one final ack
                self._on_error(f"command {cmd.command}", exc)
                reply, after = CommandOutcome(mavlink.MAV_RESULT_FAILED, f"command {cmd.command} failed: {exc}"), []
        if isinstance(reply, PendingCommand):
            try:
                duplicate = reply.token in self._pending
            except TypeError:
                duplicate = True  # unhashable token
            if duplicate:
                self._on_error(f"command {cmd.command}", ValueError(f"token {reply.token!r} already pending"))
                reply = CommandOutcome(mavlink.MAV_RESULT_FAILED, "internal error: duplicate pending token")
            else:
                self._pending[reply.token] = Pending(lk, cmd.command, cmd.src_sys, cmd.src_comp, self._clock())
                self._ack(lk, cmd.command, mavlink.MAV_RESULT_IN_PROGRESS, cmd.src_sys, cmd.src_comp, progress=255)
        if isinstance(reply, CommandOutcome):
            self._ack(lk, cmd.command, reply.result, cmd.src_sys, cmd.src_comp)
            if reply.result != mavlink.MAV_RESULT_ACCEPTED and reply.text:
                self._refusal(lk, reply.text)
        for msg in after:
            lk.send(msg)

    @staticmethod
    def _ack(lk: Sender | UdpLink, command: int, result: int, src_sys: int, src_comp: int, progress: int = 0) -> None:
        lk.send(mavlink.MAVLink_command_ack_message(command, result, progress, 0, src_sys, src_comp))

    # ------------------------------------------------------------------ pending commands
    def pending_tokens(self) -> tuple[Hashable, ...]:
        return tuple(self._pending)

    def complete(self, token: Hashable, result: int, text: str = "") -> bool:
        """Send the final COMMAND_ACK of a pending command; False (a late completion) if unknown."""
        outcome = CommandOutcome(result, text)  # validates result
        pending = self._pending.pop(token, None)
        if pending is None:
            self._stats.late_completions += 1
            return False
        self._ack(pending.sender, pending.command, outcome.result, pending.src_sys, pending.src_comp)
        if outcome.result != mavlink.MAV_RESULT_ACCEPTED and outcome.text:
            self._refusal(pending.sender, outcome.text)
        return True

    def expire(self, now_us: int) -> None:
        """FAILED ack (and a STATUSTEXT) for every command pending longer than ``pending_timeout_s``."""
        limit_us = int(self._cfg.pending_timeout_s * 1e6)
        for token in [t for t, p in self._pending.items() if now_us - p.started_us > limit_us]:
            p = self._pending.pop(token)
            self._stats.pending_timeouts += 1
            self._ack(p.sender, p.command, mavlink.MAV_RESULT_FAILED, p.src_sys, p.src_comp)
            self._refusal(p.sender, f"command {p.command} timed out")

    def restart_timeouts(self, now_us: int) -> None:
        """After a jump of sim time backwards: every pending command's timeout starts again at ``now_us``."""
        for p in self._pending.values():
            p.started_us = now_us

    # ------------------------------------------------------------------ vehicle commands
    def _cmd_arm(self, lk: Sender, cmd: Command) -> CommandReply:
        arm = as_int(cmd.p[0])
        if arm not in (0, 1):
            return final(mavlink.MAV_RESULT_DENIED, f"arm/disarm: param1 must be 0 or 1, got {cmd.p[0]}")
        force = as_int(cmd.p[1]) == PX4_FORCE_MAGIC
        return self._vehicle.arm(bool(arm), force), []

    def _home_alt_m(self) -> float:
        tel = self._telemetry()
        if tel is not None:
            return tel.home_alt_m
        return float(self._params.get("HOME_ALT_M"))

    def _cmd_takeoff(self, lk: Sender, cmd: Command) -> CommandReply:
        """Altitude (param7): NaN -> MIS_TAKEOFF_ALT. COMMAND_INT uses its frame (GLOBAL* = AMSL,
        GLOBAL_RELATIVE_ALT* = above home, LOCAL_NED = -z). COMMAND_LONG has no frame: values at or
        above the home altitude are AMSL (PX4, QGroundControl), smaller ones above home (MAVProxy)."""
        z = cmd.p[6]
        home = self._home_alt_m()
        amsl = (mavlink.MAV_FRAME_GLOBAL, getattr(mavlink, "MAV_FRAME_GLOBAL_INT", 5))
        rel = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, getattr(mavlink, "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT", 6))
        if math.isnan(z):
            alt = float(self._params.get("MIS_TAKEOFF_ALT"))
        elif cmd.frame in amsl:
            alt = z - home
        elif cmd.frame in rel:
            alt = z
        elif cmd.frame == mavlink.MAV_FRAME_LOCAL_NED:
            alt = -z
        else:
            alt = z - home if z >= home else z
        if not math.isfinite(alt) or alt <= 0.0:
            return final(mavlink.MAV_RESULT_DENIED, f"takeoff: altitude must be > 0 m above home (got {alt:g} m)")
        return self._vehicle.takeoff(alt), []

    def _cmd_land(self, lk: Sender, cmd: Command) -> CommandReply:
        return self._vehicle.land(), []

    def _cmd_set_mode(self, lk: Sender, cmd: Command) -> CommandReply:
        base = as_int(cmd.p[0])
        if base is None or not base & _CUSTOM:
            return final(mavlink.MAV_RESULT_DENIED, "set mode: only PX4 custom modes are supported")
        main, sub = as_int(cmd.p[1]), as_int(cmd.p[2])
        if main is None:
            return final(mavlink.MAV_RESULT_DENIED, f"set mode: bad main mode {cmd.p[1]}")
        mode = FlightMode.from_px4(main, sub or 0)
        if mode is None:
            return final(mavlink.MAV_RESULT_DENIED, f"set mode: PX4 mode {main}.{sub or 0} is not supported")
        return self._vehicle.set_mode(mode), []

    def _cmd_inject_failure(self, lk: Sender, cmd: Command) -> CommandReply:
        """param1 unit (FAILURE_UNIT_SYSTEM_MOTOR only), param2 type (OK restores, OFF = 0 %, WRONG =
        partial with param4 = remaining fraction, NaN -> SYS_FAIL_PWR), param3 motor 1..6 (0 = all).
        DENIED while SYS_FAILURE_EN is 0, as PX4."""
        if self._params.get("SYS_FAILURE_EN") != 1:
            return final(mavlink.MAV_RESULT_DENIED, "failure injection disabled: set SYS_FAILURE_EN to 1")
        unit = as_int(cmd.p[0])
        if unit != mavlink.FAILURE_UNIT_SYSTEM_MOTOR:
            return final(mavlink.MAV_RESULT_UNSUPPORTED, f"inject failure: unit {cmd.p[0]:g} not supported "
                         "(only FAILURE_UNIT_SYSTEM_MOTOR)")
        ftype = as_int(cmd.p[1])
        if ftype not in (mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF, mavlink.FAILURE_TYPE_WRONG):
            known = ftype is not None and 0 <= ftype < mavlink.FAILURE_TYPE_ENUM_END
            return final(mavlink.MAV_RESULT_UNSUPPORTED if known else mavlink.MAV_RESULT_DENIED,
                         f"inject failure: type {cmd.p[1]:g} not supported (OK, OFF, WRONG)")
        motor = as_int(cmd.p[2])
        if motor is None or not 0 <= motor <= N_MOTORS:
            return final(mavlink.MAV_RESULT_DENIED, f"inject failure: instance {cmd.p[2]:g} is not 0..{N_MOTORS}")
        power: float | None
        if ftype == mavlink.FAILURE_TYPE_OK:
            power = None
        elif ftype == mavlink.FAILURE_TYPE_OFF:
            power = 0.0
        else:
            power = float(self._params.get("SYS_FAIL_PWR")) if math.isnan(cmd.p[3]) else cmd.p[3]
            if not math.isfinite(power) or not 0.0 <= power <= 1.0:
                return final(mavlink.MAV_RESULT_DENIED, f"inject failure: power fraction {power:g} not in [0, 1]")
        return self._vehicle.inject_failure(motor, ftype, power), []

    def _cmd_request_capabilities(self, lk: Sender, cmd: Command) -> CommandReply:
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [autopilot_version_message(self._cfg)]

    def _cmd_request_protocol_version(self, lk: Sender, cmd: Command) -> CommandReply:
        """MAV_CMD_REQUEST_PROTOCOL_VERSION: ACCEPTED, then one PROTOCOL_VERSION (``protocol_version_message``),
        whatever param1 says (1, 'all nodes', is the only value defined), and no text."""
        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED), [protocol_version_message()]
