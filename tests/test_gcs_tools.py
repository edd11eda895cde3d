"""gcs_tools (python -m gcs_tools ...) against the real processes, the real GCS endpoint and recorded logs.

- Pure parts: sequence-gap counting, STATUSTEXT reassembly, tlog damage handling, body-frame velocities.
- The hover/land clients against autopilot.gcs.GcsEndpoint with a fake vehicle that climbs and lands in
  a thread (seconds, no processes): the whole command sequence including the COMMAND_INT altitude frame.
- One air-started stack (python -m sitl.plant --air-start 10 --speed-factor 1, python -m autopilot with its
  GCS endpoint on free loopback ports, tests/procs.py): params list/get/set with refusals, the takeoff
  refusal in the air, inject DENIED then ACCEPTED with --enable and detected, a recording made while the
  failure is injected (read back with pymavlink's own reader, zero gaps), report/plot of it, watch --once,
  a truncated log and a recorder killed mid-flight. The tools run as subprocesses (exit codes, one-line
  errors) or in process through ``gcs_tools.__main__.main``.

Every wait is bounded, every socket, thread and process is closed or stopped.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from gcs_tools.__main__ import main as gcs_main  # noqa: E402
from gcs_tools.commands import Session, hover, land  # noqa: E402
from gcs_tools.flightlog import build_flight, flight_metrics  # noqa: E402
from gcs_tools.link import SequenceCounter, StatusTextAssembler  # noqa: E402
from gcs_tools.telemetry import body_velocity_paper  # noqa: E402
from gcs_tools.tlog import TlogWriter, read_tlog  # noqa: E402
from tests.procs import REPO, free_ports, stack  # noqa: E402

TOOL_TIMEOUT_S = 60


def run_tool(*args: str, timeout_s: float = TOOL_TIMEOUT_S) -> subprocess.CompletedProcess:
    """python -m gcs_tools ARGS as a subprocess (bounded)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "gcs_tools", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout_s)


# ------------------------------------------------------------------------------------------ pure parts
def test_sequence_counter_counts_losses_wraps_and_duplicates_like_pymavlink():
    c = SequenceCounter()
    for s in (250, 251, 252, 255, 0, 1, 1, 3):  # lost 253, 254; wrap; duplicate 1; lost 2
        c.update(1, 1, s)
    c.update(2, 1, 17)  # a new sender counts nothing
    assert c.gaps == {(1, 1): 3, (2, 1): 0}
    assert c.total_gaps == 3 and c.duplicates == 1 and c.received == 9


def test_statustext_chunks_are_joined_until_a_short_chunk():
    a = StatusTextAssembler()
    assert a.feed(1, 0, 0, "motor 1 lost power: 33% left") == "motor 1 lost power: 33% left"
    assert a.feed(1, 7, 0, "x" * 50) is None
    assert a.feed(1, 7, 1, "y" * 50) is None
    assert a.feed(1, 7, 2, "") == "x" * 50 + "y" * 50


def test_body_velocity_uses_the_papers_axes():
    yaw90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # nose east
    # Flying north with the nose east is flying to the left: lateral Vx = -1.
    assert body_velocity_paper(np.array([1.0, 0.0, 0.0]), yaw90) == pytest.approx([-1.0, 0.0, 0.0], abs=1e-12)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    assert body_velocity_paper(np.array([2.0, 0.5, -0.3]), level) == pytest.approx([0.5, 2.0, 0.3])


def _packets(n: int) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        msg = (mavlink.MAVLink_attitude_message(10 * k, 0.01 * k, 0.0, 0.0, 0.0, 0.0, 0.0) if k % 2
               else mavlink.MAVLink_statustext_message(6, f"message {k}".encode(), 0, 0))
        out.append(bytes(msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def test_tlog_reader_skips_garbage_and_stops_cleanly_at_a_cut_record(tmp_path):
    pk = _packets(6)
    path = tmp_path / "d.tlog"
    with TlogWriter(path) as w:
        for k, p in enumerate(pk[:3]):
            w.write(1.7e9 + k, p)
    good = path.read_bytes()
    rec = bytearray()
    for k, p in enumerate(pk[3:]):
        rec += (int((1.7e9 + 3 + k) * 1e6)).to_bytes(8, "big") + p
    damaged = bytearray(good) + b"\x00\xfd\x07garbage" + rec
    damaged[-5] ^= 0xFF  # break the CRC of the last packet ... and cut it too
    path.write_bytes(bytes(damaged[:-3]))
    records, st = read_tlog(path)
    assert [r.msg.get_type() for r in records] == ["STATUSTEXT", "ATTITUDE", "STATUSTEXT", "ATTITUDE", "STATUSTEXT"]
    assert st.bad_records >= 1 and st.skipped_bytes >= 10 and st.truncated_bytes > 0
    assert st.sequence_gaps == 0


# --------------------------------------------------------------- hover / land against the real endpoint
HOME = (47.397742, 8.545594, 488.0)


class ClimbingVehicle:
    """A VehicleAPI that arms on the ground, climbs at 2 m/s to the takeoff altitude, holds, lands at 2 m/s
    and disarms 0.3 s after touchdown (sim time advanced by the rig's thread)."""

    def __init__(self) -> None:
        from autopilot.vehicle_api import VehicleTelemetry

        self.tel = VehicleTelemetry.idle_on_ground(0, *HOME)
        self.calls: list[tuple] = []
        self.target_m = 0.0
        self.alt_m = 0.0
        self.vz_up = 0.0
        self.touchdown_s: float | None = None

    def step(self, t_s: float, dt: float) -> None:
        from autopilot.vehicle_api import FlightMode

        t = self.tel
        if t.armed and t.flight_mode in (FlightMode.TAKEOFF, FlightMode.HOVER_HOLD, FlightMode.LAND):
            err = self.target_m - self.alt_m
            self.vz_up = max(-2.0, min(2.0, 4.0 * err))
            self.alt_m = max(0.0, self.alt_m + self.vz_up * dt)
        landed, mode, armed = t.landed_state, t.flight_mode, t.armed
        if mode is FlightMode.TAKEOFF and abs(self.target_m - self.alt_m) < 0.05:
            mode = FlightMode.HOVER_HOLD
        if mode in (FlightMode.TAKEOFF, FlightMode.HOVER_HOLD) and self.alt_m > 0.2:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        if mode is FlightMode.LAND and self.alt_m <= 0.0:
            landed, self.vz_up = mavlink.MAV_LANDED_STATE_ON_GROUND, 0.0
            self.touchdown_s = t_s if self.touchdown_s is None else self.touchdown_s
            if t_s - self.touchdown_s > 0.3:
                armed, mode = False, FlightMode.IDLE
        n = 100.7 if armed else 0.0
        self.tel = replace(t, time_usec=int(t_s * 1e6), armed=armed, landed_state=landed, flight_mode=mode,
                           position_ned_m=(0.0, 0.0, -self.alt_m), velocity_ned_m_s=(0.0, 0.0, -self.vz_up),
                           rotor_speed_rad_s=(n,) * 6, motor_power_W=(62e3 if armed else 0.0,) * 6)

    def telemetry(self):
        return self.tel

    def _ok(self, text: str = ""):
        from autopilot.vehicle_api import CommandOutcome

        return CommandOutcome(mavlink.MAV_RESULT_ACCEPTED, text)

    def arm(self, arm: bool, force: bool):
        self.calls.append(("arm", arm))
        self.tel = replace(self.tel, armed=arm, system_status=mavlink.MAV_STATE_ACTIVE if arm else
                           mavlink.MAV_STATE_STANDBY)
        return self._ok()

    def takeoff(self, altitude_m: float):
        from autopilot.vehicle_api import FlightMode

        self.calls.append(("takeoff", altitude_m))
        self.target_m = altitude_m
        self.tel = replace(self.tel, flight_mode=FlightMode.TAKEOFF, landed_state=mavlink.MAV_LANDED_STATE_TAKEOFF)
        return self._ok()

    def land(self):
        from autopilot.vehicle_api import FlightMode

        self.calls.append(("land",))
        self.target_m = -1.0
        self.tel = replace(self.tel, flight_mode=FlightMode.LAND, landed_state=mavlink.MAV_LANDED_STATE_LANDING)
        return self._ok()

    def set_mode(self, mode):
        return self._ok()

    def inject_failure(self, motor, failure_type, power):
        return self._ok()


@contextlib.contextmanager
def endpoint_rig(speed: float = 4.0):
    """GcsEndpoint + ClimbingVehicle polled by a thread at ``speed`` x real time; yields (port, vehicle)."""
    from autopilot.gcs import GcsConfig, GcsEndpoint, LinkConfig
    from autopilot.tunables import default_store

    (port,) = free_ports(1, socket.SOCK_DGRAM)
    vehicle = ClimbingVehicle()
    cfg = GcsConfig(links=(LinkConfig("gcs", "127.0.0.1", 0, "127.0.0.1", port),))
    ep = GcsEndpoint(vehicle, default_store(), cfg)
    stop = threading.Event()

    def loop() -> None:
        t, dt = 0.0, 0.002
        wall0 = time.monotonic()
        while not stop.is_set():
            t += dt
            vehicle.step(t, dt)
            ep.poll(t)
            ahead = t / speed - (time.monotonic() - wall0)
            if ahead > 0:
                time.sleep(ahead)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        yield port, vehicle
    finally:
        stop.set()
        th.join(5)
        ep.close()


def test_hover_then_land_drive_the_command_protocol_against_the_endpoint():
    with endpoint_rig() as (port, vehicle), Session.connect(port, 5.0) as s:
        rep = hover(s, 3.0, 20.0, hold_s=0.5, log=lambda text: None)
        assert rep.armed_here and abs(rep.altitude_m - 3.0) <= 0.5
        # COMMAND_INT in MAV_FRAME_GLOBAL_RELATIVE_ALT: the endpoint passes exactly 3 m above home.
        assert vehicle.calls[:2] == [("arm", True), ("takeoff", 3.0)]
        lrep = land(s, 20.0, log=lambda text: None)
        assert lrep.disarmed_by == "vehicle"
        assert s.state.armed is False and s.state.landed == "ON_GROUND"


def test_watch_shows_the_pack_and_the_endurance_at_the_failure_only_when_it_saw_the_failure_happen():
    from gcs_tools.telemetry import TelemetryState
    from gcs_tools.watch import render

    def feed(s, t_ms, minutes, fd):
        for name, v in (("BAT_V", 856.0), ("BAT_A", 472.0), ("BAT_WH", 10.0), ("BAT_MIN", minutes)):
            s.update(mavlink.MAVLink_named_value_float_message(t_ms, name.encode(), v))
        s.update(mavlink.MAVLink_named_value_int_message(t_ms, b"FD_MOTOR", fd))

    s = TelemetryState()
    s.update(mavlink.MAVLink_battery_status_message(0, 0, 0, 0, [65535] * 10, -1, 10, 360, 98, 1300, 1, [0] * 4))
    feed(s, 1000, 22.0, 0)
    feed(s, 2000, 21.0, 1)  # the detector names motor 1: the endurance then is kept
    feed(s, 5000, 20.5, 1)
    lines = render(s)
    assert "battery 98% OK   856.0 V 472.0 A 404.0 kW   used 0.010 kWh   hover endurance 20.5 min" in lines
    assert "hover endurance at the failure 21.0 min, now 20.5 min (3.0 s later)" in lines
    late = TelemetryState()
    feed(late, 5000, 20.5, 1)  # connected after the failure: nothing to call "at the failure"
    assert late.endurance_at_failure_min is None and not any("at the failure" in ln for ln in render(late))
    assert "battery -" in render(TelemetryState())


def test_watch_redraws_plain_frames_off_a_terminal_and_ansi_frames_on_one():
    import io

    from gcs_tools.watch import CLEAR, watch

    with endpoint_rig() as (port, _), Session.connect(port, 5.0) as s:
        plain, tty = io.StringIO(), io.StringIO()
        assert watch(s, rate_hz=20.0, frames=3, out=plain, is_tty=False) == 3
        assert watch(s, rate_hz=20.0, frames=2, out=tty, is_tty=True) == 2
    frames = plain.getvalue().split("\n\n")
    assert len(frames) == 3 and all("mode MANUAL" in f and "speed rad/s" in f for f in frames)
    assert "\x1b" not in plain.getvalue()
    assert tty.getvalue().count(CLEAR) == 2


@contextlib.contextmanager
def lossy_param_vehicle(port: int, n: int = 12, drop: frozenset = frozenset({3, 7})):
    """A minimal vehicle on UDP: heartbeats; answers PARAM_REQUEST_LIST with every index but ``drop``
    (as if those datagrams were lost) and PARAM_REQUEST_READ by index or name."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.02)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stop = threading.Event()
    reads: list[int] = []

    def value(i: int) -> bytes:
        return mav.param_value_encode(f"P{i}".encode(), float(i), mavlink.MAV_PARAM_TYPE_REAL32, n, i).pack(mav)

    def loop() -> None:
        dest = ("127.0.0.1", port)
        parser = mavlink.MAVLink(None)
        next_hb = 0.0
        while not stop.is_set():
            if time.monotonic() >= next_hb:
                sock.sendto(mav.heartbeat_encode(mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                 mavlink.MAV_STATE_STANDBY, 3).pack(mav), dest)
                next_hb = time.monotonic() + 0.2
            try:
                data, dest = sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "PARAM_REQUEST_LIST":
                    for i in range(n):
                        if i not in drop:
                            sock.sendto(value(i), dest)
                elif m.get_type() == "PARAM_REQUEST_READ":
                    i = m.param_index if m.param_index >= 0 else int(m.param_id[1:])
                    reads.append(i)
                    sock.sendto(value(i), dest)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        yield reads
    finally:
        stop.set()
        th.join(5)
        sock.close()


def test_params_list_re_reads_the_missing_indices():
    from gcs_tools.params import param_list

    (port,) = free_ports(1, socket.SOCK_DGRAM)
    with lossy_param_vehicle(port) as reads, Session.connect(port, 5.0) as s:
        values = param_list(s, 10.0, idle_s=0.3)
    assert [p.index for p in values] == list(range(12)) and [p.value for p in values] == [float(i) for i in range(12)]
    assert sorted(reads) == [3, 7]


def test_watch_once_without_a_vehicle_fails_in_one_line_within_its_timeout(capsys):
    (port,) = free_ports(1, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    assert gcs_main(["watch", "--once", "--port", str(port), "--timeout", "0.5"]) == 1
    assert time.monotonic() - t0 < 5
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no heartbeat" in err[0]


# ----------------------------------------------------------------------------- the real processes
@dataclass
class Flight:
    """The air-started stack and what the module fixture did with it."""

    st: object
    tmp: Path
    denied: subprocess.CompletedProcess
    accepted: subprocess.CompletedProcess
    record: subprocess.CompletedProcess
    tlog: Path
    csv: Path


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gcs_tools")
    with stack() as st:
        st.plant("--air-start", "10", "--speed-factor", "1", "--duration", "300", log=tmp / "plant.log")
        st.autopilot("--reconnect-timeout", "2", log=tmp / "ap.log", gcs=True)
        api = str(st.api_port)
        # Injection goes over the API link (PX4's 14540 role) so the recorder keeps the GCS link to itself.
        denied = run_tool("inject", "--motor", "1", "--power", "0.33", "--port", api, "--timeout", "30")
        tlog, csv_path = tmp / "flight.tlog", tmp / "flight.csv"
        rec = subprocess.Popen([sys.executable, "-m", "gcs_tools", "record", "--out", str(tlog), "--csv",
                                str(csv_path), "--duration", "9", "--port", str(st.gcs_port), "--timeout", "20"],
                               cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(2.5)
            accepted = run_tool("inject", "--enable", "--motor", "1", "--power", "0.33", "--wait-detect", "--port",
                                api, "--timeout", "20")
            out, err = rec.communicate(timeout=60)
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait(5)
        record = subprocess.CompletedProcess(rec.args, rec.returncode, out, err)
        yield Flight(st, tmp, denied, accepted, record, tlog, csv_path)


def test_params_list_get_and_set_over_the_protocol(flight, capsys):
    port = str(flight.st.gcs_port)
    assert gcs_main(["params", "list", "--json", "--port", port]) == 0
    values = json.loads(capsys.readouterr().out)
    assert len(values) >= 40 and values["MPC_N"] == 20 and values["SYS_FAIL_PWR"] == pytest.approx(0.33)
    assert gcs_main(["params", "set", "MIS_TAKEOFF_ALT", "12.5", "--port", port]) == 0
    assert "MIS_TAKEOFF_ALT = 12.5 (was 10)" in capsys.readouterr().out
    assert gcs_main(["params", "get", "MIS_TAKEOFF_ALT", "--port", port]) == 0
    assert capsys.readouterr().out.strip() == "MIS_TAKEOFF_ALT = 12.5"


@pytest.mark.parametrize("value, why", [("nan", "not finite"), ("1000", "outside")])
def test_a_refused_param_set_exits_nonzero_with_the_reason_and_changes_nothing(flight, capsys, value, why):
    port = str(flight.st.gcs_port)
    p = run_tool("params", "set", "MPC_N", value, "--port", port, "--timeout", "20")
    assert p.returncode == 1
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "refused" in err[0] and why in err[0] and "value stays 20" in err[0], p.stderr
    assert "Traceback" not in p.stderr
    assert gcs_main(["params", "get", "MPC_N", "--port", port]) == 0
    assert capsys.readouterr().out.strip() == "MPC_N = 20"


def test_unknown_parameter_is_reported_in_one_line(flight, capsys):
    assert gcs_main(["params", "get", "NO_SUCH_PARAM", "--port", str(flight.st.gcs_port)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown parameter" in err[0]


def test_hover_in_the_air_prints_the_autopilots_refusal(flight, capsys):
    assert gcs_main(["hover", "--alt", "10", "--port", str(flight.st.gcs_port), "--timeout", "20"]) == 1
    cap = capsys.readouterr()
    assert "already armed" in cap.out
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and "takeoff to 10 m refused by the vehicle: DENIED" in err[0]
    assert "already in the air" in err[0]


def test_inject_is_denied_while_sys_failure_en_is_0(flight):
    p = flight.denied
    assert p.returncode == 1, p.stdout + p.stderr
    assert "DENIED" in p.stderr and "SYS_FAILURE_EN" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_inject_with_enable_is_accepted_and_the_detection_statustext_arrives(flight):
    p = flight.accepted
    assert p.returncode == 0, p.stdout + p.stderr
    assert "SYS_FAILURE_EN = 1" in p.stdout and "ACCEPTED" in p.stdout
    assert "detected: motor 1 lost power" in p.stdout


def test_the_recorded_tlog_reads_back_with_pymavlink_and_has_no_sequence_gaps(flight):
    assert flight.record.returncode == 0, flight.record.stderr
    assert "sequence gaps 0" in flight.record.stdout
    ours, st = read_tlog(flight.tlog)
    assert st.sequence_gaps == 0 and st.truncated_bytes == 0 and st.bad_records == 0
    conn = mavutil.mavlink_connection(str(flight.tlog))  # what mavlogdump.py uses (mmap reader)
    try:
        types, n, seqs = {}, 0, SequenceCounter()
        for _ in range(len(ours) + 10):
            m = conn.recv_match()
            if m is None:
                break
            n += 1
            types[m.get_type()] = types.get(m.get_type(), 0) + 1
            seqs.update(m.get_srcSystem(), m.get_srcComponent(), m.get_seq())
        assert n == len(ours) > 1000
        assert seqs.total_gaps == 0 and seqs.duplicates == 0
    finally:
        conn.close()
    # The streaming reader's own loss counter (the mmap reader's is skewed by its indexing pre-reads).
    stream = mavutil.mavlogfile(str(flight.tlog))
    try:
        while stream.recv_match() is not None:
            pass
        assert stream.mav_loss == 0 and stream.mav_count == len(ours)
    finally:
        stream.close()
    for t in ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "ESC_TELEMETRY_1_TO_4", "NAMED_VALUE_FLOAT", "STATUSTEXT"):
        assert types.get(t, 0) > 0, t
    assert any("motor 1 lost power" in r.msg.text for r in ours if r.msg.get_type() == "STATUSTEXT")


def test_the_csv_has_the_telemetry_columns(flight):
    lines = flight.csv.read_text().splitlines()
    head = lines[0].split(",")
    assert head[0] == "time_s" and "vy_longitudinal_m_s" in head and "n6_rad_s" in head and "p1_W" in head
    rows = [dict(zip(head, ln.split(","), strict=True)) for ln in lines[1:]]
    assert len(rows) > 100
    assert all(r["mode"] == "LOITER" and r["armed"] == "1" for r in rows[-10:])
    assert float(rows[-1]["alt_m"]) == pytest.approx(10.0, abs=1.0)
    assert 60.0 < float(rows[-1]["n1_rad_s"]) < 110.0  # the failed rotor slows (case 3: ~70 rad/s)
    assert rows[-1]["failure_motor"] == "1"


def test_report_of_the_recorded_flight_gives_finite_table5_metrics(flight, capsys):
    assert gcs_main(["report", str(flight.tlog), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert all(math.isfinite(v) for v in m["rmse"].values())
    assert m["rmse"]["sum"] == pytest.approx(sum(v for k, v in m["rmse"].items() if k != "sum"))
    assert m["detected_at_s"] is not None and m["peak_power_motor"] in range(1, 7)
    assert 100.0 < m["peak_motor_power_pct"] < 250.0 and m["altitude_loss_m"] < 1.0
    assert m["tlog"]["sequence_gaps"] == 0
    # The window from the detection on: fewer samples, still finite.
    assert gcs_main(["report", str(flight.tlog), "--from", str(m["detected_at_s"]), "--json"]) == 0
    w = json.loads(capsys.readouterr().out)
    assert w["samples"] < m["samples"] and math.isfinite(w["rmse"]["sum"])
    assert gcs_main(["report", str(flight.tlog)]) == 0
    text = capsys.readouterr().out
    assert "RMSE with zero references" in text and "lost to the failure" in text


def test_report_of_the_recorded_flight_gives_the_energy_before_and_after_the_failure(flight, capsys):
    """Case 3's failure (motor 1 to 33%) from a full pack: 404 kW of healthy hover before it, more after."""
    assert gcs_main(["report", str(flight.tlog), "--json"]) == 0
    e = json.loads(capsys.readouterr().out)["energy"]
    assert e["power_before_kW"] == pytest.approx(404.2, rel=0.02)  # 6 P_h / motor_efficiency
    assert e["power_after_kW"] > e["power_before_kW"]
    assert e["endurance_before_min"] == pytest.approx(21.1, abs=0.3)  # 150 kWh at 426 kW from the cells
    assert 0.0 < e["endurance_lost_min"] < 2.0 and e["endurance_after_min"] < e["endurance_before_min"]
    assert 0.5e3 < e["energy_used_Wh"] < 1.5e3  # about 9 s at 400-430 kW


def test_plot_writes_the_papers_figures(flight, capsys):
    out = flight.tmp / "plots"
    assert gcs_main(["plot", str(flight.tlog), "--out", str(out)]) == 0
    for name in ("velocities", "rates", "rotor_speeds", "motor_power", "vertical", "altitude"):
        png = out / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_watch_once_prints_mode_and_rotor_speeds(flight, capsys):
    assert gcs_main(["watch", "--once", "--port", str(flight.st.gcs_port), "--timeout", "20"]) == 0
    out = capsys.readouterr().out
    assert "\x1b[" not in out  # not a terminal: no ANSI codes
    assert "mode LOITER" in out and "ARMED" in out and "landed IN_AIR" in out
    speeds = next(ln for ln in out.splitlines() if ln.startswith("speed rad/s")).split()[2:]
    assert len(speeds) == 6 and all(40.0 < float(v) < 130.0 for v in speeds)
    bat = next(ln for ln in out.splitlines() if ln.startswith("battery")).split()
    assert 95 <= int(bat[1].rstrip("%")) <= 100 and bat[2] == "OK" and bat[4] == "V", bat
    assert 800.0 < float(bat[3]) < 903.0 and 380.0 < float(bat[7]) < 450.0, bat  # sagging under ~420 kW
    assert "hover endurance at the failure" not in out  # connected after it: no "at the failure" to show
    assert "detected failure: motor 1" in out


def test_a_tlog_cut_mid_packet_reads_up_to_its_last_whole_message(flight):
    data = flight.tlog.read_bytes()
    ours, _ = read_tlog(flight.tlog)
    cut = flight.tmp / "cut.tlog"
    cut.write_bytes(data[: len(data) - 5])  # inside the last packet
    records, st = read_tlog(cut)
    assert len(records) == len(ours) - 1 and st.truncated_bytes > 0 and st.bad_records == 0
    conn = mavutil.mavlink_connection(str(cut))
    try:
        n = sum(1 for _ in iter(conn.recv_match, None))
    finally:
        conn.close()
    assert n == len(ours) - 1
    flight_log = build_flight(records, st)
    assert math.isfinite(flight_metrics(flight_log, 62e3)["rmse"]["sum"])


def test_a_recorder_killed_mid_flight_leaves_a_readable_tlog(flight):
    path = flight.tmp / "killed.tlog"
    rec = subprocess.Popen([sys.executable, "-m", "gcs_tools", "record", "--out", str(path), "--port",
                            str(flight.st.gcs_port), "--timeout", "20"], cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 20000):
            time.sleep(0.1)
        os.kill(rec.pid, signal.SIGKILL)
    finally:
        if rec.poll() is None:
            rec.kill()
        rec.wait(5)
    records, st = read_tlog(path)
    assert len(records) > 200 and st.bad_records == 0 and st.sequence_gaps == 0
    assert {r.msg.get_type() for r in records} >= {"ATTITUDE", "LOCAL_POSITION_NED"}
