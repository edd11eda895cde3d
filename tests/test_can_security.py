"""Only the autopilot commands the ESCs (issue 13, item 1).

The plant's CAN hub admits one commanding connection, the one that presents the per-run token the
plant writes to a file only its user can read; every other client is read-only (it still receives
every frame, as python-can tools need), and what it sends is counted and dropped. The client limit
never locks the commander out. The plant refuses commands for steps far in the future.

In-process checks of the hub and the token file first, then the processes (tests/procs.py's stack()).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import stat
import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from evtol.airframe import load_airframe
from evtol.wire.can_tcp import (
    TcpCanBus,
    TcpCanHub,
    TokenFileError,
    default_token_path,
    new_token,
    read_token_file,
    remove_token_file,
    write_token_file,
)
from evtol.wire.motor_bus import COMMAND_ID_BASE, EscCommand, EscStatus, MotorBusCodec, StatusFill
from tests.procs import stack, wait

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

WAIT_S = 5.0
CODEC = MotorBusCodec()
COMMAND_IDS = [COMMAND_ID_BASE + i for i in range(1, 7)]


@contextlib.contextmanager
def pumping(hub: TcpCanHub) -> Iterator[None]:
    """Drive the hub from a thread while the caller blocks (a TcpCanBus with a token waits for the
    hub's answer in its constructor; the hub has no thread of its own)."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            hub.poll(0.005)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(5)


def pump(hub: TcpCanHub, until, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not until():
        if time.monotonic() > deadline:
            return False
        hub.poll(0.01)
    return True


def commander(hub: TcpCanHub, token: bytes) -> TcpCanBus:
    with pumping(hub):
        return TcpCanBus(hub.channel, token=token)


def test_only_the_commander_is_relayed_and_a_readers_frames_are_counted_and_dropped() -> None:
    token = new_token()
    with TcpCanHub(port=0, commander_token=token, command_ids=COMMAND_IDS) as hub:
        reader = can.Bus(interface="evtol_tcp", channel=hub.channel)
        cmd = commander(hub, token)
        try:
            assert cmd.commander and not reader.commander and hub.commander_connected
            assert pump(hub, lambda: hub.n_clients == 2)
            local = hub.local_bus()
            # the reader's ESC command and an unknown frame: counted, delivered to nobody
            reader.send(CODEC.encode(EscCommand(1, 0.0, 5, armed=False)))
            reader.send(can.Message(arbitration_id=0x7A0, data=b"\x01", is_extended_id=False))
            assert pump(hub, lambda: hub.stats.frames_refused_reader == 2)
            assert hub.stats.commands_refused_reader == 1 and local.recv(0.05) is None
            assert cmd.recv(0.1) is None
            # the commander's command reaches the ESCs (local) and the listening reader
            cmd.send(CODEC.encode(EscCommand(1, 88.0, 5)))
            got = local.recv(WAIT_S)
            assert got is not None and CODEC.decode(got) == EscCommand(1, 88.0, 5)
            seen = None
            deadline = time.monotonic() + WAIT_S
            while seen is None and time.monotonic() < deadline:
                hub.poll(0.01)
                seen = reader.recv(0.01)
            assert seen is not None and CODEC.decode(seen) == EscCommand(1, 88.0, 5)
            # ESC statuses and the end-of-step MARK: every client gets the frames, only the commander the mark
            local.send_batch([CODEC.encode(EscStatus(i, 100.7, 6.2e4, 0, 9)) for i in range(1, 7)], mark=9)
            for bus in (cmd, reader):
                frames: list = []
                deadline = time.monotonic() + WAIT_S
                while len(frames) < 6 and time.monotonic() < deadline:
                    hub.poll(0.01)
                    frames += bus.recv_batch(0.01)
                assert [CODEC.decode(f).esc for f in frames] == [1, 2, 3, 4, 5, 6]
            assert cmd.mark == 9 and reader.mark is None
        finally:
            reader.shutdown()
            cmd.shutdown()


def test_a_wrong_token_is_refused_and_closed_and_a_new_commander_replaces_the_old() -> None:
    token = new_token()
    with TcpCanHub(port=0, commander_token=token) as hub:
        with pumping(hub):
            with pytest.raises(can.CanInitializationError, match="wrong or missing commander token"):
                TcpCanBus(hub.channel, token=b"x" * 32)
            with pytest.raises(can.CanInitializationError, match="wrong or missing commander token"):
                TcpCanBus(hub.channel, token=b"")  # what the autopilot sends without a token file
        assert hub.stats.auth_refused == 2 and not hub.commander_connected
        first = commander(hub, token)
        second = commander(hub, token)
        try:
            assert pump(hub, lambda: hub.stats.commanders_replaced == 1)
            with pytest.raises(can.CanOperationError):
                deadline = time.monotonic() + WAIT_S
                while time.monotonic() < deadline:
                    hub.poll(0.01)
                    first.recv(0.01)
            assert second.connected and hub.commander_connected and hub.stats.auth_accepted == 2
        finally:
            first.shutdown()
            second.shutdown()


def test_an_open_hub_accepts_any_auth_so_the_autopilot_works_with_a_scripted_plant() -> None:
    with TcpCanHub(port=0) as hub:
        with pumping(hub):
            bus = TcpCanBus(hub.channel, token=b"")
        try:
            assert bus.commander and hub.stats.auth_accepted == 1
        finally:
            bus.shutdown()


def test_a_full_hub_never_locks_the_commander_out() -> None:
    token = new_token()
    with TcpCanHub(port=0, commander_token=token, max_clients=3, auth_timeout_s=0.3) as hub:
        idle = [can.Bus(interface="evtol_tcp", channel=hub.channel) for _ in range(3)]
        try:
            assert pump(hub, lambda: hub.n_clients == 3)
            extra = can.Bus(interface="evtol_tcp", channel=hub.channel)  # a fourth reader: no slot
            try:
                with pytest.raises(can.CanOperationError):
                    deadline = time.monotonic() + WAIT_S
                    while time.monotonic() < deadline:
                        hub.poll(0.01)
                        extra.recv(0.01)
            finally:
                extra.shutdown()
            assert hub.stats.pending_expired == 1 and hub.stats.clients_refused == 1
            t0 = time.monotonic()
            cmd = commander(hub, token)  # readers still full: the commander has its own slot
            try:
                assert cmd.commander and hub.commander_connected and time.monotonic() - t0 < 1.0
                assert hub.n_clients == 4 and all(b.connected for b in idle)
            finally:
                cmd.shutdown()
        finally:
            for b in idle:
                b.shutdown()


def test_a_flood_of_silent_connections_cannot_evict_a_commander_whose_auth_is_in() -> None:
    """Readers full, the waiting places full of silent connections, the commander's connection, then ten
    more silent ones, all queued before the hub looks: the commander's AUTH is read when it is accepted."""
    import socket

    from evtol.wire.can_tcp import CONTROL_AUTH, CONTROL_ROLE, pack_control, parse_control

    token = new_token()
    with TcpCanHub(port=0, commander_token=token, max_clients=2, max_pending=4) as hub:
        socks = []
        try:
            for _ in range(2 + 4):
                socks.append(socket.create_connection(hub.address))
                time.sleep(0.01)
                hub.poll(0.05)
            assert hub.n_clients == 2 and hub.n_pending == 4
            cmd = socket.create_connection(hub.address)
            cmd.sendall(pack_control(CONTROL_AUTH, token))
            time.sleep(0.05)
            socks += [socket.create_connection(hub.address) for _ in range(10)]
            time.sleep(0.05)
            hub.poll(0.1)
            assert hub.commander_connected and hub.stats.pending_expired >= 10
            cmd.settimeout(WAIT_S)
            buf = b""
            while len(buf) < 18:
                hub.poll(0.01)
                buf += cmd.recv(64)
            size, role = parse_control(buf)
            assert role is not None and role.kind == CONTROL_ROLE and role.data[0] == 1
            cmd.close()
        finally:
            for s in socks:
                s.close()


def test_the_token_file_is_private_and_read_back(tmp_path) -> None:
    token = new_token()
    path = tmp_path / "d" / "can-4561.token"
    write_token_file(path, token)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert read_token_file(path) == token and token.hex() in path.read_text()
    os.chmod(path, 0o640)
    with pytest.raises(TokenFileError, match="not private"):
        read_token_file(path)
    os.chmod(path, 0o600)
    assert not remove_token_file(path, new_token()) and path.exists()  # another run's token: kept
    assert remove_token_file(path, token) and not path.exists()
    with pytest.raises(TokenFileError, match="no commander token file"):
        read_token_file(path)
    open_dir = tmp_path / "open"
    open_dir.mkdir(mode=0o777)
    os.chmod(open_dir, 0o777)
    with pytest.raises(TokenFileError, match="not a private directory"):
        write_token_file(open_dir / "t.token", token)
    assert default_token_path(4561).name == "can-4561.token"


def test_the_plant_refuses_a_command_far_in_the_future_and_keeps_a_near_one() -> None:
    from sitl.plant import MAX_EARLY_STEPS, PlantOptions, PlantProcess
    from sitl.plant_core import NonlinearPlant, PlantConfig

    af = load_airframe()
    proc = PlantProcess(NonlinearPlant(PlantConfig(airframe=af, altitude_m=10.0)),
                        PlantOptions(hil_port=0, can_port=0, quiet=True))
    try:
        assert stat.S_IMODE(proc.token_path.stat().st_mode) == 0o600
        got: dict[int, float] = {}
        frames = [CODEC.encode(EscCommand(1, 0.0, MAX_EARLY_STEPS + 1)), CODEC.encode(EscCommand(2, 0.0, 2**31)),
                  CODEC.encode(EscCommand(3, 50.0, MAX_EARLY_STEPS)), CODEC.encode(EscCommand(4, 60.0, 0))]
        proc._sort_commands(frames, 0, got)
        assert proc.counters.commands_refused_future == 1  # 2**31 ahead reads as late (the past), not stored
        assert got == {4: 60.0} and proc._pending == {MAX_EARLY_STEPS: {3: 50.0}}
        path = proc.token_path
    finally:
        proc.close()
    assert not path.exists()  # removed with the run


def test_a_status_lost_on_the_bus_is_filled_with_that_escs_previous_one() -> None:
    fill = StatusFill()
    prev = {i: EscStatus(i, 100.0 + i, 6e4, 0, 7) for i in range(1, 7)}
    assert fill.fill({1: prev[1]}) is None  # nobody to stand in yet
    for s in prev.values():
        fill.observe(s)
    fill.observe(EscStatus(2, 1.0, 1.0, 0, 3))  # an older (delayed) one does not replace the newest
    now = {i: EscStatus(i, 90.0, 5e4, 0, 8) for i in (1, 3, 4, 5, 6)}
    done, missing = fill.fill(now)
    assert missing == (2,) and done[2] == prev[2] and done[1] == now[1] and fill.filled == 1


# ---- the processes ----------------------------------------------------------------------------------
def _connect_reader(port: int, timeout_s: float = 60.0) -> can.BusABC:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return can.Bus(interface="evtol_tcp", channel=f"127.0.0.1:{port}")
        except can.CanError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def test_a_second_can_client_commanding_zero_and_disarm_while_hovering_changes_nothing(tmp_path):
    """The attack of issue 13: read a status to learn the step, then send zero and disarmed commands for
    the next 300 steps, again and again. Today's plant refuses all of them at the hub; the vehicle holds
    its hover to under 0.05 m."""
    mpath, rec = tmp_path / "m.json", tmp_path / "r.npz"
    with stack() as st:
        plant = st.plant("--air-start", "10", "--duration", "4", "--speed-factor", "max", "--metrics-json",
                         str(mpath), "--record", str(rec), log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "5", log=tmp_path / "ap.log")
        rogue = _connect_reader(st.can_port)
        sent = 0
        try:
            step = None
            deadline = time.monotonic() + 60
            while step is None and time.monotonic() < deadline:
                for f in rogue.recv_batch(0.1):
                    d = CODEC.decode(f)
                    if isinstance(d, EscStatus):
                        step = d.step
            assert step is not None, "the plant never stepped"
            end = time.monotonic() + 2.0
            while time.monotonic() < end and plant.poll() is None:
                for f in rogue.recv_batch(0.0):
                    d = CODEC.decode(f)
                    if isinstance(d, EscStatus):
                        step = max(step, d.step)
                batch = [CODEC.encode(EscCommand(i, 0.0, step + j, armed=False)) for j in range(1, 301)
                         for i in range(1, 7)]
                rogue.send_batch(batch)
                sent += len(batch)
                time.sleep(0.05)
        finally:
            rogue.shutdown()
        assert wait(plant, 120) == 0, (tmp_path / "plant.log").read_text()[-3000:]
    m = json.loads(mpath.read_text())
    link, hub = m["link"], m["link"]["can"]["hub"]
    z = np.load(rec)["x"][:, 11]  # x12, vertical position (up), m
    band = float(z.max() - z.min())
    print(f"rogue frames sent {sent}, refused {hub['frames_refused_reader']}, altitude band {band:.2e} m")
    assert sent >= 1800 * 10
    assert hub["frames_refused_reader"] == sent and hub["commands_refused_reader"] == sent
    assert link["steps"] == 4000 and band < 0.05
    assert 6 * 4000 <= link["commands_received"] <= 6 * (4000 + link["resends"])
    assert "read-only" in (tmp_path / "plant.log").read_text()


def test_sixteen_idle_can_clients_and_an_autopilot_restart_commanding_again_within_2_s(tmp_path):
    """16 idle clients fill the hub's reader slots; the autopilot is killed and restarted: the new one is
    admitted as the commander at once (no reconnect storm), commands within 2 s of its first heartbeat
    and keeps heartbeating."""
    mpath = tmp_path / "m.json"
    ap_log2 = tmp_path / "ap2.log"
    with stack() as st:
        plant = st.plant("--air-start", "10", "--duration", "600", "--speed-factor", "1", "--metrics-json",
                         str(mpath), log=tmp_path / "plant.log")
        ap = st.autopilot("--reconnect-timeout", "30", log=tmp_path / "ap1.log", gcs=True)
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{st.gcs_port}", source_system=255,
                                          source_component=190)
        idle: list[can.BusABC] = []
        try:
            assert conn.wait_heartbeat(timeout=60) is not None
            idle = [_connect_reader(st.can_port) for _ in range(16)]
            time.sleep(0.5)
            probe = can.Bus(interface="evtol_tcp", channel=f"127.0.0.1:{st.can_port}")  # a 17th: no slot
            try:
                with pytest.raises(can.CanOperationError):
                    probe.recv(5.0)
            finally:
                probe.shutdown()
            os.killpg(ap.pid, signal.SIGKILL)
            ap.wait(10)
            # One idle client becomes the watcher (a reader gets the commander's frames): first drain what
            # the dead autopilot's time left in it; the plant waits for a commander meanwhile, so every
            # command after this is the restarted autopilot's.
            watcher = idle[0]
            quiet_since = time.monotonic()
            while time.monotonic() - quiet_since < 0.5:
                if watcher.recv_batch(0.05):
                    quiet_since = time.monotonic()
            while conn.recv_match(blocking=False) is not None:  # heartbeats of the first autopilot
                pass
            t_restart = time.monotonic()
            st.autopilot("--reconnect-timeout", "30", log=ap_log2, gcs=True)
            beats: list[float] = []
            t_command = None
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and (t_command is None or len([b for b in beats if b > t_command]) < 3):
                m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
                if m is not None and m.get_srcSystem() == 1:
                    beats.append(time.monotonic())
                for f in watcher.recv_batch(0.0):
                    if t_command is None and beats and isinstance(CODEC.decode(f), EscCommand):
                        t_command = time.monotonic()
            assert beats and t_command is not None, ap_log2.read_text()[-2000:]
        finally:
            conn.close()
            for b in idle:
                b.shutdown()
        plant.send_signal(signal.SIGINT)
        wait(plant, 30)
    first_beat = beats[0]
    gaps = np.diff(beats)
    print(f"restart -> first heartbeat {first_beat - t_restart:.2f} s, first heartbeat -> commanding "
          f"{t_command - first_beat:.3f} s, heartbeat gaps max {gaps.max() if len(gaps) else 0:.2f} s")
    assert t_command - first_beat < 2.0
    print("heartbeats after the restart (s):", [round(b - first_beat, 2) for b in beats])
    # 1 Hz of simulated time; on a loaded 2-core machine lockstep at --speed-factor 1 ran at 0.25-0.5x (measured
    # gaps 2.3-3.8 s), so the bound is loose: what it catches is silence (issue 13: 27 s without a heartbeat)
    assert len(beats) >= 4 and gaps.max() < 6.0
    text = ap_log2.read_text()
    assert text.count("connected to the plant") == 1, text[-2000:]  # admitted at once, no retry storm
    plant_log = (tmp_path / "plant.log").read_text()
    assert plant_log.count("CAN commander connected") == 2
