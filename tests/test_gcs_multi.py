"""One pilot, many observers (issue 13, item 4): telemetry to every ground station heard from recently and to
the default remote, flight-changing commands from the controlling ground station only, a documented hand-over,
per-address budgets, rate-limited refusals that never echo a client's text.

In process against ``GcsEndpoint`` over real UDP on 127.0.0.1, with the monotonic clock injected (silence and
expiry are driven by the test, so every run is the same); one run of the real two processes for the rates and
the arm / disarm rule end to end.
"""

from __future__ import annotations

import contextlib
import math
import re
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs import GcsConfig, GcsEndpoint, LinkConfig
from autopilot.gcs.param_protocol import printable_name
from autopilot.gcs.peers import ControlArbiter, PeerTable, RateLimiter
from autopilot.tunables import default_store
from tests.procs import stack
from tests.test_gcs_endpoint import FakeVehicle
from tests.test_signing import Station

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
ATT_HZ = 50.0  # GCS_RATE_ATT's default


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@dataclass
class MRig:
    ep: GcsEndpoint
    vehicle: FakeVehicle
    clock: FakeClock
    a: Station  # on the default remote
    b: Station  # another ground station, from its own port
    t: float = 0.0

    def step(self, n: int = 1, dt: float = 0.001, advance_clock: bool = True) -> None:
        for _ in range(n):
            self.t += dt
            if advance_clock:
                self.clock.t += dt
            self.ep.poll(self.t)
            self.a.drain()
            self.b.drain()

    def until(self, pred, steps: int = 400) -> None:
        for _ in range(steps):
            if pred():
                return
            self.step()
        raise AssertionError("condition not reached")

    def command(self, st: Station, cmd: int, *p: float) -> int:
        """Send a COMMAND_LONG from ``st`` and return the result of its ACK."""
        since = len(st.inbox)
        p = tuple(p) + (0.0,) * (7 - len(p))
        st.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        self.until(lambda: st.of("COMMAND_ACK", since, lambda m: m.command == cmd))
        return st.of("COMMAND_ACK", since, lambda m: m.command == cmd)[0].result

    def heartbeat(self, st: Station) -> None:
        st.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


@contextlib.contextmanager
def multi_rig(**overrides) -> Iterator[MRig]:
    with contextlib.ExitStack() as es:
        sa, sb = _socket(), _socket()
        es.callback(sa.close)
        es.callback(sb.close)
        clock = FakeClock()
        cfg = GcsConfig(links=(LinkConfig("gcs", "127.0.0.1", 0, "127.0.0.1", sa.getsockname()[1]),), **overrides)
        vehicle = FakeVehicle()
        ep = GcsEndpoint(vehicle, default_store(), cfg, clock=clock)
        es.callback(ep.close)
        dest = ep.local_address("gcs")
        rig = MRig(ep, vehicle, clock, Station(sa, dest, None), Station(sb, dest, None, sysid=255))
        rig.until(lambda: rig.a.of("HEARTBEAT"))
        yield rig


def _rate_hz(msgs: list) -> float:
    """Messages per second of vehicle time (time_boot_ms), over the span they cover."""
    if len(msgs) < 2:
        return 0.0
    span_s = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
    return (len(msgs) - 1) / span_s if span_s > 0 else math.inf


# ------------------------------------------------------------------------------------------ pure cores
def test_peer_table_is_bounded_keeps_the_default_and_never_evicts_the_pinned_one():
    table = PeerTable(("127.0.0.1", 14550), lambda addr: object(), max_peers=3, timeout_s=5.0)
    pilot = ("127.0.0.1", 40000)
    table.heard(pilot, 0.0, lambda a: False)
    for port in range(40001, 40011):
        table.heard(("127.0.0.1", port), 0.1, lambda a: a == pilot)
    addrs = [d.addr for d in table.destinations()]
    assert addrs[0] == ("127.0.0.1", 14550) and pilot in addrs and len(addrs) == 4 and table.evictions == 8
    table.expire(5.2, lambda a: a == pilot)  # everyone silent > 5 s: only the default and the pinned pilot stay
    assert [d.addr for d in table.destinations()] == [("127.0.0.1", 14550), pilot]
    with pytest.raises(ValueError):
        PeerTable(("127.0.0.1", 1), lambda a: None, max_peers=0, timeout_s=1.0)


def test_control_goes_to_the_first_then_passes_on_silence_or_take_over_only():
    arb = ControlArbiter(3.0)
    a, b = ("gcs", "127.0.0.1", 1), ("gcs", "127.0.0.1", 2)
    assert arb.request(a, 0.0) == (True, "")  # nobody had it: taken silently
    assert arb.request(b, 1.0) == (False, "denied: another GCS has control")
    arb.heard(a, 2.9)
    assert arb.request(b, 5.8)[0] is False  # a spoke at 2.9 s: still in control at 5.8 s
    ok, text = arb.request(b, 6.0)
    assert ok and text == "pilot: GCS 127.0.0.1:2 has control (127.0.0.1:1 silent)"
    assert arb.take_over(a, 6.1) == "pilot: GCS 127.0.0.1:1 took over from 127.0.0.1:2"
    assert not arb.release(b, 6.2) and arb.release(a, 6.2) and arb.active(6.2) is None
    arb.heard(a, 6.25)  # a heartbeat after the release does not give control back
    assert arb.active(6.25) is None
    assert arb.request(b, 6.3) == (True, "pilot: GCS 127.0.0.1:2 has control (127.0.0.1:1 released)")
    arb.release(b, 6.4)
    assert arb.request(b, 6.5) == (True, "")  # taken back by the one that released it: nothing to tell


def test_rate_limiter_allows_a_burst_then_the_rate():
    rl = RateLimiter(rate_per_s=1.0, burst=5, max_keys=4)
    assert [rl.allow("x", 0.0) for _ in range(8)] == [True] * 5 + [False] * 3
    assert rl.allow("x", 0.5) is False and rl.allow("x", 1.01) is True
    for k in range(10):
        rl.allow(k, 0.0)
    assert len(rl._buckets) == 4 and rl.suppressed == 4


def test_printable_name_never_passes_a_clients_text_through():
    assert printable_name("MPC_N") == "MPC_N"
    assert printable_name("EVIL\n\x1b[2J;rm -rf") == "EVIL???2J?rm??rf"
    assert re.fullmatch(r"[A-Za-z0-9_?]*", printable_name(bytes(range(256)).decode("latin-1")))


# ------------------------------------------------------------------------------------------ in process
def test_two_ground_stations_both_get_the_full_telemetry_rate():
    with multi_rig() as rig:
        rig.heartbeat(rig.b)
        rig.step(5)
        assert rig.ep.destinations("gcs") == (rig.a.sock.getsockname(), rig.b.sock.getsockname())
        ia, ib = len(rig.a.inbox), len(rig.b.inbox)
        for _ in range(40):  # 2 s; b heartbeats at 20 Hz (the case: it cut a's ATTITUDE to 0.33 Hz)
            rig.step(50)
            rig.heartbeat(rig.b)
        # the fake vehicle's clock stands still: rates over the 2 s of sim time the endpoint was polled
        ra, rb = len(rig.a.of("ATTITUDE", ia)) / 2.0, len(rig.b.of("ATTITUDE", ib)) / 2.0
        print(f"\nin process, two ground stations: ATTITUDE {ra:.1f} Hz (default remote) and {rb:.1f} Hz (peer), "
              f"configured {ATT_HZ:g} Hz")
        assert ra >= 0.9 * ATT_HZ and rb >= 0.9 * ATT_HZ
        gaps = [(m2.get_seq() - m1.get_seq()) % 256 for s in (rig.a, rig.b)
                for m1, m2 in zip(s.inbox[ia:], s.inbox[ia + 1:], strict=False)]
        assert set(gaps) <= {1}  # each ground station sees its own unbroken sequence


def test_a_listen_only_ground_station_on_the_default_port_keeps_hearing_after_another_spoke_and_left():
    with multi_rig() as rig:
        rig.b.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MPC_N", -1))
        rig.until(lambda: rig.b.of("PARAM_VALUE"))
        assert rig.ep.remote_address("gcs") == rig.b.sock.getsockname()  # replies go to whoever asked
        ia = len(rig.a.inbox)
        rig.step(1000)  # the monotonic clock moves 1 s too
        rig.clock.t += 10.0  # b silent for 10 s: it expires
        rig.step(1000)
        assert rig.ep.destinations("gcs") == (rig.a.sock.getsockname(),)
        assert len(rig.a.of("ATTITUDE", ia)) / 2.0 >= 0.9 * ATT_HZ and rig.a.of("PARAM_VALUE") == []


def test_only_the_controlling_ground_station_arms_and_disarms_and_the_hand_over_is_told():
    with multi_rig() as rig:
        a, b = rig.a, rig.b
        assert rig.command(a, ARM, 1) == mavlink.MAV_RESULT_ACCEPTED  # a controls from now
        ib, ia = len(b.inbox), len(a.inbox)
        assert rig.command(b, ARM, 0) == mavlink.MAV_RESULT_DENIED
        assert rig.command(b, ARM, 0, 21196) == mavlink.MAV_RESULT_DENIED  # forced: still not b's to do
        b.send(mavlink.MAVLink_param_set_message(1, 1, b"SYS_FAILURE_EN", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
        rig.until(lambda: b.of("PARAM_VALUE", ib, lambda m: m.param_id == "SYS_FAILURE_EN"))
        b.send(mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (4 << 16) | (6 << 24)))
        rig.step(20)
        rig.ep.params.set("SYS_FAILURE_EN", 1)  # even with injection enabled, b cannot inject
        assert rig.command(b, mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR,
                           mavlink.FAILURE_TYPE_OFF, 1) == mavlink.MAV_RESULT_DENIED
        rig.ep.params.set("SYS_FAILURE_EN", 0)
        assert rig.vehicle.calls == [("arm", True, False)] and rig.ep.params.get("SYS_FAILURE_EN") == 0
        assert b.of("PARAM_VALUE", ib, lambda m: m.param_id == "SYS_FAILURE_EN")[0].param_value == 0
        texts = [m.text for m in b.of("STATUSTEXT", ib)]
        assert [t for t in texts if "denied" in t] == ["denied: another GCS has control"] * 5
        assert "armed" in texts  # the vehicle's own news goes to every ground station
        assert not [m for m in a.of("STATUSTEXT", ia) if "denied" in m.text]  # told to b only
        assert rig.ep.stats.control_refused == 5
        # b may still watch and ask: a parameter read and its own stream rate are not flight-changing
        b.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MPC_N", -1))
        rig.until(lambda: b.of("PARAM_VALUE", ib, lambda m: m.param_id == "MPC_N"))
        assert rig.command(b, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1) \
            == mavlink.MAV_RESULT_ACCEPTED
        ia = len(a.inbox)
        rig.step(200)
        assert len(a.of("ATTITUDE", ia)) >= 9  # b turned ATTITUDE off for itself only
        assert rig.command(a, ARM, 0) == mavlink.MAV_RESULT_ACCEPTED
        assert rig.command(b, ARM, 1) == mavlink.MAV_RESULT_DENIED
        # a falls silent (3 s control timeout): b's next flight-changing command takes control, and a is told
        ia = len(a.inbox)
        rig.clock.t += 3.5
        assert rig.command(b, ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        rig.step(5)
        told = [m.text for m in a.of("STATUSTEXT", ia)]
        told = "".join(told)  # chunked (MAVLink 2 STATUSTEXT id / chunk_seq) when longer than 50 bytes
        assert f"pilot: GCS 127.0.0.1:{b.port} has control (127.0.0.1:{a.port} silent)" in told, told
        assert rig.command(a, ARM, 0) == mavlink.MAV_RESULT_DENIED
        # a takes over deliberately
        ia = len(a.inbox)
        a.send(mavlink.MAVLink_change_operator_control_message(1, 0, 0, b""))
        rig.until(lambda: a.of("CHANGE_OPERATOR_CONTROL_ACK", ia))
        assert a.of("CHANGE_OPERATOR_CONTROL_ACK", ia)[0].ack == 0
        assert rig.ep.controller() == ("gcs", *a.sock.getsockname())
        assert rig.command(b, ARM, 0) == mavlink.MAV_RESULT_DENIED
        assert rig.command(a, ARM, 0) == mavlink.MAV_RESULT_ACCEPTED
        # and releases: b may fly at once
        a.send(mavlink.MAVLink_change_operator_control_message(1, 1, 0, b""))
        rig.step(5)
        assert rig.ep.controller() is None and rig.command(b, ARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        arms = [c for c in rig.vehicle.calls if c[0] == "arm"]
        assert arms == [("arm", True, False), ("arm", False, False), ("arm", True, False), ("arm", False, False),
                        ("arm", True, False)]


def test_a_flood_from_one_address_does_not_starve_another():
    with multi_rig() as rig:
        flood = mavlink.MAVLink_param_request_read_message(1, 1, b"MPC_N", -1)
        for _ in range(220):
            rig.b.send(flood)
        rig.a.send(mavlink.MAVLink_command_long_message(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
        rig.step(1)
        assert rig.a.of("COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED  # in the very first poll
        assert len(rig.b.of("PARAM_VALUE")) == 32  # b's budget for that poll; the rest is dropped and counted
        assert rig.ep.stats.rx_dropped_budget == 220 - 32


def test_refusals_are_rate_limited_to_the_sender_and_never_echo_its_text():
    with multi_rig() as rig:
        ia, ib = len(rig.a.inbox), len(rig.b.inbox)
        for i in range(100):
            rig.b.send(mavlink.MAVLink_param_set_message(1, 1, f"X\n{i}<b>%s".encode()[:16], 1.0,
                                                          mavlink.MAV_PARAM_TYPE_REAL32))
            rig.step(1)
        rig.step(20)
        texts = [m.text for m in rig.b.of("STATUSTEXT", ib)]
        assert 5 <= len(texts) <= 6  # the burst, plus at most one token refilled in 0.12 s
        assert all(re.fullmatch(r"param rejected: unknown '[A-Za-z0-9_?]*'", t) for t in texts), texts
        assert rig.a.of("STATUSTEXT", ia) == [] and rig.ep.stats.texts_suppressed >= 94


def test_a_gcs_tools_command_gives_control_back_when_it_exits():
    """A tool that commanded releases control on exit (CHANGE_OPERATOR_CONTROL 1), so another ground station can
    fly at once, not after the 3 s controller timeout; a ground station that does not release keeps it."""
    from gcs_tools.__main__ import main as gcs_main
    from tests.test_signing import climbing_rig

    def arm_from_another_port(vehicle_addr) -> int:
        with contextlib.closing(_socket()) as s:
            other = Station(s, vehicle_addr, None)
            other.send(mavlink.MAVLink_command_long_message(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
            _wait(lambda: (other.drain(), other.of("COMMAND_ACK"))[1], 5.0)
            result = other.of("COMMAND_ACK")[0].result
            other.send(mavlink.MAVLink_command_long_message(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0))
            other.send(mavlink.MAVLink_change_operator_control_message(1, 1, 0, b""))
            return result

    with climbing_rig(None) as (port, vehicle):
        assert gcs_main(["params", "set", "MIS_TAKEOFF_ALT", "4", "--port", str(port)]) == 0
        assert arm_from_another_port(vehicle.endpoint_address) == mavlink.MAV_RESULT_ACCEPTED
    with climbing_rig(None) as (port, vehicle), contextlib.closing(_socket()) as s:
        stays = Station(s, vehicle.endpoint_address, None)
        stays.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 5.0, mavlink.MAV_PARAM_TYPE_REAL32))
        _wait(lambda: (stays.drain(), stays.of("PARAM_VALUE"))[1], 5.0)
        assert arm_from_another_port(vehicle.endpoint_address) == mavlink.MAV_RESULT_DENIED


def _wait(pred, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


# ------------------------------------------------------------------------------------------ two processes
class Gcs:
    """A pymavlink ground station polled by the test: ``udpin`` on the default port, or ``udpout`` to the
    autopilot's bind port from a port of its own (a second ground station)."""

    def __init__(self, url: str) -> None:
        self.c = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega")
        self.out = url.startswith("udpout")
        self.att: list = []
        self.acks: list = []
        self.texts: list[str] = []
        self.hb = None
        self._next_hb = 0.0

    def pump(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb and (self.hb is not None or self.out):
            self._next_hb = now + 0.5
            try:
                self.c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
            except OSError:
                pass
        for _ in range(5000):
            m = self.c.recv_match(blocking=False)
            if m is None:
                return
            t = m.get_type()
            if t == "ATTITUDE":
                self.att.append(m)
            elif t == "COMMAND_ACK":
                self.acks.append(m)
            elif t == "STATUSTEXT":
                self.texts.append(m.text)
            elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.hb = m

    def armed(self) -> bool:
        return self.hb is not None and bool(self.hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def test_two_ground_stations_on_the_real_stack_keep_the_rate_and_only_the_pilot_arms_and_disarms(tmp_path):
    t0 = time.monotonic()
    with stack() as st:
        st.plant("--speed-factor", "1", log=tmp_path / "plant.log")
        st.autopilot(gcs=True, log=tmp_path / "ap.log")
        a = Gcs(f"udpin:127.0.0.1:{st.gcs_port}")
        b = Gcs(f"udpout:127.0.0.1:{st.gcs_bind_port}")
        both = (a, b)

        def pump_until(pred, timeout_s: float, what: str) -> None:
            deadline = time.monotonic() + timeout_s
            while not pred():
                if time.monotonic() > deadline:
                    raise AssertionError(f"no {what} within {timeout_s} s")
                for g in both:
                    g.pump()
                time.sleep(0.005)

        try:
            pump_until(lambda: a.hb is not None and b.hb is not None and len(b.att) > 10, 60, "telemetry on both")

            def command(g: Gcs, arm: float) -> int:
                n = len(g.acks)
                g.c.mav.command_long_send(1, 1, ARM, 0, arm, 0, 0, 0, 0, 0, 0)
                pump_until(lambda: len(g.acks) > n, 10, "COMMAND_ACK")
                return g.acks[n].result

            # measure the rates over 4 s of vehicle time on both ground stations
            ia, ib = len(a.att), len(b.att)
            pump_until(lambda: len(a.att) > ia + 4 * ATT_HZ and len(b.att) > ib + 4 * ATT_HZ, 20, "4 s of ATTITUDE")
            ra, rb = _rate_hz(a.att[ia:]), _rate_hz(b.att[ib:])
            print(f"\ntwo processes: ATTITUDE {ra:.1f} Hz at the default port, {rb:.1f} Hz at the second ground "
                  f"station (configured {ATT_HZ:g} Hz)")
            assert ra >= 0.9 * ATT_HZ and rb >= 0.9 * ATT_HZ
            deadline = time.monotonic() + 60
            while (res := command(a, 1)) != mavlink.MAV_RESULT_ACCEPTED and time.monotonic() < deadline:
                time.sleep(0.5)  # the arming checks pass a few seconds after start
            assert res == mavlink.MAV_RESULT_ACCEPTED
            pump_until(lambda: a.armed() and b.armed(), 10, "armed")
            assert command(b, 0) == mavlink.MAV_RESULT_DENIED
            pump_until(lambda: "denied: another GCS has control" in b.texts, 5, "the refusal text")
            assert a.armed()
            assert command(a, 0) == mavlink.MAV_RESULT_ACCEPTED
            pump_until(lambda: not a.armed(), 10, "disarmed")
            assert command(b, 1) == mavlink.MAV_RESULT_DENIED
            for _ in range(50):
                for g in both:
                    g.pump()
                time.sleep(0.01)
            assert not a.armed() and not b.armed()
        finally:
            for g in both:
                g.c.close()
    print(f"two-process multi-GCS run: {time.monotonic() - t0:.1f} s")
