"""The GCS endpoint over real UDP on 127.0.0.1, with pymavlink as the ground station.

Time is driven explicitly: the test advances a sim clock and calls ``poll(now_s)``; the GCS side reads
non-blocking after each poll. Every loop is bounded, every socket is closed.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs import (
    EARTH_RADIUS_M,
    PX4_FORCE_MAGIC,
    GcsConfig,
    GcsEndpoint,
    LinkConfig,
    _statustext_chunks,
    ned_to_global,
)
from autopilot.gcs.dialect import decode_component_metadata, decode_protocol_version
from autopilot.params import to_float32
from autopilot.tunables import default_store
from autopilot.vehicle_api import (
    CommandOutcome,
    DetectedFailure,
    FlightMode,
    PendingCommand,
    VehicleAPI,
    VehicleTelemetry,
)

HOME = (47.397742, 8.545594, 488.0)
MAX_STEPS = 400


class FakeVehicle:
    """Records every call; answers ACCEPTED unless ``replies[method]`` says otherwise."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.replies: dict[str, object] = {}
        self.tel = VehicleTelemetry.idle_on_ground(0, *HOME)
        self.telemetry_error: Exception | None = None

    def telemetry(self) -> VehicleTelemetry:
        if self.telemetry_error is not None:
            raise self.telemetry_error
        return self.tel

    def _reply(self, method: str):
        r = self.replies.get(method, CommandOutcome(mavlink.MAV_RESULT_ACCEPTED))
        if isinstance(r, Exception):
            raise r
        return r

    def arm(self, arm: bool, force: bool):
        self.calls.append(("arm", arm, force))
        r = self._reply("arm")
        if isinstance(r, CommandOutcome) and r.result == mavlink.MAV_RESULT_ACCEPTED:
            status = mavlink.MAV_STATE_ACTIVE if arm else mavlink.MAV_STATE_STANDBY
            self.tel = replace(self.tel, armed=arm, system_status=status)
        return r

    def takeoff(self, altitude_m: float):
        self.calls.append(("takeoff", altitude_m))
        return self._reply("takeoff")

    def land(self):
        self.calls.append(("land",))
        return self._reply("land")

    def set_mode(self, mode: FlightMode):
        self.calls.append(("set_mode", mode))
        return self._reply("set_mode")

    def inject_failure(self, motor: int, failure_type: int, power: float | None):
        self.calls.append(("inject_failure", motor, failure_type, power))
        return self._reply("inject_failure")


@dataclass
class Rig:
    """Endpoint + a pymavlink GCS on the "gcs" link + a raw sink on the "api" link."""

    ep: GcsEndpoint
    gcs: mavutil.mavudp
    api_sink: socket.socket
    vehicle: FakeVehicle
    t: float = 0.0
    inbox: list | None = None

    def __post_init__(self) -> None:
        self.inbox = []

    def drain(self) -> None:
        for _ in range(100_000):
            m = self.gcs.recv_match(blocking=False)
            if m is None:
                return
            if m.get_type() != "BAD_DATA":
                self.inbox.append(m)

    def step(self, n: int = 1, dt: float = 0.001) -> None:
        for _ in range(n):
            self.t += dt
            self.ep.poll(self.t)
            self.drain()

    def mark(self) -> int:
        self.drain()
        return len(self.inbox)

    def expect(self, mtype: str, pred: Callable = lambda m: True, since: int = 0, steps: int = MAX_STEPS):
        """First message of ``mtype`` matching ``pred`` received at or after index ``since``."""
        for _ in range(steps):
            for m in self.inbox[since:]:
                if m.get_type() == mtype and pred(m):
                    return m
            self.step()
        raise AssertionError(f"no {mtype} matching within {steps} steps")

    def collect(self, mtype: str, since: int, pred: Callable = lambda m: True) -> list:
        self.drain()
        return [m for m in self.inbox[since:] if m.get_type() == mtype and pred(m)]

    def command(self, cmd: int, *p: float, target=(1, 1), confirmation: int = 0) -> None:
        p = tuple(p) + (0.0,) * (7 - len(p))
        self.gcs.mav.command_long_send(target[0], target[1], cmd, confirmation, *p)

    def ack_for(self, cmd: int, since: int, result: int | None = None):
        return self.expect("COMMAND_ACK", lambda m: m.command == cmd and (result is None or m.result == result),
                           since)

    def acks(self, cmd: int, since: int) -> list:
        return self.collect("COMMAND_ACK", since, lambda m: m.command == cmd)

    def texts(self, since: int) -> list[str]:
        """STATUSTEXT received since ``since``, chunked ones reassembled (MAVLink 2 id/chunk_seq)."""
        out: list[str] = []
        parts: dict[int, list[str]] = {}
        for m in self.collect("STATUSTEXT", since):
            if m.id == 0:
                out.append(m.text)
                continue
            parts.setdefault(m.id, []).append(m.text)
            if len(m.text) < 50:
                out.append("".join(parts.pop(m.id)))
        return out


@contextlib.contextmanager
def make_rig(config_overrides: dict | None = None) -> Iterator[Rig]:
    with contextlib.ExitStack() as stack:
        gcs = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", source_system=255, source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER,
            dialect="ardupilotmega")
        stack.callback(gcs.close)
        api_sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stack.callback(api_sink.close)
        api_sink.bind(("127.0.0.1", 0))
        api_sink.setblocking(False)
        cfg = GcsConfig(
            links=(
                LinkConfig("gcs", "127.0.0.1", 0, "127.0.0.1", gcs.port.getsockname()[1]),
                LinkConfig("api", "127.0.0.1", 0, "127.0.0.1", api_sink.getsockname()[1]),
            ),
            **(config_overrides or {}),
        )
        vehicle = FakeVehicle()
        ep = GcsEndpoint(vehicle, default_store(), cfg)
        stack.callback(ep.close)
        rig = Rig(ep, gcs, api_sink, vehicle)
        rig.expect("HEARTBEAT")  # the GCS has now heard from the endpoint and can reply to it
        yield rig


@pytest.fixture
def rig() -> Iterator[Rig]:
    with make_rig() as r:
        yield r


def test_vehicle_api_protocol_is_satisfied_by_the_fake() -> None:
    assert isinstance(FakeVehicle(), VehicleAPI)


# ---------------------------------------------------------------- heartbeat and modes
def test_a_change_of_armed_mode_or_system_state_is_heartbeated_at_once_not_a_second_later(rig: Rig) -> None:
    """A failsafe (system state CRITICAL) reaches the ground station within a poll; the 1 Hz ones go on."""
    rig.step(50)  # 50 ms after the first HEARTBEAT: the next one is 950 ms away
    since = rig.mark()
    rig.vehicle.tel = replace(rig.vehicle.tel, system_status=mavlink.MAV_STATE_CRITICAL)
    rig.step(25)  # the next stream due (ATTITUDE and the like, well under 25 ms) carries the change
    hbs = rig.collect("HEARTBEAT", since)
    assert [hb.system_status for hb in hbs] == [mavlink.MAV_STATE_CRITICAL]
    assert rig.ep.stats.heartbeats_on_change == 1
    since = rig.mark()
    rig.step(200)  # nothing changes: no extra heartbeat
    assert rig.collect("HEARTBEAT", since) == []


def test_heartbeat_is_px4_hexarotor_mavlink2_with_mode_and_status(rig: Rig) -> None:
    hb = rig.expect("HEARTBEAT")
    assert hb.get_msgbuf()[0] == mavlink.PROTOCOL_MARKER_V2
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mavlink.MAV_TYPE_HEXAROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    assert mavutil.mode_string_v10(hb) == "MANUAL"


def test_heartbeat_is_sent_at_1_hz_in_sim_time(rig: Rig) -> None:
    since = rig.mark()
    rig.step(500, dt=0.01)  # 5 s
    assert len(rig.collect("HEARTBEAT", since)) in (5, 6)


@pytest.mark.parametrize(
    "mode, name", [(FlightMode.IDLE, "MANUAL"), (FlightMode.TAKEOFF, "TAKEOFF"), (FlightMode.HOVER_HOLD, "LOITER"),
                   (FlightMode.LAND, "LAND")])
def test_flight_modes_decode_with_pymavlink_px4_mode_mapping(mode: FlightMode, name: str) -> None:
    assert mavutil.interpret_px4_mode(mode.base_mode_flags, mode.custom_mode) == name
    _, main, sub = mavutil.px4_map[name]
    assert FlightMode.from_px4(main, sub) is mode


def test_posctl_is_an_alias_of_hover_hold_and_other_modes_are_not_supported() -> None:
    assert FlightMode.from_px4(mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL, 0) is FlightMode.HOVER_HOLD
    assert FlightMode.from_px4(mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL, 0) is None
    assert FlightMode.from_px4(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL) is None


# ---------------------------------------------------------------- parameter protocol
def test_param_list_is_complete_with_count_and_indices_and_paced(rig: Rig) -> None:
    store_names = rig.ep.params.names()
    since = rig.mark()
    rig.gcs.mav.param_request_list_send(1, 1)
    per_poll: list[int] = []
    for _ in range(MAX_STEPS):
        before = len(rig.collect("PARAM_VALUE", since))
        rig.step()
        per_poll.append(len(rig.collect("PARAM_VALUE", since)) - before)
        if len(rig.collect("PARAM_VALUE", since)) >= len(store_names):
            break
    values = rig.collect("PARAM_VALUE", since)
    assert sorted(m.param_index for m in values) == list(range(len(store_names)))
    assert all(m.param_count == len(store_names) for m in values)
    assert all(m.param_type == mavlink.MAV_PARAM_TYPE_REAL32 for m in values)
    assert {m.param_index: m.param_id for m in values} == dict(enumerate(store_names))
    assert {m.param_id: m.param_value for m in values}["MPC_N"] == 20.0
    assert max(per_poll) <= rig.ep.config.params_per_poll  # paced, not one burst


def test_param_read_by_name_and_by_index(rig: Rig) -> None:
    since = rig.mark()
    rig.gcs.mav.param_request_read_send(1, 1, b"MPC_Q_PITCHRT", -1)
    m = rig.expect("PARAM_VALUE", lambda m: m.param_id == "MPC_Q_PITCHRT", since)
    assert m.param_value == 4e8 and m.param_index == rig.ep.params.index("MPC_Q_PITCHRT")
    rig.gcs.mav.param_request_read_send(1, 1, b"", 0)
    assert rig.expect("PARAM_VALUE", lambda m: m.param_index == 0, since).param_id == "MPC_N"


def test_param_set_is_applied_and_echoed(rig: Rig) -> None:
    since = rig.mark()
    rig.gcs.mav.param_set_send(1, 1, b"MPC_R", 0.02, mavlink.MAV_PARAM_TYPE_REAL32)
    m = rig.expect("PARAM_VALUE", lambda m: m.param_id == "MPC_R", since)
    assert m.param_value == to_float32(0.02) == rig.ep.params.get("MPC_R")
    assert rig.ep.stats.param_sets_accepted == 1


def test_int_param_set_accepts_real32_bytewise_int32_and_c_cast_int32(rig: Rig) -> None:
    store = rig.ep.params
    since = rig.mark()
    rig.gcs.mav.param_set_send(1, 1, b"MPC_N", 30.0, mavlink.MAV_PARAM_TYPE_REAL32)
    rig.expect("PARAM_VALUE", lambda m: m.param_id == "MPC_N" and m.param_value == 30.0, since)
    bytewise_25 = struct.unpack("<f", struct.pack("<i", 25))[0]  # PX4 / MAVSDK / QGC encoding
    rig.gcs.mav.param_set_send(1, 1, b"MPC_N", bytewise_25, mavlink.MAV_PARAM_TYPE_INT32)
    rig.expect("PARAM_VALUE", lambda m: m.param_id == "MPC_N" and m.param_value == 25.0, since)
    assert store.get("MPC_N") == 25
    rig.gcs.mav.param_set_send(1, 1, b"MPC_N", 22.0, mavlink.MAV_PARAM_TYPE_INT32)  # C-cast (pymavlink default)
    rig.expect("PARAM_VALUE", lambda m: m.param_id == "MPC_N" and m.param_value == 22.0, since)
    assert store.get("MPC_N") == 22


@pytest.mark.parametrize(
    "name, value, ptype, reason",
    [
        ("MPC_R", math.nan, mavlink.MAV_PARAM_TYPE_REAL32, "not finite"),
        ("MPC_N", 1000.0, mavlink.MAV_PARAM_TYPE_REAL32, "outside"),
        ("MPC_N", 20.5, mavlink.MAV_PARAM_TYPE_REAL32, "not an integer"),
        ("MPC_NC", 30.0, mavlink.MAV_PARAM_TYPE_REAL32, "must be <= MPC_N"),
        ("MPC_R", 0.5, mavlink.MAV_PARAM_TYPE_REAL64, "param_type 10 unsupported"),
    ],
)
def test_refused_param_set_echoes_the_old_value_and_says_why(
    rig: Rig, name: str, value: float, ptype: int, reason: str
) -> None:
    store = rig.ep.params
    old = store.get(name)
    since = rig.mark()
    rig.gcs.mav.param_set_send(1, 1, name.encode(), value, ptype)
    m = rig.expect("PARAM_VALUE", lambda m: m.param_id == name, since)
    assert m.param_value == old and store.get(name) == old
    rig.expect("STATUSTEXT", since=since)
    rig.step(2)
    (text,) = [t for t in rig.texts(since) if name in t]
    assert reason in text and text.startswith("param rejected") and len(text) <= 50
    assert rig.ep.stats.param_sets_refused == 1


def test_param_set_with_unknown_name_gets_statustext_and_no_value(rig: Rig) -> None:
    since = rig.mark()
    rig.gcs.mav.param_set_send(1, 1, b"NOT_A_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert "unknown 'NOT_A_PARAM'" in rig.expect("STATUSTEXT", since=since).text
    rig.step(10)
    assert rig.collect("PARAM_VALUE", since) == []


# ---------------------------------------------------------------- command protocol
def test_arm_is_accepted_and_the_next_heartbeat_has_the_armed_bit(rig: Rig) -> None:
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    ack = rig.ack_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, mavlink.MAV_COMP_ID_MISSIONPLANNER)
    assert rig.vehicle.calls == [("arm", True, False)]
    after_ack = rig.mark()
    hb = rig.expect("HEARTBEAT", since=after_ack, steps=1200)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert "armed" in rig.texts(since)  # state-change STATUSTEXT
    assert len(rig.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since)) == 1  # exactly one ack


def test_arm_force_magic_and_invalid_param1(rig: Rig) -> None:
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, float(PX4_FORCE_MAGIC))
    rig.ack_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since, mavlink.MAV_RESULT_ACCEPTED)
    assert rig.vehicle.calls[-1] == ("arm", False, True)
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.5)
    rig.ack_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since, mavlink.MAV_RESULT_DENIED)
    assert len(rig.vehicle.calls) == 1


def test_vehicle_refusal_is_passed_on_with_its_reason(rig: Rig) -> None:
    rig.vehicle.replies["arm"] = CommandOutcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "not landed")
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    rig.ack_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
    assert "not landed" in rig.expect("STATUSTEXT", since=since).text


def test_takeoff_altitude_rules_land_and_set_mode_call_the_vehicle(rig: Rig) -> None:
    since = rig.mark()
    cmd = mavlink.MAV_CMD_NAV_TAKEOFF
    rig.command(cmd, *([math.nan] * 7))  # MAVSDK: no altitude -> MIS_TAKEOFF_ALT
    rig.ack_for(cmd, since, mavlink.MAV_RESULT_ACCEPTED)
    rig.command(cmd, 0, 0, 0, 0, 0, 0, 15.0)  # MAVProxy: above home
    rig.command(cmd, 0, 0, 0, 0, 0, 0, HOME[2] + 20.0)  # QGroundControl: AMSL
    rig.gcs.mav.command_int_send(1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, cmd, 0, 0, 0, 0, 0, 0, 0, 0, 12.0)
    rig.command(cmd, 0, 0, 0, 0, 0, 0, -3.0)  # below home: refused
    rig.command(mavlink.MAV_CMD_NAV_LAND)
    rig.expect("COMMAND_ACK", lambda m: m.command == mavlink.MAV_CMD_NAV_LAND, since)
    takeoffs = [c[1] for c in rig.vehicle.calls if c[0] == "takeoff"]
    assert takeoffs == pytest.approx([10.0, 15.0, 20.0, 12.0])
    results = [m.result for m in rig.acks(cmd, since)]
    assert results == [mavlink.MAV_RESULT_ACCEPTED] * 4 + [mavlink.MAV_RESULT_DENIED]
    assert ("land",) in rig.vehicle.calls

    since = rig.mark()
    rig.gcs.set_mode("LOITER")  # what MAVProxy's "mode LOITER" calls: pymavlink's PX4 mapping -> DO_SET_MODE
    rig.ack_for(mavlink.MAV_CMD_DO_SET_MODE, since, mavlink.MAV_RESULT_ACCEPTED)
    assert rig.vehicle.calls[-1] == ("set_mode", FlightMode.HOVER_HOLD)
    rig.gcs.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FlightMode.LAND.custom_mode)
    rig.step(3)
    assert rig.vehicle.calls[-1] == ("set_mode", FlightMode.LAND)
    since = rig.mark()
    rig.gcs.set_mode("ALTCTL")
    rig.ack_for(mavlink.MAV_CMD_DO_SET_MODE, since, mavlink.MAV_RESULT_DENIED)


def test_inject_failure_is_denied_while_disabled_and_relayed_once_enabled(rig: Rig) -> None:
    cmd = mavlink.MAV_CMD_INJECT_FAILURE
    since = rig.mark()
    rig.command(cmd, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 1, 0.33)
    rig.ack_for(cmd, since, mavlink.MAV_RESULT_DENIED)
    assert "SYS_FAILURE_EN" in rig.expect("STATUSTEXT", since=since).text
    assert not [c for c in rig.vehicle.calls if c[0] == "inject_failure"]

    rig.gcs.mav.param_set_send(1, 1, b"SYS_FAILURE_EN", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    rig.expect("PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN" and m.param_value == 1.0, since)
    rig.vehicle.replies["inject_failure"] = PendingCommand("relay-1")
    since = rig.mark()
    rig.command(cmd, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 1, 0.33)
    rig.ack_for(cmd, since, mavlink.MAV_RESULT_IN_PROGRESS)
    rig.command(cmd, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 1, 0.33, confirmation=1)  # retry
    rig.step(5)
    assert rig.vehicle.calls == [("inject_failure", 1, mavlink.FAILURE_TYPE_WRONG, pytest.approx(0.33))]
    assert rig.ep.pending_tokens() == ("relay-1",)
    assert rig.ep.complete("relay-1", mavlink.MAV_RESULT_ACCEPTED)
    rig.ack_for(cmd, since, mavlink.MAV_RESULT_ACCEPTED)
    assert [m.result for m in rig.acks(cmd, since)] == [mavlink.MAV_RESULT_IN_PROGRESS] * 2 + [
        mavlink.MAV_RESULT_ACCEPTED]
    assert not rig.ep.complete("relay-1", mavlink.MAV_RESULT_ACCEPTED)  # already done
    assert rig.ep.stats.duplicate_commands == 1 and rig.ep.stats.late_completions == 1


@pytest.mark.parametrize(
    "p, result, call",
    [
        ((mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 4, 0), mavlink.MAV_RESULT_ACCEPTED,
         ("inject_failure", 4, mavlink.FAILURE_TYPE_OFF, 0.0)),
        ((mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OK, 0, 0), mavlink.MAV_RESULT_ACCEPTED,
         ("inject_failure", 0, mavlink.FAILURE_TYPE_OK, None)),
        ((mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 6, math.nan), mavlink.MAV_RESULT_ACCEPTED,
         ("inject_failure", 6, mavlink.FAILURE_TYPE_WRONG, to_float32(0.33))),  # MAVSDK: no param4 -> SYS_FAIL_PWR
        ((mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_OFF, 0, 0), mavlink.MAV_RESULT_UNSUPPORTED, None),
        ((mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_STUCK, 1, 0), mavlink.MAV_RESULT_UNSUPPORTED, None),
        ((mavlink.FAILURE_UNIT_SYSTEM_MOTOR, 42, 1, 0), mavlink.MAV_RESULT_DENIED, None),
        ((mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 7, 0), mavlink.MAV_RESULT_DENIED, None),
        ((mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 1, 1.5), mavlink.MAV_RESULT_DENIED, None),
    ],
)
def test_inject_failure_parameter_encoding(rig: Rig, p: tuple, result: int, call: tuple | None) -> None:
    assert rig.ep.params.set("SYS_FAILURE_EN", 1).ok
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_INJECT_FAILURE, *p)
    rig.ack_for(mavlink.MAV_CMD_INJECT_FAILURE, since, result)
    assert rig.vehicle.calls == ([call] if call else [])


def test_pending_command_that_never_completes_times_out_with_failed(rig: Rig) -> None:
    rig.vehicle.replies["land"] = PendingCommand(("land", 1))
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_NAV_LAND)
    rig.ack_for(mavlink.MAV_CMD_NAV_LAND, since, mavlink.MAV_RESULT_IN_PROGRESS)
    rig.step(int(rig.ep.config.pending_timeout_s / 0.01) + 5, dt=0.01)
    rig.ack_for(mavlink.MAV_CMD_NAV_LAND, since, mavlink.MAV_RESULT_FAILED)
    assert rig.ep.stats.pending_timeouts == 1 and rig.ep.pending_tokens() == ()


def test_unsupported_command_is_answered_unsupported(rig: Rig) -> None:
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    rig.ack_for(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, since, mavlink.MAV_RESULT_UNSUPPORTED)
    rig.gcs.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    rig.ack_for(mavlink.MAV_CMD_DO_REPOSITION, since, mavlink.MAV_RESULT_UNSUPPORTED)


def test_commands_for_other_systems_or_components_are_not_acked(rig: Rig) -> None:
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target=(2, 1))
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target=(1, mavlink.MAV_COMP_ID_CAMERA))
    rig.step(20)
    assert rig.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since) == [] and rig.vehicle.calls == []
    assert rig.ep.stats.commands_ignored_other_target == 2
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target=(0, 0))  # broadcast: ours to answer
    rig.ack_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since, mavlink.MAV_RESULT_ACCEPTED)


def test_vehicle_exceptions_become_failed_acks_and_are_counted(rig: Rig) -> None:
    rig.vehicle.replies["land"] = RuntimeError("commander bug")
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_NAV_LAND)
    rig.ack_for(mavlink.MAV_CMD_NAV_LAND, since, mavlink.MAV_RESULT_FAILED)
    assert rig.ep.stats.handler_errors == 1 and "commander bug" in rig.ep.stats.last_handler_error
    rig.vehicle.telemetry_error = RuntimeError("no state")
    since = rig.mark()
    rig.step(1100)
    assert rig.collect("HEARTBEAT", since) and rig.ep.stats.telemetry_errors > 0
    assert rig.collect("ATTITUDE", since) == []  # no stale state while telemetry is failing


# ---------------------------------------------------------------- bad input
def test_random_bytes_and_a_bad_crc_never_break_the_link_or_change_a_parameter(rig: Rig) -> None:
    rng = np.random.default_rng(7)
    for _ in range(30):
        rig.gcs.write(rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
    good = rig.gcs.mav.param_set_encode(1, 1, b"MPC_N", 50.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(rig.gcs.mav)
    bad = bytearray(good)
    bad[-1] ^= 0x5A
    rig.gcs.write(bytes(bad))
    rig.gcs.write(good[: len(good) // 2])  # truncated
    rig.gcs.write(bytes([0xFD, 0xFF, 0x00]) + b"\x00" * 20)  # absurd length
    rig.step(20)
    stats = rig.ep.stats
    assert stats.rx_bad_crc >= 1 and stats.rx_bad_data >= 30
    assert rig.ep.params.get("MPC_N") == 20
    since = rig.mark()
    rig.gcs.mav.param_request_read_send(1, 1, b"MPC_N", -1)
    assert rig.expect("PARAM_VALUE", lambda m: m.param_id == "MPC_N", since).param_value == 20.0


def test_malformed_fields_are_refused_without_errors(rig: Rig) -> None:
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, math.nan, math.inf)
    rig.ack_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, since, mavlink.MAV_RESULT_DENIED)
    rig.command(mavlink.MAV_CMD_DO_SET_MODE, math.nan, math.nan, math.nan)
    rig.ack_for(mavlink.MAV_CMD_DO_SET_MODE, since, mavlink.MAV_RESULT_DENIED)
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, 1000.0)
    rig.ack_for(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, since, mavlink.MAV_RESULT_DENIED)
    rig.gcs.mav.param_set_send(1, 1, b"\xff\xfe\x00", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    rig.gcs.mav.param_set_send(1, 1, b"MPC_N", 1.0, 77)
    rig.gcs.mav.param_request_read_send(1, 1, b"", 30000)
    rig.step(20)
    assert rig.ep.stats.handler_errors == 0
    assert rig.ep.params.get("MPC_N") == 20 and rig.vehicle.calls == []


def test_sequence_gaps_are_counted_per_remote_system(rig: Rig) -> None:
    rig.gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    rig.gcs.mav.seq = (rig.gcs.mav.seq + 3) % 256  # three packets "lost"
    rig.gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    rig.step(5)
    assert rig.ep.stats.seq_gaps.get(255) == 3


# ---------------------------------------------------------------- mission protocol
def test_mission_protocol_reports_an_empty_mission_for_every_type(rig: Rig) -> None:
    since = rig.mark()
    for mission_type in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_FENCE,
                         mavlink.MAV_MISSION_TYPE_RALLY):
        rig.gcs.mav.mission_request_list_send(1, 1, mission_type)
        m = rig.expect("MISSION_COUNT", lambda m, t=mission_type: m.mission_type == t, since)
        assert m.count == 0 and m.target_system == 255
    rig.gcs.mav.mission_clear_all_send(1, 1, 0)
    assert rig.expect("MISSION_ACK", since=since).type == mavlink.MAV_MISSION_ACCEPTED
    since = rig.mark()
    rig.gcs.mav.mission_count_send(1, 1, 3, 0)
    assert rig.expect("MISSION_ACK", since=since).type == mavlink.MAV_MISSION_UNSUPPORTED
    since = rig.mark()
    rig.gcs.mav.mission_count_send(1, 1, 0, 0)
    assert rig.expect("MISSION_ACK", since=since).type == mavlink.MAV_MISSION_ACCEPTED


# ---------------------------------------------------------------- streams and rates
def _count_over(rig: Rig, mtype: str, seconds: float, dt: float = 0.005) -> int:
    since = rig.mark()
    rig.step(int(round(seconds / dt)), dt=dt)
    return len(rig.collect(mtype, since))


def test_set_message_interval_changes_a_stream_rate_in_sim_time(rig: Rig) -> None:
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    assert abs(_count_over(rig, "ATTITUDE", 2.0) - 100) <= 1  # GCS_RATE_ATT 50 Hz
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000)  # 10 Hz
    rig.ack_for(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, since, mavlink.MAV_RESULT_ACCEPTED)
    assert abs(_count_over(rig, "ATTITUDE", 2.0) - 20) <= 1
    assert rig.ep.message_interval_us("api", att) == 20_000  # per link: the API link is unchanged
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, att)
    assert rig.expect("MESSAGE_INTERVAL", since=since).interval_us == 100_000
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1)
    rig.step(3)
    assert _count_over(rig, "ATTITUDE", 1.0) == 0
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0)  # back to the default
    rig.step(3)
    assert abs(_count_over(rig, "ATTITUDE", 2.0) - 100) <= 1
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)  # not a stream
    rig.ack_for(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, since, mavlink.MAV_RESULT_DENIED)


def test_an_interval_message_interval_cannot_carry_back_is_refused_before_the_ack(rig: Rig) -> None:
    """Issue 13: 1e30 us was ACCEPTED, then GET_MESSAGE_INTERVAL was ACKed with no MESSAGE_INTERVAL after it."""
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    for bad in (1e30, 2.0**31, math.inf, math.nan, -5.0):
        since = rig.mark()
        rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, bad)
        rig.ack_for(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, since, mavlink.MAV_RESULT_DENIED)
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 2.0**31 - 128)  # the largest float32 below 2^31
    rig.ack_for(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, since, mavlink.MAV_RESULT_ACCEPTED)
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, att)
    assert rig.expect("MESSAGE_INTERVAL", since=since).interval_us == 2**31 - 128
    assert rig.ep.stats.handler_errors == 0


def test_rate_parameter_sets_the_default_rate(rig: Rig) -> None:
    assert rig.ep.params.set("GCS_RATE_ATT", 5.0).ok
    rig.step(2)
    assert abs(_count_over(rig, "ATTITUDE_QUATERNION", 2.0) - 10) <= 1
    assert rig.ep.params.set("GCS_RATE_ATT", 0.0).ok
    rig.step(2)
    assert _count_over(rig, "ATTITUDE", 1.0) == 0


def _flying_telemetry() -> VehicleTelemetry:
    base = VehicleTelemetry.idle_on_ground(12_345_678, *HOME)
    return replace(
        base,
        armed=True,
        landed_state=mavlink.MAV_LANDED_STATE_IN_AIR,
        system_status=mavlink.MAV_STATE_CRITICAL,
        flight_mode=FlightMode.HOVER_HOLD,
        position_ned_m=(100.0, -50.0, -20.0),
        velocity_ned_m_s=(1.0, 2.0, -0.5),
        yaw_rad=-math.pi / 2,
        rotor_speed_rad_s=(69.6, 113.2, 106.6, 106.6, 113.2, 69.6),
        motor_power_W=(20e3, 70e3, 65e3, 65e3, 70e3, 20e3),
        motor_power_limited=(True, False, False, False, False, True),
        motor_voltage_V=(400.0,) * 6,
        detected_failure=DetectedFailure(1, 0.33),
    )


def test_streams_carry_position_motor_and_failure_state(rig: Rig) -> None:
    rig.vehicle.tel = _flying_telemetry()
    since = rig.mark()
    g = rig.expect("GLOBAL_POSITION_INT", since=since)
    lat, lon, alt = ned_to_global(100.0, -50.0, -20.0, *HOME)
    assert lat - HOME[0] == pytest.approx(math.degrees(100.0 / EARTH_RADIUS_M))
    assert (g.lat, g.lon, g.alt, g.relative_alt) == (round(lat * 1e7), round(lon * 1e7), 508_000, 20_000)
    assert (g.vx, g.vy, g.vz, g.hdg) == (100, 200, -50, 27000)
    assert g.time_boot_ms == 12_345
    lp = rig.expect("LOCAL_POSITION_NED", since=since)
    assert (lp.x, lp.y, lp.z) == (100.0, -50.0, -20.0)
    esc = rig.expect("ESC_TELEMETRY_1_TO_4", since=since)
    assert esc.rpm[0] == round(69.6 * 60 / (2 * math.pi)) and esc.voltage[0] == 40000
    assert esc.current[1] == round(70e3 / 400.0 * 100)  # current = power / voltage when not measured
    esc2 = rig.expect("ESC_TELEMETRY_5_TO_8", since=since)
    assert esc2.rpm[1] == round(69.6 * 60 / (2 * math.pi)) and esc2.rpm[2:] == [0, 0]
    def named(mtype: str, name: str) -> float:
        return rig.expect(mtype, lambda m: m.name == name, since).value

    assert named("NAMED_VALUE_INT", "MOT_PLIM") == 0b100001 and named("NAMED_VALUE_INT", "FD_MOTOR") == 1
    assert named("NAMED_VALUE_FLOAT", "MOT2_PWR") == 70e3
    assert named("NAMED_VALUE_FLOAT", "FD_PWR") == pytest.approx(0.33)
    st = rig.expect("SYS_STATUS", since=since, steps=1200)  # 2 Hz
    assert st.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert not st.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert rig.expect("EXTENDED_SYS_STATE", since=since, steps=1200).landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    hud = rig.expect("VFR_HUD", since=since)
    assert hud.alt == pytest.approx(508.0) and hud.climb == pytest.approx(0.5) and hud.heading == 270
    hb = rig.expect("HEARTBEAT", since=since, steps=1200)
    assert mavutil.mode_string_v10(hb) == "LOITER" and hb.system_status == mavlink.MAV_STATE_CRITICAL


def test_state_changes_are_reported_as_statustext(rig: Rig) -> None:
    since = rig.mark()
    rig.vehicle.tel = _flying_telemetry()
    rig.step(30)
    texts = rig.texts(since)
    assert "motor 1 lost power: 33% left" in texts
    assert "armed" in texts and "in air" in texts and "flight mode: HOVER_HOLD (AUTO.LOITER)" in texts
    crit = [m for m in rig.collect("STATUSTEXT", since) if "lost power" in m.text]
    assert crit[0].severity == mavlink.MAV_SEVERITY_CRITICAL
    since = rig.mark()
    rig.vehicle.tel = replace(rig.vehicle.tel, detected_failure=DetectedFailure(1, 0.34))  # jitter: not reported
    rig.step(30)
    rig.vehicle.tel = replace(rig.vehicle.tel, detected_failure=None)
    rig.step(30)
    assert rig.texts(since) == ["motor failure cleared"]


def test_request_message_autopilot_version_home_and_legacy_capabilities(rig: Rig) -> None:
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, since, mavlink.MAV_RESULT_ACCEPTED)
    caps = rig.expect("AUTOPILOT_VERSION", since=since).capabilities
    for bit in ("MAVLINK2", "COMMAND_INT", "PARAM_ENCODE_BYTEWISE", "MISSION_INT"):
        assert caps & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{bit}")
    for bit in ("SET_ATTITUDE_TARGET", "FTP", "MISSION_FENCE", "PARAM_ENCODE_C_CAST"):
        assert not caps & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{bit}")
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    home = rig.expect("HOME_POSITION", since=since)
    assert home.altitude == 488_000
    assert home.latitude == round(HOME[0] * 1e7) and home.longitude == round(HOME[1] * 1e7)
    since = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    rig.expect("AUTOPILOT_VERSION", since=since)
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_PARAM_VALUE, 1)
    assert rig.expect("PARAM_VALUE", since=since).param_id == "MPC_NC"
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345)
    rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, since, mavlink.MAV_RESULT_DENIED)


# ---------------------------------------------------------------- statustext
def test_long_statustext_is_sent_in_chunks_with_a_shared_id(rig: Rig) -> None:
    text = "".join(chr(ord("a") + i % 26) for i in range(120))
    since = rig.mark()
    rig.ep.statustext(mavlink.MAV_SEVERITY_INFO, text)
    rig.ep.statustext(mavlink.MAV_SEVERITY_INFO, "short")
    rig.step(2)
    msgs = rig.collect("STATUSTEXT", since)
    chunks = [m for m in msgs if m.id != 0]
    assert [m.chunk_seq for m in chunks] == [0, 1, 2] and len({m.id for m in chunks}) == 1
    assert "".join(m.text for m in chunks) == text
    assert [m.text for m in msgs if m.id == 0] == ["short"]


def test_statustext_exact_multiple_of_50_bytes_ends_with_an_empty_chunk() -> None:
    assert [len(c) for c in _statustext_chunks("x" * 100)] == [50, 50, 0]
    assert [len(c) for c in _statustext_chunks("x" * 50)] == [50]
    assert len(_statustext_chunks("y" * 20000)) == 255


def test_statustext_rejects_a_bad_severity(rig: Rig) -> None:
    with pytest.raises(ValueError):
        rig.ep.statustext(9, "x")


# ---------------------------------------------------------------- addressing
def test_replies_go_to_the_port_a_client_actually_sends_from(rig: Rig) -> None:
    ep_port = rig.ep.local_address("gcs")[1]
    other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ep_port}", source_system=254, dialect="ardupilotmega")
    try:
        other.mav.param_request_read_send(1, 1, b"RC_TAU", -1)
        other_port = other.port.getsockname()[1]
        for _ in range(MAX_STEPS):
            rig.step()
            m = other.recv_match(type="PARAM_VALUE", blocking=False)
            if m is not None:
                break
        assert m is not None and m.param_id == "RC_TAU"
        assert rig.ep.remote_address("gcs") == ("127.0.0.1", other_port)
    finally:
        other.close()


def test_the_api_link_streams_independently(rig: Rig) -> None:
    rig.step(50)
    datagrams = []
    for _ in range(10_000):
        try:
            datagrams.append(rig.api_sink.recv(65535))
        except BlockingIOError:
            break
    parser = mavlink.MAVLink(None)
    types = {m.get_type() for d in datagrams for m in (parser.parse_buffer(d) or [])}
    assert {"HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT"} <= types


def test_time_going_backwards_restarts_the_schedules(rig: Rig) -> None:
    rig.step(100, dt=0.01)
    rig.t = 0.0
    since = rig.mark()
    rig.step(5)
    assert rig.ep.stats.time_resets == 1 and rig.collect("HEARTBEAT", since)


@pytest.mark.parametrize(
    "link, match",
    [
        (LinkConfig("x", "127.0.0.1", 0, "10.0.0.1", 14550), "not a loopback"),
        (LinkConfig("x", "0.0.0.0", 0, "127.0.0.1", 14550), "not a loopback"),
        (LinkConfig("x", "127.0.0.1", 0, "239.255.145.50", 14550), "multicast"),
        (LinkConfig("x", "127.0.0.1", 0, "localhost", 14550), "not an IP"),
    ],
)
def test_non_loopback_addresses_are_refused_by_default(link: LinkConfig, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GcsConfig(links=(link,))


def test_multicast_is_refused_even_with_the_non_loopback_flag() -> None:
    with pytest.raises(ValueError, match="multicast"):
        GcsConfig(links=(LinkConfig("x", "127.0.0.1", 0, "224.0.0.1", 14550),), allow_non_loopback=True)
    GcsConfig(links=(LinkConfig("x", "127.0.0.1", 0, "10.0.0.1", 14550),), allow_non_loopback=True)


def test_config_rejects_zero_system_id_and_duplicate_links() -> None:
    with pytest.raises(ValueError, match="system_id"):
        GcsConfig(system_id=0)
    with pytest.raises(ValueError, match="unique"):
        GcsConfig(links=(LinkConfig("a", bind_port=0), LinkConfig("a", bind_port=0)))


def test_default_config_uses_px4_sitl_ports() -> None:
    cfg = GcsConfig()
    ports = {lk.name: (lk.bind_port, lk.remote_port) for lk in cfg.links}
    assert ports == {"gcs": (18570, 14550), "api": (14580, 14540)}
    assert (cfg.system_id, cfg.component_id) == (1, 1)


def _index(inbox: list, m) -> int:
    """Where message ``m`` itself (not an equal one) sits in ``inbox``."""
    return next(i for i, x in enumerate(inbox) if x is m)


def test_what_qgroundcontrol_asks_on_connecting_is_answered_without_text_to_the_pilot(rig: Rig) -> None:
    """QGroundControl's connect conversation, in its order: heartbeat as a GCS, PROTOCOL_VERSION (both
    ways), AUTOPILOT_VERSION, COMPONENT_METADATA (and COMPONENT_INFORMATION, which it asks for only when
    COMPONENT_METADATA fails), HOME_POSITION, SYSTEM_TIME, BATTERY_STATUS, the three mission lists, the
    parameters. Each is answered as PX4 answers it (ACCEPTED and PROTOCOL_VERSION 200 both ways; ACCEPTED and
    COMPONENT_METADATA naming the general metadata file, whose download over FTP is
    tests/test_gcs_component_metadata.py; UNSUPPORTED for the deprecated COMPONENT_INFORMATION), and none puts
    a STATUSTEXT in front of the pilot."""
    since = rig.mark()
    rig.gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    # PROTOCOL_VERSION (300) is not in pymavlink 2.4.50's definitions; the endpoint sends it from the generated
    # dialect, after the ACK, both ways. Our ardupilotmega parser hands it on as UNKNOWN_300: the dialect's
    # parser reads it. QGroundControl takes max_version >= 200 as "speak MAVLink 2".
    for command, param1 in ((mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1), (mavlink.MAV_CMD_REQUEST_MESSAGE, 300)):
        mark = rig.mark()
        rig.command(command, param1)
        ack = rig.ack_for(command, mark, mavlink.MAV_RESULT_ACCEPTED)
        frame = rig.expect("UNKNOWN_300", since=mark)
        assert _index(rig.inbox, ack) < _index(rig.inbox, frame)
        pv = decode_protocol_version(frame.get_msgbuf())
        assert pv is not None and (pv.get_srcSystem(), pv.get_srcComponent()) == (1, 1)
        assert (pv.version, pv.min_version, pv.max_version) == (200, 200, 200)
        assert list(pv.spec_version_hash) == [0] * 8 and list(pv.library_version_hash) == [0] * 8
        assert len(rig.collect("UNKNOWN_300", mark)) == 1
    since_pv = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    caps = rig.expect("AUTOPILOT_VERSION", since=since_pv).capabilities
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    # COMPONENT_METADATA (397, not in pymavlink 2.4.50: from the generated dialect, after the ACK; our parser
    # hands it on as UNKNOWN_397), then COMPONENT_INFORMATION (395, deprecated): UNSUPPORTED, no message.
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 397)
    ack = rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, mark, mavlink.MAV_RESULT_ACCEPTED)
    frame = rig.expect("UNKNOWN_397", since=mark)
    assert _index(rig.inbox, ack) < _index(rig.inbox, frame) and len(rig.collect("UNKNOWN_397", mark)) == 1
    cm = decode_component_metadata(frame.get_msgbuf())
    assert cm is not None and cm.uri == "mftp://[;comp=1]/component_information/general.json"
    assert cm.file_crc == rig.ep.component_metadata.general_crc
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 395)
    rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, mark, mavlink.MAV_RESULT_UNSUPPORTED)
    rig.step(5)
    assert [m.get_type() for m in rig.inbox[mark:] if m.get_type().startswith("UNKNOWN_")] == []
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    rig.expect("HOME_POSITION", since=mark)
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME)
    rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, mark, mavlink.MAV_RESULT_ACCEPTED)
    st = rig.expect("SYSTEM_TIME", since=mark)
    assert abs(st.time_unix_usec / 1e6 - time.time()) < 60 and st.time_boot_ms == rig.vehicle.tel.time_usec // 1000
    # BATTERY_STATUS: not yet known (no supply report), then the pack on the ground, full at 902.88 V.
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS)
    rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, mark, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
    rig.vehicle.tel = replace(rig.vehicle.tel, battery_voltage_V=902.88, battery_current_A=0.0, battery_remaining=1.0,
                              battery_time_remaining_s=math.inf, battery_temperature_degC=25.0,
                              battery_charge_state=mavlink.MAV_BATTERY_CHARGE_STATE_OK)
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS)
    rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, mark, mavlink.MAV_RESULT_ACCEPTED)
    bat = rig.expect("BATTERY_STATUS", since=mark)
    volts = [v for v in bat.voltages if v != 65535] + [v for v in bat.voltages_ext if v != 0]
    assert sum(volts) == 902880 and volts[:13] == [65534] * 13 and len(volts) == 14  # split as the message says
    assert bat.battery_remaining == 100 and bat.current_battery == 0 and bat.time_remaining == 0  # 0: not drawing
    assert bat.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_OK and bat.temperature == 2500
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345)  # a message the vehicle does not have: DENIED, once
    rig.step(20)
    assert [a.result for a in rig.acks(mavlink.MAV_CMD_REQUEST_MESSAGE, mark)] == [mavlink.MAV_RESULT_DENIED]
    for mission_type in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_FENCE,
                         mavlink.MAV_MISSION_TYPE_RALLY):
        rig.gcs.mav.mission_request_list_send(1, 1, mission_type)
        rig.expect("MISSION_COUNT", lambda m, t=mission_type: m.mission_type == t, mark)
    rig.gcs.mav.param_request_list_send(1, 1)
    rig.expect("PARAM_VALUE", lambda m: m.param_index == m.param_count - 1, mark, steps=MAX_STEPS * 4)
    assert rig.texts(since) == []


def test_system_time_streams_at_1_hz(rig: Rig) -> None:
    since = rig.mark()
    rig.step(400, dt=0.01)  # 4 s of sim time
    n = len(rig.collect("SYSTEM_TIME", since))
    assert 3 <= n <= 5


_INT_TYPES = (mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT16,
              mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32)


def _set_as_the_endpoint_does(store, name: str, raw: float, ptype: int):
    """The endpoint's PARAM_SET path without the socket: decode by the claimed type, then the store's checks."""
    from autopilot.gcs.param_protocol import decode_param_set_value

    value, reason = decode_param_set_value(store, name, raw, ptype)
    return (False, reason) if value is None else (store.set(name, value).ok, "")


def test_nan_and_inf_under_every_integer_type_are_refused_for_every_parameter():
    """Issue 13: NaN or inf sent as UINT8/16 read as 0 and as INT32 as 2143289344 by their bytes."""
    from autopilot.tunables import default_store

    store = default_store()
    before = {n: store.get(n) for n in store.names()}
    for name in store.names():
        for ptype in _INT_TYPES:
            for raw in (math.nan, math.inf, -math.inf):
                ok, reason = _set_as_the_endpoint_does(store, name, raw, ptype)
                assert not ok and "not finite" in reason, (name, ptype, raw)
    assert {n: store.get(n) for n in store.names()} == before


def test_a_float_under_a_narrow_integer_type_is_not_read_off_its_low_bytes():
    """0.5 as UINT8 has a zero low byte: it is neither a bytewise UINT8 (its other bytes are not zero) nor an
    integer, so it is refused; MAVProxy's C-cast 1.0 as UINT8 is 1, not the 0 of its low byte."""
    from autopilot.tunables import default_store

    store = default_store()
    old = store.get("GCS_RATE_ATT")
    ok, reason = _set_as_the_endpoint_does(store, "GCS_RATE_ATT", 0.5, mavlink.MAV_PARAM_TYPE_UINT8)
    assert not ok and "not a UINT8 value" in reason and store.get("GCS_RATE_ATT") == old
    assert _set_as_the_endpoint_does(store, "GCS_RATE_ATT", 1.0, mavlink.MAV_PARAM_TYPE_UINT8)[0]
    assert store.get("GCS_RATE_ATT") == 1.0
    bytewise_7 = struct.unpack("<f", struct.pack("<I", 7))[0]  # QGC / MAVSDK: the integer in the float's bytes
    assert _set_as_the_endpoint_does(store, "GCS_RATE_ATT", bytewise_7, mavlink.MAV_PARAM_TYPE_UINT8)[0]
    assert store.get("GCS_RATE_ATT") == 7.0


def test_a_float_parameter_is_never_read_off_the_bits_of_its_value():
    """Found by bench/hostile.py: 1e30 sent as INT32 has the bits of 1900671690, inside the MPC_Q_* weights'
    range, so one packet per weight set them all to 1.9e9. A float parameter takes the float or nothing."""
    from autopilot.tunables import default_store

    store = default_store()
    floats = [n for n in store.names() if store.definition(n).kind == "float"]
    before = {n: store.get(n) for n in store.names()}
    for name in floats:
        for ptype in (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32):
            for raw in (1e30, -1e30, 3.4e38, -2.5e-30):
                ok, _ = _set_as_the_endpoint_does(store, name, raw, ptype)
                assert not ok, (name, ptype, raw)
    assert {n: store.get(n) for n in store.names()} == before
    assert _set_as_the_endpoint_does(store, "MPC_Q_VZ", 2e6, mavlink.MAV_PARAM_TYPE_INT32)[0]  # a C-cast integer
    assert store.get("MPC_Q_VZ") == 2e6


def test_ten_thousand_random_parameter_sets_leave_every_value_finite_and_in_range():
    from autopilot.tunables import default_store

    store = default_store()
    rng = np.random.default_rng(13)
    names = list(store.names())
    types = (mavlink.MAV_PARAM_TYPE_REAL32, *_INT_TYPES, mavlink.MAV_PARAM_TYPE_REAL64)
    accepted = 0
    for _ in range(10_000):
        name = names[rng.integers(len(names))]
        kind = rng.integers(4)
        if kind == 0:  # any 32-bit pattern as the float: NaNs, infinities, denormals, huge values
            raw = struct.unpack("<f", struct.pack("<I", int(rng.integers(2**32))))[0]
        elif kind == 1:  # a plausible number
            raw = float(rng.normal(0.0, 10.0 ** rng.integers(-3, 7)))
        elif kind == 2:  # a small integer
            raw = float(rng.integers(-300, 300))
        else:
            raw = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e38)[rng.integers(6)]
        ok, _ = _set_as_the_endpoint_does(store, name, raw, int(types[rng.integers(len(types))]))
        accepted += ok
    for name in names:
        d, v = store.definition(name), store.get(name)
        assert math.isfinite(v) and d.min <= v <= d.max, (name, v)
        assert not d.is_int or v == int(v), (name, v)
    assert 100 < accepted < 9_000  # both outcomes were exercised


def test_nan_as_uint8_over_the_link_is_refused_with_the_old_value_echoed(rig: Rig) -> None:
    old = rig.ep.params.get("RC_A16")
    since = rig.mark()
    rig.gcs.mav.param_set_send(1, 1, b"RC_A16", math.nan, mavlink.MAV_PARAM_TYPE_UINT8)
    m = rig.expect("PARAM_VALUE", lambda m: m.param_id == "RC_A16", since)
    assert m.param_value == pytest.approx(old) and rig.ep.params.get("RC_A16") == old
    rig.step(2)
    assert any("RC_A16" in t and "not finite" in t for t in rig.texts(since))
