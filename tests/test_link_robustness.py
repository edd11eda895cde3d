"""Random bytes and truncated frames on the HIL socket never crash a process; they are counted.

Each process is driven by a scripted peer written here (the real other process cannot be made to
send garbage): a fake autopilot for the real plant, a fake plant for the real autopilot.
"""

from __future__ import annotations

import json
import time

import can
import numpy as np

from evtol.airframe import load_airframe
from evtol.dynamics import hover_state
from evtol.wire import hil
from evtol.wire.can_tcp import TcpCanHub, default_token_path
from evtol.wire.hil import mavlink
from evtol.wire.motor_bus import EscCommand, EscStatus, MotorBusCodec
from tests.procs import stack, wait


def _garbage(rng: np.random.Generator) -> bytes:
    junk = bytes(rng.integers(0, 256, 300).tolist())
    m = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    whole = mavlink.MAVLink_command_long_message(1, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(m)
    corrupt = bytearray(whole)
    corrupt[-1] ^= 0xFF  # wrong CRC
    return junk + whole[:9] + bytes(corrupt) + bytes([0xFD, 0x05])  # truncated, bad CRC, dangling start


def test_plant_counts_garbage_from_the_autopilot_side_and_keeps_stepping(tmp_path):
    rng = np.random.default_rng(11)
    codec = MotorBusCodec()
    mpath = tmp_path / "m.json"
    u_hover = load_airframe().hover_input_rad_s2
    with stack() as st:
        plant = st.plant("--air-start", "20", "--duration", "0.3", "--speed-factor", "max",
                         "--metrics-json", str(mpath),
                         log=tmp_path / "plant.log")
        link = bus = None
        deadline = time.monotonic() + 60
        while link is None and time.monotonic() < deadline:
            try:
                link = hil.connect("127.0.0.1", st.hil_port, 1, hil.AUTOPILOT_COMPID)
            except OSError:
                time.sleep(0.1)
        assert link is not None
        # This scripted autopilot commands the ESCs, so it presents the plant's commander token, as
        # python -m autopilot does (without it the plant's hub keeps a client read-only).
        bus = can.Bus(interface="evtol_tcp", channel=f"127.0.0.1:{st.can_port}",
                      token_file=default_token_path(st.can_port))
        try:
            done = set()
            end = time.monotonic() + 60
            while plant.poll() is None and time.monotonic() < end:  # serve until the plant finishes
                try:
                    msgs = link.poll(0.05)
                except hil.LinkClosedError:
                    break
                for m in msgs:
                    if m.get_type() != "ODOMETRY":
                        continue
                    k = int(m.time_usec) // 1000
                    if k % 50 == 0:
                        link.send_raw(_garbage(rng))
                    bus.send_batch([codec.encode(EscCommand(i, u_hover, k)) for i in range(1, 7)])
                    done.add(k)
        finally:
            bus.shutdown()
            link.close()
        assert wait(plant, 60) == 0, (tmp_path / "plant.log").read_text()[-3000:]
    m = json.loads(mpath.read_text())
    assert m["link"]["steps"] == 300
    assert m["link"]["hil_bad_data"] >= 6


def test_autopilot_counts_garbage_from_the_plant_side_and_keeps_commanding(tmp_path):
    rng = np.random.default_rng(5)
    af = load_airframe()
    codec = MotorBusCodec()
    s = hover_state(af)
    log = tmp_path / "ap.log"
    with stack() as st:
        server = hil.MavServer("127.0.0.1", st.hil_port)
        hub = TcpCanHub("127.0.0.1", st.can_port)
        bus = hub.local_bus()
        try:
            ap = st.autopilot("--reconnect-timeout", "5", log=log)
            link = None
            deadline = time.monotonic() + 60
            while link is None and time.monotonic() < deadline:
                link = server.accept(0.1, hil.PLANT_SYSID, hil.PLANT_COMPID)
            assert link is not None and hub.wait_for_clients(1, 30)
            answered = resent = 0
            for k in range(200):
                if k % 40 == 0:
                    # Garbage right before step k's sensors may swallow them (a MAVLink parser resyncs
                    # on the next start byte); like the real plant, resend a step that goes unanswered.
                    link.send_raw(_garbage(rng))
                    bus.send(can.Message(arbitration_id=0x7F0, data=b"\x01\x02", is_extended_id=False))
                got = set()
                for attempt in range(3):
                    if got == set(range(1, 7)):
                        break
                    resent += attempt > 0
                    link.send(*hil.sensor_messages(k * 1000, s, np.array([0.0, 0.0, -af.gravity_m_s2])))
                    bus.send_batch([codec.encode(EscStatus(i, float(s[12 + i]), af.hover_power_W, 0, k))
                                    for i in range(1, 7)])
                    end = time.monotonic() + 1.0
                    while len(got) < 6 and time.monotonic() < end:
                        for f in bus.recv_batch(0.05):
                            d = codec.decode(f)
                            if isinstance(d, EscCommand) and d.step == k:
                                assert np.isfinite(d.u_rad_s2) and d.u_rad_s2 >= 0
                                got.add(d.esc)
                        link.poll(0.0)
                answered += len(got) == 6
            assert answered == 200
            assert resent <= 5  # at most the steps right after a garbage burst
            assert ap.poll() is None, "the autopilot must still be running"
        finally:
            if link is not None:
                link.close()
            hub.close()
            server.close()


def test_autopilot_answers_a_republished_step_with_the_same_commands(tmp_path):
    """The plant publishes a step again when its commands do not come in time (RESEND_AFTER_S): the
    autopilot must answer with the commands it already sent, not run its flight cores a second time for
    one step (that would advance the MPC plan and filters and break lockstep determinism)."""
    af = load_airframe()
    codec = MotorBusCodec()
    s = hover_state(af)
    s[11] = np.radians(-0.02)  # a small pitch rate: the MPC plan moves from step to step, unsaturated
    log = tmp_path / "ap.log"
    with stack() as st:
        server = hil.MavServer("127.0.0.1", st.hil_port)
        hub = TcpCanHub("127.0.0.1", st.can_port)
        bus = hub.local_bus()
        link = None
        try:
            ap = st.autopilot("--reconnect-timeout", "5", log=log)
            deadline = time.monotonic() + 60
            while link is None and time.monotonic() < deadline:
                link = server.accept(0.1, hil.PLANT_SYSID, hil.PLANT_COMPID)
            assert link is not None and hub.wait_for_clients(1, 30)

            def publish_and_collect(k: int) -> np.ndarray:
                bus.send_batch([codec.encode(EscStatus(i, float(s[12 + i]), af.hover_power_W, 0, k))
                                for i in range(1, 7)])
                link.send(*hil.sensor_messages(k * 1000, s, np.array([0.0, 0.0, -af.gravity_m_s2])))
                got: dict[int, float] = {}
                end = time.monotonic() + 30
                while len(got) < 6 and time.monotonic() < end:
                    for f in bus.recv_batch(0.05):
                        d = codec.decode(f)
                        if isinstance(d, EscCommand) and d.step == k:
                            got[d.esc] = d.u_rad_s2
                    link.poll(0.0)
                assert len(got) == 6, log.read_text()[-2000:]
                return np.array([got[i] for i in range(1, 7)])

            first = [publish_and_collect(k) for k in range(6)]
            again = publish_and_collect(5)
            following = publish_and_collect(6)
            assert np.array_equal(again, first[5])
            assert not np.array_equal(first[4], first[5])  # the commands do move: the check can fail
            assert np.all(np.isfinite(following))
            assert ap.poll() is None
        finally:
            if link is not None:
                link.close()
            hub.close()
            server.close()
