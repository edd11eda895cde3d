"""Links that recover and faults a pilot can see (issue 13, items 6 and 7).

One flight over the two processes: take off to 10 m, queue an idle connection on the HIL port,
SIGKILL the autopilot and start another (which finds the home it recorded), check the run goes on at
once and the reported altitude did not move, then SIGKILL the plant and check the pilot is told.
In process: the commander's link-loss failsafe, the home record's rules, the HIL handshake.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time

import numpy as np
import pytest

from autopilot import persist
from autopilot.commander import Phase
from autopilot.control import HoldPoint
from autopilot.core import FlightCore, KnownStatus
from evtol.messages import Severity
from evtol.wire import hil
from tests.procs import stack
from tests.test_core import FixedController, _hover_x, _report
from tests.test_flight import Gcs, _landed, _rel_alt, mav


def _idle_hil_socket(port: int) -> socket.socket:
    """A TCP connection to the HIL port that never says anything (queued, or accepted and silent)."""
    return socket.create_connection(("127.0.0.1", port), timeout=2.0)


def test_autopilot_restart_keeps_altitude_past_an_idle_hil_connection_and_plant_loss_is_reported(tmp_path):
    with stack() as st:
        plant = st.plant("--duration", "300", "--speed-factor", "max", "--metrics-json", str(tmp_path / "m.json"),
                         log=tmp_path / "plant.log")
        first = st.autopilot("--reconnect-timeout", "30", gcs=True, log=tmp_path / "ap1.log")
        g = Gcs(st.gcs_port)
        g.pump(lambda: "LOCAL_POSITION_NED" in g.last and "HEARTBEAT" in g.last, 60, "telemetry")
        assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == mav.MAV_RESULT_ACCEPTED
        assert g.command(mav.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, float("nan"), float("nan"), float("nan"), 10.0]) \
            == mav.MAV_RESULT_ACCEPTED
        g.pump(lambda: _landed(g) == mav.MAV_LANDED_STATE_IN_AIR and abs(_rel_alt(g) - 10.0) < 0.05, 120,
               "hover at 10 m")
        t_boot = g.last["LOCAL_POSITION_NED"].time_boot_ms
        g.pump(lambda: g.last["LOCAL_POSITION_NED"].time_boot_ms > t_boot + 1000, 30, "1 s more of hover")

        idle = [_idle_hil_socket(st.hil_port)]  # queued behind the autopilot's connection
        os.killpg(first.pid, signal.SIGKILL)
        first.wait(10)
        time.sleep(0.3)  # whatever was in flight from the dead process is read or dropped
        while g.c.recv_match(blocking=False) is not None:
            pass
        before = g.last["LOCAL_POSITION_NED"]
        alt_before = -before.z

        st.autopilot("--reconnect-timeout", "30", gcs=True, log=tmp_path / "ap2.log")
        g.last.pop("HEARTBEAT", None)
        g.pump(lambda: "HEARTBEAT" in g.last, 60, "the new autopilot's heartbeat")
        idle.append(_idle_hil_socket(st.hil_port))  # a second one, handshaken beside the new autopilot
        t_up = time.monotonic()
        g.last.pop("LOCAL_POSITION_NED", None)

        def stepping() -> bool:
            lp = g.last.get("LOCAL_POSITION_NED")
            return lp is not None and lp.time_boot_ms > before.time_boot_ms + 20

        g.pump(stepping, 10, "the plant stepping again with the new autopilot")
        resumed_s = time.monotonic() - t_up
        alt_after = _rel_alt(g)
        print(f"stepping again {resumed_s:.3f} s after the new autopilot's first heartbeat; "
              f"altitude {alt_before:.4f} m before, {alt_after:.4f} m after")
        assert resumed_s < 2.0, resumed_s
        assert abs(alt_after - alt_before) < 0.05, (alt_before, alt_after)
        assert abs(alt_after - 10.0) < 0.1, alt_after
        g.pump(lambda: any("restarted in flight: home kept" in t for t in g.texts), 10, "the restart STATUSTEXT")

        # The plant dies: the pilot hears it within 1 s, and the vehicle reports its failsafe.
        g.texts.clear()
        os.killpg(plant.pid, signal.SIGKILL)
        plant.wait(10)
        t_kill = time.monotonic()

        def told() -> bool:
            hb = g.last.get("HEARTBEAT")
            return (any("plant link lost" in t and "failsafe" in t for t in g.texts) and hb is not None
                    and hb.system_status in (mav.MAV_STATE_CRITICAL, mav.MAV_STATE_EMERGENCY))

        g.last.pop("HEARTBEAT", None)
        g.pump(told, 5, "STATUSTEXT and failsafe state after the plant died")
        told_s = time.monotonic() - t_kill
        print(f"plant SIGKILL: STATUSTEXT and failsafe state after {told_s:.3f} s")
        assert told_s < 1.0
        for s in idle:
            s.close()
    ap2 = (tmp_path / "ap2.log").read_text()
    assert "home record of this flight found" in ap2
    plant_log = (tmp_path / "plant.log").read_text()
    assert "sent no autopilot HEARTBEAT" in plant_log, plant_log[-2000:]


def test_link_loss_puts_a_flying_commander_in_failsafe_at_once_and_it_lands_when_the_state_returns(airframe):
    core = FlightCore(airframe, FixedController(np.full(6, airframe.hover_input_rad_s2)), KnownStatus())
    x = _hover_x(airframe)
    for k in range(10):
        out = core.step(k * 1e-3, x, _report(airframe, k))
    assert out.commander.phase is Phase.HOVER_HOLD  # the air start
    events = core.link_lost("plant link lost (peer closed the connection)")
    assert [e.severity for e in events] == [Severity.CRITICAL]
    assert "failsafe" in events[0].text and "plant link lost" in events[0].text
    assert core.commander.phase is Phase.FAILSAFE and core.last.commander.phase is Phase.FAILSAFE
    assert core.last.commander.system_status == mav.MAV_STATE_EMERGENCY
    assert core.t_s == pytest.approx(9e-3)  # no step was taken
    # The same simulation comes back: LAND after link_recover_s of measurements.
    recover_steps = int(round(core.commander.config.link_recover_s / 1e-3)) + 2
    for k in range(10, 10 + recover_steps):
        out = core.step(k * 1e-3, x, _report(airframe, k))
    assert out.commander.phase is Phase.LAND, out.commander.phase


def test_an_autopilot_restarted_in_flight_keeps_the_recorded_home(airframe):
    core = FlightCore(airframe, FixedController(np.full(6, airframe.hover_input_rad_s2)), KnownStatus())
    core.resume_home = HoldPoint(0.0, 0.0, 1.46, 0.0)
    x = _hover_x(airframe)
    out = core.step(30.0, x, _report(airframe, 30_000))
    assert core.commander.home == HoldPoint(0.0, 0.0, 1.46, 0.0)
    assert any(e.severity is Severity.WARNING and "home kept" in e.text for e in out.events)
    core.reset()  # a new simulation keeps nothing from the record
    core.step(0.0, x, _report(airframe, 0))
    assert core.commander.home is None


def test_home_record_applies_only_to_the_same_simulation_and_round_trips(tmp_path):
    rec = persist.HomeRecord(HoldPoint(1.0, -2.0, 1.46, 0.1), 35.0, 1000.0)
    assert rec.applies(35.0, 1000.0) and rec.applies(40.0, 1010.0)
    assert not rec.applies(0.2, 1001.0)  # a new simulation starts near t = 0
    assert not rec.applies(100.0, 1001.0)  # too far on in simulated time
    assert not rec.applies(36.0, 2000.0)  # too long ago
    path = tmp_path / "d" / "home.json"
    persist.write(path, rec)
    assert persist.read(path) == rec
    assert oct(path.parent.stat().st_mode & 0o777) == "0o700"
    path.write_text("{not json")
    assert persist.read(path) is None
    path.write_text(json.dumps({"format": 1, "home": [1, 2, "nan", 0], "sim_t_s": 1, "wall_unix_s": 1}))
    assert persist.read(path) is None
    with pytest.raises(ValueError):
        persist.HomeRecord(HoldPoint(1.0, 2.0, float("inf"), 0.0), 1.0, 1.0)


def test_hil_server_takes_the_peer_that_handshakes_not_the_idle_one_queued_first():
    server = hil.MavServer("127.0.0.1", 0, handshake_timeout_s=0.3)
    try:
        idle = _idle_hil_socket(server.port)
        foreign = hil.connect("127.0.0.1", server.port, 7, 1)  # a HEARTBEAT, but not from the autopilot
        real = hil.connect("127.0.0.1", server.port, 1, hil.AUTOPILOT_COMPID)
        real.send(mav.MAVLink_command_long_message(1, 0, mav.MAV_CMD_INJECT_FAILURE, 0, 1, 0, 1, 0, 0, 0, 0))
        deadline = time.monotonic() + 5
        peer = None
        while peer is None and time.monotonic() < deadline:
            peer = server.accept(0.05, hil.PLANT_SYSID, hil.PLANT_COMPID)
        assert peer is not None
        got = []
        while not got and time.monotonic() < deadline:
            got = [m.get_type() for m in peer.poll(0.05)]
        assert got == ["COMMAND_LONG"]  # what came with the handshake is not lost
        assert server.stats.peers == 1 and server.n_candidates == 0  # the other two closed with the choice
        # Idle connections are closed at their timeout while nobody handshakes.
        idle2 = _idle_hil_socket(server.port)
        assert server.accept(0.6, hil.PLANT_SYSID, hil.PLANT_COMPID) is None
        assert server.stats.handshake_timeouts == 1
        for s in (idle, idle2):
            s.close()
        foreign.close()
        real.close()
        peer.close()
    finally:
        server.close()
    assert np.isfinite(server.handshake_timeout_s)
