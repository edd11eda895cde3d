"""CAN over TCP loopback: bus semantics, framing, bad input, connection loss, python-can tools.

Every test uses an OS-chosen port (port 0), bounds every wait, and closes every socket.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest

from evtol.wire.can_tcp import (
    HEADER_SIZE,
    MAGIC,
    MESSAGE_ARGS,
    HubLocalBus,
    MalformedRecordError,
    TcpCanBus,
    TcpCanHub,
    check_header,
    new_message,
    pack_record,
    pack_records,
    parse_channel,
    parse_record,
    parse_records,
    unpack_record,
)
from evtol.wire.motor_bus import EscCommand, EscStatus, MotorBusCodec

WAIT_S = 2.0


# ---- helpers ------------------------------------------------------------------------------------
@pytest.fixture
def hub() -> Iterator[TcpCanHub]:
    h = TcpCanHub(port=0)
    try:
        yield h
    finally:
        h.close()


@contextlib.contextmanager
def client(hub: TcpCanHub, n_expected: int | None = None) -> Iterator[TcpCanBus]:
    """A TcpCanBus attached to ``hub``; waits until the hub accepted it (``n_expected`` clients)."""
    bus = can.Bus(interface="evtol_tcp", channel=hub.channel)
    try:
        assert isinstance(bus, TcpCanBus)
        want = n_expected if n_expected is not None else hub.n_clients + 1
        assert hub.wait_for_clients(want, WAIT_S)
        yield bus
    finally:
        bus.shutdown()


@contextlib.contextmanager
def raw_socket(hub: TcpCanHub, rcvbuf: int | None = None) -> Iterator[socket.socket]:
    """A plain TCP socket attached to the hub (to send bytes no python-can bus would)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        if rcvbuf is not None:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(WAIT_S)
        n = hub.n_clients
        s.connect(hub.address)
        assert hub.wait_for_clients(n + 1, WAIT_S)
        yield s
    finally:
        s.close()


def pump(hub: TcpCanHub, until: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    """Poll the hub until ``until()`` holds or the timeout passes."""
    deadline = time.monotonic() + timeout_s
    while not until():
        if time.monotonic() > deadline:
            return False
        hub.poll(0.01)
    return True


def recv_pumping(hub: TcpCanHub, bus: can.BusABC, timeout_s: float = WAIT_S) -> can.Message | None:
    """Receive on a TCP client while the (same-thread) hub keeps routing."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        hub.poll(0.0)
        msg = bus.recv(0.005)
        if msg is not None:
            return msg
    return None


def frame(arb: int, payload: bytes, fd: bool = False) -> can.Message:
    return can.Message(arbitration_id=arb, data=payload, is_extended_id=False, is_fd=fd)


def split_records(buf: bytes | bytearray) -> tuple[list[bytes], int, MalformedRecordError | None]:
    """Complete records at the start of ``buf``: (records as bytes, bytes they use, error).

    The reference the record parsers are checked against, one ``check_header`` per record.
    Scanning stops at the first incomplete record, or at the first bad header, which is returned
    as ``error`` (the records before it are good and returned).
    """
    out: list[bytes] = []
    pos = 0
    while len(buf) - pos >= HEADER_SIZE:
        try:
            size = check_header(buf, pos)
        except MalformedRecordError as exc:
            return out, pos, exc
        if len(buf) - pos < size:
            break
        out.append(bytes(buf[pos : pos + size]))
        pos += size
    return out, pos, None


# ---- entry point and addresses ------------------------------------------------------------------
def test_can_bus_factory_builds_the_evtol_tcp_interface_from_its_entry_point(hub: TcpCanHub) -> None:
    with client(hub) as bus:
        assert type(bus) is TcpCanBus
        assert bus.protocol is can.CanProtocol.CAN_FD
        assert bus.channel_info == f"evtol_tcp {hub.channel}" and bus.connected
        assert TcpCanBus._detect_available_configs()[0]["interface"] == "evtol_tcp"


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.10", "::1", "example.com", "224.0.0.1"])
def test_hub_refuses_any_bind_address_outside_127_0_0_0_8(host: str) -> None:
    with pytest.raises(ValueError, match="loopback"):
        TcpCanHub(host=host, port=0)


def test_hub_binds_any_address_inside_127_0_0_0_8() -> None:
    with TcpCanHub(host="127.0.0.2", port=0) as h:
        assert h.address[0] == "127.0.0.2"


@pytest.mark.parametrize("channel", ["10.0.0.1:4561", "0.0.0.0:4561", "[::1]:4561", "host:4561"])
def test_client_refuses_a_non_loopback_channel(channel: str) -> None:
    with pytest.raises(can.CanInitializationError, match="loopback"):
        can.Bus(interface="evtol_tcp", channel=channel)


def test_channel_parsing_accepts_host_port_port_and_int() -> None:
    assert parse_channel("127.0.0.1:4561") == ("127.0.0.1", 4561)
    assert parse_channel("4562") == ("127.0.0.1", 4562)
    assert parse_channel(":4563") == ("127.0.0.1", 4563)
    assert parse_channel(4564) == ("127.0.0.1", 4564)
    assert parse_channel("localhost:1") == ("127.0.0.1", 1)
    assert parse_channel(None) == ("127.0.0.1", 4561)
    with pytest.raises(ValueError):
        parse_channel("127.0.0.1:70000")


def test_client_without_a_hub_fails_to_initialise_quickly() -> None:
    with socket.socket() as reserved:  # bound, not listening: the port is ours and refuses connections
        reserved.bind(("127.0.0.1", 0))
        port = reserved.getsockname()[1]
        t0 = time.monotonic()
        with pytest.raises(can.CanInitializationError, match="cannot connect"):
            can.Bus(interface="evtol_tcp", channel=f"127.0.0.1:{port}", connect_timeout_s=1.0)
        assert time.monotonic() - t0 < 1.5


# ---- bus semantics ------------------------------------------------------------------------------
def test_a_client_frame_reaches_the_local_endpoint_and_other_clients_but_not_its_sender(hub: TcpCanHub) -> None:
    local = hub.local_bus()
    assert isinstance(local, HubLocalBus) and hub.local_bus() is local
    with client(hub) as a, client(hub) as b:
        a.send(frame(0x101, b"\x01\x02"))
        got = local.recv(WAIT_S)
        assert got is not None and got.arbitration_id == 0x101 and bytes(got.data) == b"\x01\x02"
        assert got.is_rx and got.channel == hub.channel
        got_b = recv_pumping(hub, b)
        assert got_b is not None and bytes(got_b.data) == b"\x01\x02"
        assert a.recv(0.05) is None  # no echo to the sender
    assert hub.stats.frames_received == 1 and hub.stats.frames_delivered == 2


def test_local_frames_reach_every_client_in_order_and_not_the_local_endpoint(hub: TcpCanHub) -> None:
    local = hub.local_bus()
    codec = MotorBusCodec()
    with client(hub) as a, client(hub) as b:
        statuses = [EscStatus(esc=i, rotor_speed_rad_s=100.0 + i, power_W=6e4, flags=0, step=9) for i in range(1, 7)]
        local.send(codec.encode(statuses[0]))
        local.send_batch([codec.encode(s) for s in statuses[1:]])
        for bus in (a, b):
            got = [codec.decode(bus.recv(WAIT_S)) for _ in statuses]
            assert got == statuses
        assert local.recv(0.05) is None
    assert hub.stats.frames_sent_local == 6


def test_order_is_preserved_per_sender_with_interleaved_senders(hub: TcpCanHub) -> None:
    n = 400
    with client(hub) as a, client(hub) as b:
        for k in range(n):
            a.send(frame(0x101, k.to_bytes(2, "little")))
        b.send_batch([frame(0x102, k.to_bytes(2, "little")) for k in range(n)])
        got: dict[int, list[int]] = {0x101: [], 0x102: []}
        assert pump(hub, lambda: hub.stats.frames_received == 2 * n)
        local = hub.local_bus()
        for _ in range(2 * n):
            m = local.recv(WAIT_S)
            assert m is not None
            got[m.arbitration_id].append(int.from_bytes(m.data, "little"))
        assert got[0x101] == list(range(n)) and got[0x102] == list(range(n))
        from_b = [int.from_bytes(a.recv(WAIT_S).data, "little") for _ in range(n)]
        from_a = [int.from_bytes(b.recv(WAIT_S).data, "little") for _ in range(n)]
        assert from_a == list(range(n)) and from_b == list(range(n))


def test_extended_remote_error_and_fd_frames_cross_the_hub_unchanged(hub: TcpCanHub) -> None:
    sent = [
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\xaa\xbb\xcc", is_extended_id=True, timestamp=12.5),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False, timestamp=13.0),
        can.Message(arbitration_id=0x0, is_error_frame=True, data=b"\x04", is_extended_id=False, timestamp=14.0),
        can.Message(
            arbitration_id=0x7FF, data=bytes(range(64)), is_fd=True, bitrate_switch=False,
            error_state_indicator=True, is_extended_id=False, timestamp=15.0,
        ),
    ]  # fmt: skip
    with client(hub) as a:
        for m in sent:
            a.send(m)
        for m in sent:
            got = hub.local_bus().recv(WAIT_S)
            assert got is not None and got.equals(m, timestamp_delta=0.0, check_channel=False, check_direction=False)


def test_python_can_notifier_reads_the_tcp_bus_and_stops_cleanly(hub: TcpCanHub) -> None:
    with client(hub) as a:
        reader = can.BufferedReader()
        notifier = can.Notifier(a, [reader], timeout=0.02)
        try:
            hub.local_bus().send(frame(0x201, b"\x07"))
            got = None
            deadline = time.monotonic() + WAIT_S
            while got is None and time.monotonic() < deadline:
                hub.poll(0.005)
                got = reader.get_message(0.01)
            assert got is not None and bytes(got.data) == b"\x07"
        finally:
            notifier.stop(timeout=WAIT_S)


def test_recv_batch_returns_every_buffered_frame_at_once_on_both_ends(hub: TcpCanHub) -> None:
    local = hub.local_bus()
    with client(hub) as a:
        a.send_batch([frame(0x101 + i, bytes([i])) for i in range(6)])
        got = local.recv_batch(WAIT_S)
        assert pump(hub, lambda: hub.stats.frames_received == 6)
        got += local.recv_batch(0.0)
        assert [m.arbitration_id for m in got] == [0x101 + i for i in range(6)]
        local.send_batch([frame(0x201 + i, bytes([i])) for i in range(6)])
        back: list[can.Message] = []
        deadline = time.monotonic() + WAIT_S
        while len(back) < 6 and time.monotonic() < deadline:
            back += a.recv_batch(0.1)
        assert [m.data[0] for m in back] == list(range(6))
        assert a.recv_batch(0.02) == [] and local.recv_batch(0.0) == []


def test_recv_batch_applies_can_filters(hub: TcpCanHub) -> None:
    bus = can.Bus(interface="evtol_tcp", channel=hub.channel, can_filters=[{"can_id": 0x201, "can_mask": 0x7FF}])
    try:
        assert hub.wait_for_clients(1, WAIT_S)
        hub.local_bus().send_batch([frame(0x202, b"no"), frame(0x201, b"yes")])
        got: list[can.Message] = []
        deadline = time.monotonic() + WAIT_S
        while not got and time.monotonic() < deadline:
            got = bus.recv_batch(0.1)
        assert [bytes(m.data) for m in got] == [b"yes"]
    finally:
        bus.shutdown()


def test_recv_timeouts_are_bounded(hub: TcpCanHub) -> None:
    with client(hub) as a:
        t0 = time.monotonic()
        assert a.recv(0.05) is None
        assert hub.local_bus().recv(0.05) is None
        assert hub.recv_local(0.0) is None
        assert time.monotonic() - t0 < 1.0


# ---- framing ------------------------------------------------------------------------------------
def test_records_split_across_tcp_segments_reassemble_at_the_hub(hub: TcpCanHub) -> None:
    msgs = [frame(0x101, b"\x11" * 8), frame(0x201, bytes(range(12)), fd=True)]
    blob = b"".join(pack_record(m, now=1.0) for m in msgs)
    with raw_socket(hub) as s:
        for i in range(len(blob)):  # one byte per segment (TCP_NODELAY), the hub polled in between
            s.sendall(blob[i : i + 1])
            hub.poll(0.001)
        assert pump(hub, lambda: hub.stats.frames_received == 2)
    for m in msgs:
        got = hub.recv_local(WAIT_S)
        assert got is not None and got.equals(m, timestamp_delta=None, check_channel=False, check_direction=False)
    assert hub.stats.malformed_records == 0


def test_records_split_across_tcp_segments_reassemble_at_the_client() -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        bus = TcpCanBus(channel=f"127.0.0.1:{listener.getsockname()[1]}")
        try:
            listener.settimeout(WAIT_S)
            peer, _ = listener.accept()
            with peer:
                rec = pack_record(frame(0x202, bytes(range(12)), fd=True), now=2.0)
                peer.sendall(rec[:5])
                assert bus.recv(0.05) is None
                peer.sendall(rec[5 : HEADER_SIZE + 3])
                assert bus.recv(0.05) is None
                peer.sendall(rec[HEADER_SIZE + 3 :] + rec)  # the rest, and a second copy at once
                for _ in range(2):
                    got = bus.recv(WAIT_S)
                    assert got is not None and bytes(got.data) == bytes(range(12)) and got.timestamp == 2.0
        finally:
            bus.shutdown()


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x101, data=bytes(9), is_extended_id=False, check=False),
        can.Message(arbitration_id=0x101, data=bytes(9), is_fd=True, is_extended_id=False, check=False),
        can.Message(arbitration_id=0x800, data=b"", is_extended_id=False, check=False),
        can.Message(arbitration_id=0x2000_0000, data=b"", is_extended_id=True, check=False),
        can.Message(arbitration_id=0x1, is_remote_frame=True, is_fd=True, is_extended_id=False, check=False),
        can.Message(arbitration_id=0x1, data=b"", timestamp=float("nan"), is_extended_id=False, check=False),
    ],
)
def test_pack_record_refuses_frames_no_can_bus_could_carry(msg: can.Message) -> None:
    with pytest.raises(ValueError):
        pack_record(msg)


def test_record_header_checks_reject_each_framing_violation() -> None:
    good = bytearray(pack_record(frame(0x101, bytes(8)), now=1.0))
    assert check_header(good) == HEADER_SIZE + 8
    variants = {
        "bad magic": (0, b"\x00\x01"),
        "unknown flag bits": (2, b"\x40"),
        "classic length": (3, b"\x09"),
        "BRS/ESI": (2, b"\x04"),
        "id out of range": (4, (0x800).to_bytes(4, "little")),
    }
    for reason, (offset, patch) in variants.items():
        bad = bytearray(good)
        bad[offset : offset + len(patch)] = patch
        with pytest.raises(MalformedRecordError):
            check_header(bad)
        records, used, error = split_records(good + bad)
        assert len(records) == 1 and used == len(good) and error is not None, reason
    roundtrip = unpack_record(good)
    assert roundtrip.arbitration_id == 0x101 and roundtrip.timestamp == 1.0
    with pytest.raises(MalformedRecordError, match="incomplete"):
        unpack_record(good[:-1])


def _record_variants() -> list[can.Message]:
    """One message of every kind the wire carries: classic, FD (with BRS/ESI), extended, remote, error."""
    return [
        frame(0x101, bytes(range(8))),
        frame(0x000, b""),
        frame(0x7FF, b"\x01\x02\x03"),
        frame(0x201, bytes(range(12)), fd=True),
        can.Message(
            arbitration_id=0x1FFFFFFF,
            data=bytes(64),
            is_extended_id=True,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=True,
            timestamp=12.5,
        ),  # fmt: skip
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=6, is_extended_id=False),
        can.Message(arbitration_id=0x0, is_error_frame=True, data=b"\x04", is_extended_id=False),
        can.Message(arbitration_id=0x18FF00, data=b"\xff" * 5, is_extended_id=True, timestamp=-1.0),
    ]


def test_new_message_is_can_message_called_positionally_and_equals_the_keyword_form() -> None:
    assert new_message is can.Message  # python-can 4.x: no adapter
    assert tuple(inspect.signature(can.Message).parameters) == MESSAGE_ARGS
    a = new_message(3.5, 0x1AB, False, False, False, "ch", 12, bytearray(12), True, True, True, False, False)
    b = can.Message(timestamp=3.5, arbitration_id=0x1AB, is_extended_id=False, channel="ch", dlc=12,
                    data=bytes(12), is_fd=True, is_rx=True, bitrate_switch=True)  # fmt: skip
    assert a.equals(b) and a.is_rx and a.channel == "ch"


def test_new_message_falls_back_to_keywords_if_python_can_reorders_its_constructor(monkeypatch) -> None:
    from evtol.wire.can_tcp import record

    def reordered(obj):
        params = [inspect.Parameter(n, inspect.Parameter.POSITIONAL_OR_KEYWORD) for n in reversed(MESSAGE_ARGS)]
        return inspect.Signature(params)

    monkeypatch.setattr(record.inspect, "signature", reordered)
    adapter = record._positional_message_constructor()
    assert adapter is not can.Message
    m = adapter(1.0, 0x10, True, False, False, None, 2, b"\x01\x02", False, True, False, False, False)
    assert m.equals(can.Message(timestamp=1.0, arbitration_id=0x10, data=b"\x01\x02"))


def _outcome(fn, *args) -> object:
    """fn's size result, or the text of the MalformedRecordError it raised."""
    try:
        return fn(*args)
    except MalformedRecordError as exc:
        return f"error: {exc}"


def test_fast_header_checks_accept_exactly_what_check_header_accepts() -> None:
    """Every flags byte x every length byte; ids at and past the limit; non-finite timestamps."""
    import struct

    header = struct.Struct("<2sBBId")
    pad = bytes(64)
    cases = [(flags, n, 0, 1.0) for flags in range(256) for n in range(256)]
    cases += [(flags, n, arb, ts) for flags in range(0x40) for n in (0, 8, 12)
              for arb, ts in ((0x7FF, 1.0), (0x800, 1.0), (0x1FFFFFFF, 0.0), (0x20000000, 0.0), (5, math.inf),
                              (5, -math.inf), (5, math.nan))]  # fmt: skip
    accepted = 0
    for flags, n, arb, ts in cases:
        rec = header.pack(MAGIC, flags, n, arb, ts) + pad
        want = _outcome(check_header, rec)
        assert _outcome(lambda r: parse_record(r)[0], rec) == want, (flags, n, arb, ts)
        if isinstance(want, int):
            rec = rec[:want]  # exactly one record
        _recs, used, error = split_records(rec)
        _msgs, used2, error2 = parse_records(rec)
        if isinstance(want, int):
            accepted += 1
            assert used == used2 == want and error is None and error2 is None
        else:
            assert used == used2 == 0 and f"error: {error}" == f"error: {error2}" == want
    assert accepted > 400  # a real share of the cases is valid
    with pytest.raises(MalformedRecordError, match="bad magic"):
        parse_record(header.pack(b"\xca\x02", 0, 0, 0, 0.0))


def test_pack_records_and_parse_records_match_the_one_record_functions() -> None:
    msgs = _record_variants()
    blob = pack_records(msgs, now=7.0)
    assert blob == b"".join(pack_record(m, now=7.0) for m in msgs)
    for buf in (blob, bytearray(blob), memoryview(blob)):
        got, used, error = parse_records(buf, channel="x")
        assert used == len(blob) and error is None and len(got) == len(msgs)
        pos = 0
        for m, g in zip(msgs, got, strict=True):
            one = unpack_record(blob, pos, channel="x")
            pos += len(pack_record(m, now=7.0))
            for attr in (
                "timestamp",
                "arbitration_id",
                "is_extended_id",
                "is_remote_frame",
                "is_error_frame",
                "channel",
                "dlc",
                "data",
                "is_fd",
                "is_rx",
                "bitrate_switch",
                "error_state_indicator",
            ):
                assert getattr(g, attr) == getattr(one, attr), attr  # fmt: skip
            assert type(g.data) is bytearray and g.is_rx
            assert g.equals(m, timestamp_delta=None, check_channel=False, check_direction=False)
            assert g.timestamp == (m.timestamp or 7.0)
    # an incomplete last record is left for later; a bad one after good ones is reported after them
    got, used, error = parse_records(blob[:-1])
    assert len(got) == len(msgs) - 1 and used == len(blob) - len(pack_record(msgs[-1], now=7.0)) and error is None
    bad = bytearray(pack_record(msgs[0], now=7.0))
    bad[2] = 0x40
    got, used, error = parse_records(pack_record(msgs[0], now=7.0) + bytes(bad))
    assert len(got) == 1 and used == HEADER_SIZE + 8 and "unknown flag bits" in str(error)
    with pytest.raises(ValueError, match="not a valid FD length"):
        pack_records([msgs[0], can.Message(arbitration_id=1, data=bytes(9), is_fd=True, is_extended_id=False)])
    assert pack_records([]) == b""


def test_pack_record_does_not_keep_a_reference_to_the_message_data() -> None:
    m = frame(0x101, bytes(8))
    rec = pack_record(m, now=1.0)
    m.data[0] = 0xFF
    assert rec[HEADER_SIZE] == 0 and isinstance(rec, bytes)
    got = unpack_record(rec)
    got.data[1] = 0xEE  # a received message owns its data
    assert rec[HEADER_SIZE + 1] == 0


def test_client_recv_batch_delivers_good_records_before_a_malformed_one_then_fails() -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        bus = TcpCanBus(channel=f"127.0.0.1:{listener.getsockname()[1]}")
        try:
            listener.settimeout(WAIT_S)
            peer, _ = listener.accept()
            with peer:
                good = [pack_record(frame(0x100 + k, bytes([k])), now=1.0) for k in range(3)]
                peer.sendall(b"".join(good) + b"\x00" * 32)
                got: list[can.Message] = []
                deadline = time.monotonic() + WAIT_S
                while len(got) < 3 and time.monotonic() < deadline:
                    got += bus.recv_batch(0.05)
                assert [m.arbitration_id for m in got] == [0x100, 0x101, 0x102]
                assert bus.stats.frames_received == 3
                with pytest.raises(can.CanOperationError, match="malformed"):
                    bus.recv_batch(WAIT_S)
                assert not bus.connected
        finally:
            bus.shutdown()


def test_hub_local_endpoint_gets_each_client_frame_parsed_once_with_the_hub_channel(hub: TcpCanHub) -> None:
    msgs = _record_variants()
    with client(hub) as a:
        a.send_batch(msgs)
        got: list[can.Message] = []
        deadline = time.monotonic() + WAIT_S
        while len(got) < len(msgs) and time.monotonic() < deadline:
            got += hub.local_bus().recv_batch(0.05)
    assert len(got) == len(msgs)
    for m, g in zip(msgs, got, strict=True):
        assert g.equals(m, timestamp_delta=None, check_channel=False, check_direction=False)
        assert g.channel == hub.channel and g.is_rx and type(g.data) is bytearray


# ---- bad input ----------------------------------------------------------------------------------
def test_hub_drops_a_sender_of_random_bytes_and_keeps_serving_other_clients(hub: TcpCanHub) -> None:
    rng = np.random.default_rng(2024)
    garbage = rng.integers(0, 256, size=4096, dtype=np.uint8).tobytes()
    assert garbage[:2] != MAGIC
    local = hub.local_bus()
    with client(hub) as a, client(hub) as b:
        with raw_socket(hub) as s:
            s.sendall(garbage)
            assert pump(hub, lambda: hub.stats.clients_dropped_malformed == 1)
            assert hub.n_clients == 2
        assert hub.stats.malformed_records == 1 and "malformed record: bad magic" in hub.last_drop_reason
        a.send(frame(0x101, b"ok"))
        got = local.recv(WAIT_S)
        assert got is not None and bytes(got.data) == b"ok"
        got_b = recv_pumping(hub, b)
        assert got_b is not None and bytes(got_b.data) == b"ok"
        local.send(frame(0x201, b"back"))
        assert bytes(a.recv(WAIT_S).data) == b"back"


def test_good_records_before_garbage_are_delivered_then_the_sender_is_dropped(hub: TcpCanHub) -> None:
    good = pack_record(frame(0x105, b"\x05"), now=1.0)
    bad = MAGIC + bytes([0x00, 9]) + bytes(12)  # classic frame of 9 bytes
    with raw_socket(hub) as s:
        s.sendall(good + good + bad + good)
        assert pump(hub, lambda: hub.stats.clients_dropped_malformed == 1)
    assert hub.stats.frames_received == 2 and hub.stats.malformed_records == 1
    assert hub.recv_local(0.0) is not None and hub.recv_local(0.0) is not None and hub.recv_local(0.0) is None


def test_a_record_truncated_by_a_disconnect_is_counted(hub: TcpCanHub) -> None:
    rec = pack_record(frame(0x101, bytes(8)), now=1.0)
    with raw_socket(hub) as s:
        s.sendall(rec + rec[:10])
    assert pump(hub, lambda: hub.stats.clients_closed == 1)
    assert hub.stats.frames_received == 1 and hub.stats.malformed_records == 1 and hub.n_clients == 0


def test_a_stalled_half_record_does_not_block_other_clients(hub: TcpCanHub) -> None:
    rec = pack_record(frame(0x101, bytes(8)), now=1.0)
    local = hub.local_bus()
    with raw_socket(hub) as s, client(hub) as a:
        s.sendall(rec[:20])  # never completed
        for k in range(20):
            a.send(frame(0x102, bytes([k])))
            got = local.recv(WAIT_S)
            assert got is not None and got.data[0] == k
        local.send(frame(0x201, b"x"))
        assert bytes(a.recv(WAIT_S).data) == b"x"
        assert hub.stats.malformed_records == 0 and hub.n_clients == 2


def test_client_receiving_garbage_raises_can_operation_error_and_stays_failed() -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        bus = TcpCanBus(channel=f"127.0.0.1:{listener.getsockname()[1]}")
        try:
            listener.settimeout(WAIT_S)
            peer, _ = listener.accept()
            with peer:
                peer.sendall(b"\x00" * 32)
                with pytest.raises(can.CanOperationError, match="malformed"):
                    bus.recv(WAIT_S)
                assert not bus.connected and "malformed" in (bus.error or "")
                with pytest.raises(can.CanOperationError):
                    bus.send(frame(0x101, b""))
        finally:
            bus.shutdown()


def test_a_client_refuses_an_invalid_frame_without_corrupting_the_stream(hub: TcpCanHub) -> None:
    with client(hub) as a:
        with pytest.raises(can.CanOperationError, match="cannot send"):
            a.send(can.Message(arbitration_id=0x101, data=bytes(9), is_extended_id=False, check=False))
        a.send(frame(0x101, b"fine"))
        got = hub.local_bus().recv(WAIT_S)
        assert got is not None and bytes(got.data) == b"fine"
    assert hub.stats.malformed_records == 0


# ---- connection loss, backpressure, limits ------------------------------------------------------
def test_hub_shutdown_makes_client_recv_and_send_raise_instead_of_hanging() -> None:
    h = TcpCanHub(port=0)
    try:
        bus = can.Bus(interface="evtol_tcp", channel=h.channel)
        assert h.wait_for_clients(1, WAIT_S)
    finally:
        h.close()
    try:
        t0 = time.monotonic()
        with pytest.raises(can.CanOperationError, match="closed the connection"):
            bus.recv(WAIT_S)
        assert time.monotonic() - t0 < WAIT_S
        with pytest.raises(can.CanOperationError, match="closed the connection"):
            bus.send(frame(0x101, b""))
        assert not bus.connected
    finally:
        bus.shutdown()


def test_send_times_out_when_the_hub_stops_reading() -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        bus = TcpCanBus(channel=f"127.0.0.1:{listener.getsockname()[1]}")
        try:
            listener.settimeout(WAIT_S)
            peer, _ = listener.accept()
            with peer:  # never reads
                batch = [frame(0x101, bytes(8))] * 2000
                with pytest.raises(can.CanTimeoutError):
                    for _ in range(2000):  # bounded: at most ~56 MB, far above the socket buffers
                        bus.send_batch(batch, timeout=0.0)
                assert bus.stats.send_timeouts == 1 and bus.connected
        finally:
            bus.shutdown()


def test_a_client_that_never_reads_is_dropped_when_its_backlog_overflows() -> None:
    with TcpCanHub(port=0, max_backlog_bytes=64 * 1024) as h:
        batch = [frame(0x201, bytes(64), fd=True)] * 500  # 40 kB per batch
        with raw_socket(h, rcvbuf=4096):
            for _ in range(400):  # bounded: 16 MB, well above the kernel's 4 MB send buffer cap
                h.send_local_many(batch)
                h.poll(0.0)
                if h.stats.clients_dropped_backlog:
                    break
            assert h.stats.clients_dropped_backlog == 1 and h.n_clients == 0
            assert "backlog" in h.last_drop_reason
        with client(h) as c:  # the hub still serves newcomers
            h.local_bus().send(frame(0x201, b"again"))
            assert bytes(c.recv(WAIT_S).data) == b"again"


def test_clients_beyond_max_clients_are_refused_and_see_a_closed_connection() -> None:
    with TcpCanHub(port=0, max_clients=1) as h:
        with client(h) as first:
            second = can.Bus(interface="evtol_tcp", channel=h.channel)
            try:
                assert pump(h, lambda: h.stats.clients_refused == 1)
                with pytest.raises(can.CanOperationError):
                    second.recv(WAIT_S)
            finally:
                second.shutdown()
            assert h.n_clients == 1 and first.connected


def test_the_local_queue_keeps_the_newest_frames_when_nobody_reads_it() -> None:
    with TcpCanHub(port=0, local_queue_len=10) as h:
        with client(h) as a:
            a.send_batch([frame(0x101, bytes([k])) for k in range(25)])
            assert pump(h, lambda: h.stats.frames_received == 25)
        assert h.stats.local_queue_drops == 15
        assert [h.recv_local(0.0).data[0] for _ in range(10)] == list(range(15, 25))


def test_a_closed_hub_refuses_to_be_used() -> None:
    h = TcpCanHub(port=0)
    local = h.local_bus()
    h.close()
    h.close()  # idempotent
    assert h.closed
    with pytest.raises(can.CanOperationError):
        h.poll(0.0)
    with pytest.raises(can.CanOperationError):
        local.send(frame(0x201, b""))


# ---- the motor bus end to end, and python-can's own tools ---------------------------------------
def test_one_lockstep_step_of_six_commands_and_six_statuses_over_the_hub(hub: TcpCanHub) -> None:
    codec_ap, codec_plant = MotorBusCodec(), MotorBusCodec()
    local = hub.local_bus()
    with client(hub) as autopilot:
        for k in range(3):
            autopilot.send_batch([codec_ap.encode(EscCommand(esc=i, u_rad_s2=87.96, step=k)) for i in range(1, 7)])
            cmds = [codec_plant.decode(local.recv(WAIT_S)) for _ in range(6)]
            assert [c.step for c in cmds] == [k] * 6 and [c.esc for c in cmds] == [1, 2, 3, 4, 5, 6]
            local.send_batch(
                [codec_plant.encode(EscStatus(esc=c.esc, rotor_speed_rad_s=100.7, power_W=6.2e4, flags=0, step=k))
                 for c in cmds]
            )  # fmt: skip
            statuses = [codec_ap.decode(autopilot.recv(WAIT_S)) for _ in range(6)]
            assert [s.step for s in statuses] == [k] * 6
    assert codec_ap.stats.rejected == 0 and codec_plant.stats.rejected == 0


def _read_until(proc: subprocess.Popen, hub: TcpCanHub, pattern: str, timeout_s: float) -> str:
    """Read the subprocess's stdout (polling the hub meanwhile) until ``pattern`` matches."""
    out = b""
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while time.monotonic() < deadline:
            hub.poll(0.0)
            if sel.select(0.02):
                chunk = os.read(fd, 65536)
                if not chunk:
                    break
                out += chunk
                if re.search(pattern, out.decode(errors="replace")):
                    break
    return out.decode(errors="replace")


def test_python_can_logger_attaches_to_the_hub_with_interface_evtol_tcp(hub: TcpCanHub) -> None:
    """``python -m can.logger -i evtol_tcp -c 127.0.0.1:PORT`` prints motor-bus frames."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "can.logger", "-i", "evtol_tcp", "-c", hub.channel, "--fd"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        assert hub.wait_for_clients(1, 20.0), "can.logger did not connect"
        banner = _read_until(proc, hub, r"Connected to TcpCanBus", 20.0)
        assert "Connected to TcpCanBus: evtol_tcp" in banner
        codec = MotorBusCodec()
        hub.local_bus().send(codec.encode(EscStatus(esc=1, rotor_speed_rad_s=100.7, power_W=6.2e4, flags=1, step=7)))
        out = _read_until(proc, hub, r"ID:\s+0*201\b.*DL:\s+12", 10.0)
        assert re.search(r"ID:\s+0*201\b.*DL:\s+12", out), out
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate(timeout=5.0)
    assert proc.returncode == 0
    assert pump(hub, lambda: hub.n_clients == 0)


def test_can_logger_file_decodes_with_cantools_and_the_dbc(hub: TcpCanHub, tmp_path) -> None:
    """``can.logger -f bus.log`` writes candump lines that ``cantools decode motor_bus.dbc`` reads."""
    from cantools.logreader import Parser

    from evtol.wire.motor_bus import load_database

    log = tmp_path / "bus.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "can.logger", "-i", "evtol_tcp", "-c", hub.channel, "-f", str(log)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        assert hub.wait_for_clients(1, 20.0), "can.logger did not connect"
        assert "Can Logger" in _read_until(proc, hub, r"Can Logger", 20.0)
        codec = MotorBusCodec()
        for _ in range(5):  # the file is written on exit; send a few times so the logger surely read one
            hub.local_bus().send(codec.encode(EscCommand(esc=4, u_rad_s2=87.96, step=1234)))
            pump(hub, lambda: False, timeout_s=0.1)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate(timeout=5.0)
    assert proc.returncode == 0
    db = load_database()
    with log.open() as f:
        entries = list(Parser(f))  # DataFrame per parsed line
    assert 1 <= len(entries) <= 5
    for frame_ in entries:
        assert frame_.frame_id == 0x104
        decoded = db.decode_message(frame_.frame_id, frame_.data, decode_choices=False)
        assert decoded["Step"] == 1234 and abs(decoded["PropAccelCmd"] - 87.96) < 1e-4


def test_parse_records_stops_at_a_mark_with_the_one_shared_error_and_builds_no_exception() -> None:
    """The MARK after every step's frames: parse_records returns the frames before it and the shared
    CONTROL_AHEAD (never raised, so no traceback is made per step); a bad header still gets its own error."""
    import gc

    from evtol.wire.can_tcp.record import CONTROL_AHEAD, is_control, pack_mark

    msgs = [can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False) for i in range(6)]
    blob = pack_records(msgs) + pack_mark(7)
    gc.collect()
    before = sum(1 for o in gc.get_objects() if type(o).__name__ == "traceback")
    for _ in range(50):
        got, used, error = parse_records(blob)
    after = sum(1 for o in gc.get_objects() if type(o).__name__ == "traceback")
    assert len(got) == 6 and error is CONTROL_AHEAD and is_control(blob, used)
    assert after <= before
    bad = bytearray(pack_records(msgs[:1]))
    bad[0] ^= 0xFF
    _got, _used, error2 = parse_records(bytes(bad))
    assert error2 is not CONTROL_AHEAD and "magic" in str(error2)
