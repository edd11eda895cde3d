"""Scripted failure-injection tests with the real processes (python -m sitl.plant, python -m autopilot).

Every test starts its own processes on free loopback ports, bounds every wait, and stops them all
(tests/procs.py). Lockstep at --speed-factor max unless a ground station has to interact in time.
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import pytest

from sitl.esc import MotorFailure
from sitl.run import run_case
from sitl.scenario import Scenario, load_scenario
from tests.procs import stack, wait

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

CHANNELS = ("vx_m_s", "vy_m_s", "vz_m_s", "pitch_rate_deg_s", "roll_rate_deg_s", "yaw_rate_deg_s", "sum")


def _in_process(scenario: Scenario, duration_s: float) -> dict:
    from autopilot.detector import FaultDetector
    from evtol.airframe import load_airframe
    from sitl.harness import metrics, run_closed_loop
    from sitl.run import build_controller

    af = load_airframe()
    res = run_closed_loop(scenario, build_controller(af, "ampc", "paper"), af, duration_s=duration_s,
                          status_source=FaultDetector(af))
    return metrics(res)


def test_case3_over_the_links_recovers_and_matches_the_in_process_run(tmp_path):
    metrics_path = tmp_path / "m.json"
    with stack() as st:
        plant = st.plant("--case", "case3", "--speed-factor", "max", "--metrics-json", str(metrics_path),
                         log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "2", log=tmp_path / "ap.log")
        assert wait(plant, 240) == 0, (tmp_path / "plant.log").read_text()[-2000:]
    m = json.loads(metrics_path.read_text())
    assert m["recovered"]
    assert m["link"]["commands_lost"] == 0 and m["link"]["commands_late"] == 0
    # Same detector, same controller in process: the links change nothing but float32/CAN rounding
    # (measured: 2.5e-5 relative in every channel).
    _, det = run_case("case3", detector=True)
    for ch in CHANNELS:
        assert m["rmse"][ch] == pytest.approx(det["rmse"][ch], rel=1e-4), ch
    # Against the paper's known-failure assumption (python -m sitl.run --case case3): the main channels
    # and the sum within 2%; vx and roll rate are ~1e-3 of the sum and carry the detection transient.
    _, known = run_case("case3")
    for ch in ("vy_m_s", "vz_m_s", "pitch_rate_deg_s", "yaw_rate_deg_s", "sum"):
        assert m["rmse"][ch] == pytest.approx(known["rmse"][ch], rel=0.02), ch


def _gcs(port: int):
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    hb = conn.wait_heartbeat(timeout=60)
    assert hb is not None, "no heartbeat from the autopilot"
    return conn


def _command(conn, cmd, params, timeout_s=20.0):
    conn.mav.command_long_send(1, 1, cmd, 0, *params)
    deadline = time.monotonic() + timeout_s
    results = []
    while time.monotonic() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if m is not None and m.command == cmd:
            results.append(m.result)
            if m.result != mavutil.mavlink.MAV_RESULT_IN_PROGRESS:
                return results
    raise AssertionError(f"no final COMMAND_ACK for {cmd}: {results}")


def test_failure_injected_over_mavlink_is_gated_relayed_detected_and_recovered(tmp_path):
    metrics_path = tmp_path / "m.json"
    mav = mavutil.mavlink
    inject = [mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_WRONG, 1, 0.33, 0, 0, 0]
    with stack() as st:
        # case 3's gust, but no scheduled failure: the only failure is the one injected over MAVLink.
        plant = st.plant("--air-start", "50", "--pitch-rate-deg-s", "-2.9", "--duration", "12", "--speed-factor", "1",
                         "--metrics-json", str(metrics_path), log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "2", log=tmp_path / "ap.log", gcs=True)
        conn = _gcs(st.gcs_port)
        assert _command(conn, mav.MAV_CMD_INJECT_FAILURE, inject)[-1] == mav.MAV_RESULT_DENIED
        conn.mav.param_set_send(1, 1, b"SYS_FAILURE_EN", 1.0, mav.MAV_PARAM_TYPE_REAL32)
        pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
        while pv is not None and pv.param_id != "SYS_FAILURE_EN":
            pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
        assert pv is not None and pv.param_value == 1.0
        assert _command(conn, mav.MAV_CMD_INJECT_FAILURE, inject)[-1] == mav.MAV_RESULT_ACCEPTED
        texts = []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not any("motor 1 lost power" in t for t in texts):
            m = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.5)
            if m is not None:
                texts.append(m.text)
        assert any("motor 1" in t and "lost power" in t for t in texts), texts
        conn.close()
        assert wait(plant, 120) == 0
    m = json.loads(metrics_path.read_text())
    log = m["link"]["injection_log"]
    assert [(e["motor"], e["power"]) for e in log] == [(1, pytest.approx(0.33))]
    # The same flight in process with the failure at the step the plant applied it.
    base = load_scenario("case3")
    sc = Scenario("case3-injected", "", 12.0, (MotorFailure(1, 0.33, at_s=log[0]["t_s"]),),
                  base.pitch_rate_deg_s, base.roll_rate_deg_s)
    ref = _in_process(sc, 12.0)
    assert m["recovered"] and ref["recovered"]
    for ch in ("vy_m_s", "vz_m_s", "pitch_rate_deg_s", "yaw_rate_deg_s", "sum"):
        assert m["rmse"][ch] == pytest.approx(ref["rmse"][ch], rel=0.02), ch


def test_two_lockstep_runs_with_the_same_seed_are_bit_identical(tmp_path):
    runs = []
    for i in range(2):
        rec = tmp_path / f"run{i}.npz"
        with stack() as st:
            plant = st.plant("--case", "case3", "--duration", "0.6", "--speed-factor", "max", "--seed", "7",
                             "--esc-speed-noise", "0.05", "--esc-power-noise", "200", "--record", str(rec))
            st.autopilot("--reconnect-timeout", "2")
            assert wait(plant, 120) == 0
        runs.append(np.load(rec))
    a, b = runs
    for key in ("t_s", "x", "u", "u_max", "power_pct"):
        assert a[key].shape == b[key].shape and a[key].shape[0] == 600
        assert np.array_equal(a[key], b[key]), key
    # The noise is drawn once per step, in the plant core's ESC report, which both transports carry: the
    # in-process run with the same seed follows the same trajectory (within the links' float32 rounding).
    from autopilot.detector import FaultDetector
    from evtol.airframe import load_airframe
    from sitl.harness import run_closed_loop
    from sitl.run import build_controller

    af = load_airframe()
    res = run_closed_loop(load_scenario("case3"), build_controller(af, "ampc", "paper"), af, duration_s=0.599,
                          status_source=FaultDetector(af),
                          plant_config={"seed": 7, "esc_speed_noise_rad_s": 0.05, "esc_power_noise_W": 200.0})
    np.testing.assert_allclose(res.x[:, 12:18], a["x"][:, 12:18], rtol=0, atol=1e-4)  # rotor speeds, rad/s
    np.testing.assert_allclose(res.u, a["u"], rtol=0, atol=2e-2)  # commands, rad/s^2 (of ~88; measured 9e-3)


def test_losing_the_plant_puts_the_autopilot_in_failsafe_and_it_reconnects(tmp_path):
    ap_log = tmp_path / "ap.log"
    m2 = tmp_path / "m2.json"
    with stack() as st:
        ap = st.autopilot(log=ap_log)
        first = st.plant("--case", "case3", "--duration", "0.3", "--speed-factor", "max")
        assert wait(first, 120) == 0
        time.sleep(1.0)
        assert ap.poll() is None, "the autopilot must survive the plant going away"
        second = st.plant("--case", "case1", "--duration", "0.3", "--speed-factor", "max", "--metrics-json", str(m2),
                          log=tmp_path / "plant2.log")
        assert wait(second, 120) == 0
        assert ap.poll() is None
    text = ap_log.read_text()
    assert "FAILSAFE" in text
    assert text.count("connected to the plant") >= 2
    assert json.loads(m2.read_text())["link"]["steps"] == 300


def test_bad_input_on_both_links_is_counted_and_dropped(tmp_path):
    """A rogue CAN node floods the bus with unknown ids, wrong lengths and stale step counters, and
    the plant's HIL stream to the autopilot is preceded by garbage; both processes keep stepping. The
    rogue has no commander token: the plant's hub counts and refuses every one of its frames (before
    the commander token, the plant decoded them and counted 200 rejected and >= 100 stale commands)."""
    import can

    from evtol.wire.motor_bus import EscCommand, MotorBusCodec

    metrics_path = tmp_path / "m.json"
    codec = MotorBusCodec()
    with stack() as st:
        plant = st.plant("--case", "case1", "--duration", "1.0", "--speed-factor", "2",
                         "--metrics-json", str(metrics_path), log=tmp_path / "plant.log")
        ap = st.autopilot("--reconnect-timeout", "2", log=tmp_path / "ap.log")
        time.sleep(1.0)
        rogue = None
        for _ in range(50):
            try:
                rogue = can.Bus(interface="evtol_tcp", channel=f"127.0.0.1:{st.can_port}")
                break
            except can.CanError:
                time.sleep(0.1)
        assert rogue is not None
        rng = np.random.default_rng(3)
        try:
            for i in range(200):
                rogue.send(can.Message(arbitration_id=0x7A0 + (i % 16), data=bytes(rng.integers(0, 256, 8).tolist()),
                                       is_extended_id=False))  # unknown id
                good = codec.encode(EscCommand(1 + i % 6, 50.0, 0))  # stale step counter
                rogue.send(good)
                rogue.send(can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:3]),
                                       is_extended_id=False))  # wrong length for a known id
                time.sleep(0.002)
        finally:
            rogue.shutdown()
        assert wait(plant, 120) == 0
        assert ap.poll() is None or ap.returncode == 0
    m = json.loads(metrics_path.read_text())
    link = m["link"]
    assert link["steps"] == 1000
    hub = link["can"]["hub"]
    assert hub["frames_refused_reader"] == 600  # every rogue frame: 200 unknown ids, 400 with ESC command ids
    assert hub["commands_refused_reader"] == 400
    # the autopilot's six per step (six more for a step the plant published again), nothing of the rogue's
    assert 6000 <= link["commands_received"] <= 6000 + 6 * link["resends"]
    assert m["recovered"]
    assert math.isfinite(m["rmse"]["sum"])


def test_free_running_plant_counts_every_command_and_holds_on_a_miss(tmp_path):
    """--no-lockstep: the plant steps on the wall clock whatever the autopilot does; every command
    frame that comes is either used for its step or counted (late, duplicate), never lost silently."""
    metrics_path = tmp_path / "m.json"
    with stack() as st:
        plant = st.plant("--air-start", "20", "--duration", "1.5", "--no-lockstep", "--metrics-json",
                         str(metrics_path), log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "2", log=tmp_path / "ap.log")
        assert wait(plant, 120) == 0, (tmp_path / "plant.log").read_text()[-2000:]
    link = json.loads(metrics_path.read_text())["link"]
    steps, misses = link["steps"], link["deadline_misses"]
    assert steps == 1500 and not link["lockstep"]
    assert 0 <= misses < steps and link["jitter_us"]["median"] >= 0.0
    used = link["commands_received"] - link["commands_late"] - link["commands_duplicate"]
    assert 6 * (steps - misses) <= used <= 6 * steps
    assert link["commands_late"] <= 6 * misses + 6  # only a missed step's frames can come late
    assert link["wall_s"] == pytest.approx(1.5, abs=0.5)  # paced at 1 kHz of wall clock


def test_hil_sensor_is_sent_only_to_a_hil_client_that_asks_for_it(tmp_path):
    """The plant sends ODOMETRY every step and HIL_SENSOR only after MAV_CMD_SET_MESSAGE_INTERVAL (our
    autopilot flies on ODOMETRY and never asks); -1 turns it off again."""
    from evtol.wire import hil
    from evtol.wire.can_tcp import TcpCanBus, default_token_path

    mav = mavutil.mavlink
    with stack() as st:
        plant = st.plant("--air-start", "20", "--duration", "4", "--no-lockstep", log=tmp_path / "plant.log")
        link = bus = None
        deadline = time.monotonic() + 60
        while link is None and time.monotonic() < deadline:
            try:
                link = hil.connect("127.0.0.1", st.hil_port, 1, hil.AUTOPILOT_COMPID)
            except OSError:
                time.sleep(0.1)
        assert link is not None
        # the plant starts once the autopilot's CAN connection is in: this scripted one presents the token
        bus = TcpCanBus(f"127.0.0.1:{st.can_port}", token_file=default_token_path(st.can_port))
        try:
            def count(seconds: float) -> dict:
                seen: dict = {}
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    for m in link.poll(0.05):
                        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
                    bus.recv_batch(0.0)
                return seen

            before = count(0.4)
            assert before.get("ODOMETRY", 0) > 50 and before.get("HIL_SENSOR", 0) == 0, before
            link.send(mav.MAVLink_command_long_message(1, hil.PLANT_COMPID, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                       mav.MAVLINK_MSG_ID_HIL_SENSOR, 10_000, 0, 0, 0, 0, 0))
            asked = count(0.6)
            assert asked.get("COMMAND_ACK", 0) == 1
            ratio = asked.get("HIL_SENSOR", 0) / asked["ODOMETRY"]
            assert 0.05 < ratio < 0.15, asked  # every 10 steps
            link.send(mav.MAVLink_command_long_message(1, hil.PLANT_COMPID, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                       mav.MAVLINK_MSG_ID_HIL_SENSOR, -1, 0, 0, 0, 0, 0))
            count(0.1)
            assert count(0.3).get("HIL_SENSOR", 0) == 0
        finally:
            link.close()
            bus.shutdown()
        assert plant.poll() is None  # still waiting for its client to come back; the stack stops it
