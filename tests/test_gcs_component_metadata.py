"""Component metadata served as PX4 serves it: COMPONENT_METADATA, then the general and parameter metadata files
over a read-only MAVLink FTP server, made from the parameter declarations.

Over the GCS link of the endpoint rig (tests/test_gcs_endpoint.py): the ground station asks for COMPONENT_METADATA
and downloads the files as a client would, both ways QGroundControl and the FTP spec read a file (BurstReadFile
then ResetSessions; ReadFile until the EOF NAK then TerminateSession). The client here packs and unpacks the FTP
payload itself, from the spec's layout (seq u16, session u8, opcode u8, size u8, req_opcode u8, burst_complete u8,
padding u8, offset u32, data[239]), not with the server's code. Then the NAKs: unknown path, past the end, bad
session, too many sessions, writes, unknown opcodes, an oversize ``size``, a cut frame; and the pure server and the
CRC on their own.
"""

from __future__ import annotations

import json
import re
import socket
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs import ftp
from autopilot.gcs.component_metadata import build_component_metadata, decimal_places
from autopilot.gcs.dialect import decode_component_metadata
from autopilot.params import ParamDef
from tests.test_gcs_endpoint import MAX_STEPS, Rig, make_rig

_HEADER = struct.Struct("<HBBBBBBI")
ACK, NAK = 128, 129
NONE, TERMINATE, RESET, LIST, OPEN_RO, READ, CREATE, WRITE, REMOVE = 0, 1, 2, 3, 4, 5, 6, 7, 8
CALC_CRC32, BURST = 14, 15
FAIL, INVALID_DATA_SIZE, INVALID_SESSION, NO_SESSIONS, EOF, UNKNOWN_COMMAND = 1, 3, 4, 5, 6, 7
FILE_PROTECTED, FILE_NOT_FOUND = 9, 10
GENERAL = "component_information/general.json"


def _crc32_px4(data: bytes) -> int:
    """PX4's generator (src/lib/component_information/generate_crc.py) as written there: the table from
    0x1db710640, crc = (crc >> 8) ^ table[(crc & 0xff) ^ byte], starting at 0, no final XOR."""
    table = []
    for i in range(256):
        k = i
        for _ in range(8):
            if k & 1:
                k ^= 0x1DB710640
            k >>= 1
        table.append(k)
    crc = 0
    for byte in data:
        crc = (crc >> 8) ^ table[(crc & 0xFF) ^ byte]
    return crc


def _qgc_ftp_path(uri: str) -> tuple[int, str]:
    """(component id, path) as QGroundControl's FTPManager::_parseURI makes them of an mftp:// URI: the scheme cut
    off keeping its last '/', then a '[;comp=N]' after an optional '/' taken out."""
    assert uri.lower().startswith("mftp://")
    path = uri[len("mftp://") - 1:]
    comp = 1
    match = re.match(r"^/??\[;comp=(\d+)\]", path)
    if match:
        comp = int(match.group(1))
        path = re.sub(r"\[;comp=\d+\]", "", path)
    return comp, path


@dataclass(frozen=True)
class Reply:
    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int
    burst_complete: int
    offset: int
    data: bytes

    @property
    def error(self) -> int | None:
        return self.data[0] if self.opcode == NAK else None


def _payload(seq: int, session: int, opcode: int, *, size: int | None = None, offset: int = 0,
             data: bytes = b"") -> list[int]:
    out = bytearray(251)
    _HEADER.pack_into(out, 0, seq, session, opcode, len(data) if size is None else size, 0, 0, 0, offset)
    out[12:12 + len(data)] = data
    return list(out)


def _reply(m) -> Reply:
    raw = bytes(bytearray(m.payload))
    seq, session, opcode, size, req_opcode, burst, _pad, offset = _HEADER.unpack_from(raw)
    return Reply(seq, session, opcode, size, req_opcode, burst, offset, raw[12:12 + size])


class FtpClient:
    """An FTP client, numbering as QGroundControl's FTPManager does (a request's seq is one past the last reply's),
    on the rig's ground station or, with ``conn``, on another pymavlink connection to the same endpoint (the rig
    still drives the endpoint's polls)."""

    def __init__(self, rig: Rig, target: tuple[int, int] = (1, 1), conn=None) -> None:
        self.rig, self.target, self.conn = rig, target, conn
        self.last_seq = 0

    def _received(self, mark: int, inbox: list) -> list[Reply]:
        if self.conn is None:
            return [_reply(m) for m in self.rig.collect("FILE_TRANSFER_PROTOCOL", mark)]
        while (m := self.conn.recv_match(type="FILE_TRANSFER_PROTOCOL", blocking=False)) is not None:
            inbox.append(_reply(m))
        return inbox

    def send(self, opcode: int, *, session: int = 0, size: int | None = None, offset: int = 0, data: bytes = b"",
             seq: int | None = None, expect: bool = True) -> list[Reply]:
        """One request; the replies it gets (stepping until there is one, or 20 polls when none is expected)."""
        seq = self.last_seq + 1 if seq is None else seq
        mark, inbox = self.rig.mark(), []
        mav = (self.rig.gcs if self.conn is None else self.conn).mav
        mav.file_transfer_protocol_send(0, *self.target, _payload(seq, session, opcode, size=size, offset=offset,
                                                                   data=data))
        for _ in range(MAX_STEPS if expect else 20):
            self.rig.step()
            replies = self._received(mark, inbox)
            if replies and expect:
                break
        if replies:
            self.last_seq = replies[-1].seq
        return replies

    def one(self, opcode: int, **kw) -> Reply:
        [r] = self.send(opcode, **kw)
        return r

    def open(self, path: str, session: int = 0) -> Reply:
        return self.one(OPEN_RO, session=session, data=path.encode())

    def download_as_the_spec_reads(self, path: str) -> bytes:
        """OpenFileRO, ReadFile of 239 bytes at each offset until the NAK EOF, TerminateSession: every reply
        checked (seq + 1, req_opcode, session, offset)."""
        opened = self.open(path)
        assert opened.opcode == ACK and opened.req_opcode == OPEN_RO and opened.size == 4, opened
        (length,) = struct.unpack("<I", opened.data)
        got = bytearray()
        while True:
            seq = self.last_seq + 1
            r = self.one(READ, session=opened.session, size=239, offset=len(got))
            assert (r.seq, r.req_opcode, r.session, r.offset) == (seq + 1, READ, opened.session, len(got))
            if r.opcode == NAK:
                assert r.error == EOF and r.size == 1
                break
            assert r.opcode == ACK and 0 < r.size <= 239
            got += r.data
        term = self.one(TERMINATE, session=opened.session)
        assert (term.opcode, term.req_opcode) == (ACK, TERMINATE)
        assert len(got) == length
        return bytes(got)

    def download_as_qgroundcontrol(self, uri: str) -> bytes:
        """QGroundControl's FTPManager::download: OpenFileRO, BurstReadFile until the NAK EOF (a new burst after
        each burst_complete, at the offset reached), ResetSessions; the data packets of a burst numbered on from
        the request, the EOF NAK next in that sequence (QGroundControl takes an EOF NAK out of sequence for lost
        data and a burst that just stops for a timeout)."""
        comp, path = _qgc_ftp_path(uri)
        assert comp == 1 and path.startswith("//")
        opened = self.open(path)
        assert opened.opcode == ACK, opened
        (length,) = struct.unpack("<I", opened.data)
        got = bytearray()
        done = False
        while not done:
            seq = self.last_seq + 1
            replies = self.send(BURST, session=opened.session, size=239, offset=len(got))
            assert [r.seq for r in replies] == list(range(seq + 1, seq + 1 + len(replies)))
            for i, r in enumerate(replies):
                assert r.req_opcode == BURST and r.session == opened.session
                if r.opcode == NAK:
                    assert r.error == EOF and i == len(replies) - 1 and r.offset == len(got)
                    done = True
                    break
                assert r.opcode == ACK and r.offset == len(got)
                got += r.data
                if r.burst_complete:
                    assert i == len(replies) - 1
            # QGroundControl asks for the next burst only after burst_complete; anything else it waits for
            assert done or replies[-1].burst_complete, "a burst that ends with neither burst_complete nor EOF"
        reset = self.one(RESET)
        assert (reset.opcode, reset.req_opcode) == (ACK, RESET)
        assert len(got) == length
        return bytes(got)


@pytest.fixture
def rig() -> Iterator[Rig]:
    with make_rig() as r:
        yield r


def _component_metadata(rig: Rig):
    mark = rig.mark()
    rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 397)
    ack = rig.ack_for(mavlink.MAV_CMD_REQUEST_MESSAGE, mark)
    frame = rig.expect("UNKNOWN_397", since=mark)
    return ack, frame, decode_component_metadata(frame.get_msgbuf())


# ---------------------------------------------------------------- COMPONENT_METADATA and the files over FTP
def test_component_metadata_is_accepted_then_sent_with_the_vehicle_time_the_general_files_crc_and_its_uri(rig):
    rig.vehicle.tel = replace(rig.vehicle.tel, time_usec=12_345_678)
    ack, frame, cm = _component_metadata(rig)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    position = {id(m): i for i, m in enumerate(rig.inbox)}
    assert position[id(ack)] < position[id(frame)]  # the ACK first
    assert cm is not None and (cm.get_srcSystem(), cm.get_srcComponent()) == (1, 1)
    assert cm.time_boot_ms == 12_345  # the telemetry's time, as SYSTEM_TIME's time_boot_ms
    assert cm.uri == "mftp://[;comp=1]/component_information/general.json"
    meta = rig.ep.component_metadata
    assert cm.file_crc == meta.general_crc == _crc32_px4(meta.files[GENERAL])
    assert rig.texts(0) == []


def test_the_general_file_read_as_the_spec_reads_a_file_has_the_message_crc_and_leads_to_the_parameter_file(rig):
    _, _, cm = _component_metadata(rig)
    client = FtpClient(rig)
    general = client.download_as_the_spec_reads(_qgc_ftp_path(cm.uri)[1].lstrip("/"))
    assert _crc32_px4(general) == cm.file_crc
    doc = json.loads(general)
    # what QGroundControl's CompInfoGeneral::setJson requires: version 1 and a metadataTypes array
    assert doc["version"] == 1 and doc["firmwareVersion"] == "0.1.0"
    [entry] = doc["metadataTypes"]
    assert entry["type"] == 1  # COMP_METADATA_TYPE_PARAMETER
    assert set(entry) == {"type", "uri", "fileCrc"} and entry["uri"].startswith("mftp://")
    parameters = client.download_as_the_spec_reads("/" + _qgc_ftp_path(entry["uri"])[1].lstrip("/"))
    assert _crc32_px4(parameters) == entry["fileCrc"] != zlib.crc32(parameters)
    assert rig.ep.stats.ftp.naks == 2 and rig.ep.stats.ftp.bad_requests == 0  # the two EOFs
    assert rig.ep.stats.handler_errors == 0 and rig.texts(0) == []


def test_the_parameter_file_lists_every_parameter_of_the_store_with_unit_range_default_and_description(rig):
    client = FtpClient(rig)
    general = json.loads(client.download_as_qgroundcontrol(_component_metadata(rig)[2].uri))
    doc = json.loads(client.download_as_qgroundcontrol(general["metadataTypes"][0]["uri"]))
    assert doc["version"] == 1  # QGroundControl's CompInfoParam::setJson takes version 1 only
    entries = {e["name"]: e for e in doc["parameters"]}
    defs = rig.ep.params.definitions()
    assert [e["name"] for e in doc["parameters"]] == [d.name for d in defs] and len(defs) == rig.ep.params.count
    for d in defs:
        e = entries[d.name]
        assert e["type"] == "Float"  # every PARAM_VALUE is REAL32, int parameters included
        assert e["shortDesc"] == d.description and e["group"] == d.group and e["category"] == "Standard"
        assert (e["min"], e["max"], e["default"]) == (d.min, d.max, d.default)
        assert e.get("units", "") == ("" if d.unit in ("bool", "enum") else d.unit)
        if d.is_int:
            assert (e["decimalPlaces"], e["increment"]) == (0, 1)
            assert all(isinstance(e[k], int) for k in ("min", "max", "default"))
        else:
            assert 3 <= e["decimalPlaces"] <= 7 and "increment" not in e
        if d.unit == "bool":
            assert e["values"] == [{"value": 0, "description": "Disabled"}, {"value": 1, "description": "Enabled"}]
        # the keys QGroundControl's FactMetaData::createFromJsonObject reads (name and type required)
        assert set(e) <= {"name", "type", "shortDesc", "longDesc", "units", "default", "min", "max", "decimalPlaces",
                          "increment", "group", "category", "values", "rebootRequired", "volatile", "bitmask"}
    assert entries["HOME_LAT_DEG"]["decimalPlaces"] == 6 and entries["MPC_R"]["decimalPlaces"] == 6
    assert entries["RC_ANG_MAX"]["units"] == "rad"  # QGroundControl shows it in degrees ("rad" is a known unit)
    assert rig.ep.stats.ftp.sessions_opened == 2 and rig.ep.stats.handler_errors == 0


def test_the_metadata_is_made_from_the_declarations_at_start_up(rig):
    defs = rig.ep.params.definitions()
    meta = build_component_metadata(defs, 1, (0, 1, 0))
    assert meta.files == rig.ep.component_metadata.files and meta.general_crc == rig.ep.component_metadata.general_crc
    changed = [ParamDef(d.name, d.kind, d.default, d.min, d.max, d.unit, d.description + " (changed)", d.group)
               if d.name == "MPC_N" else d for d in defs]
    other = build_component_metadata(changed, 1, (0, 1, 0))
    assert other.parameters_crc != meta.parameters_crc and other.general_crc != meta.general_crc  # caches renew


def test_decimal_places_show_the_declared_values():
    def d(default, lo, hi, kind="float"):
        return ParamDef("X", kind, default, lo, hi, "", "x", "G")

    assert decimal_places(d(0.5, 0.0, 1.0)) == 3 and decimal_places(d(47.397742, -90.0, 90.0)) == 6
    assert decimal_places(d(1e-9, 0.0, 1.0)) == 7 and decimal_places(d(3, 0, 5, "int")) == 0


# ---------------------------------------------------------------- NAKs and bounds
def test_an_unknown_path_is_nak_file_not_found_and_opens_no_session(rig):
    client = FtpClient(rig)
    for path in ("/nope.json", "@PARAM/param.pck", "/component_information", "/component_information/../x", "\xff"):
        r = client.open(path)
        assert (r.opcode, r.error, r.req_opcode, r.size) == (NAK, FILE_NOT_FOUND, OPEN_RO, 1), path
    assert client.one(CALC_CRC32, data=b"/nope").error == FILE_NOT_FOUND
    assert client.one(LIST, data=b"/nope").error == FILE_NOT_FOUND
    assert rig.ep.stats.ftp.sessions_opened == 0


def test_a_read_past_the_end_is_nak_eof_for_read_and_burst(rig):
    client = FtpClient(rig)
    opened = client.open("/" + GENERAL)
    (length,) = struct.unpack("<I", opened.data)
    for offset in (length, length + 1, 2**32 - 1):
        for opcode in (READ, BURST):
            r = client.one(opcode, session=opened.session, size=239, offset=offset)
            assert (r.opcode, r.error, r.req_opcode, r.offset) == (NAK, EOF, opcode, offset)
    last = client.one(READ, session=opened.session, size=239, offset=length - 1)
    assert last.opcode == ACK and last.size == 1  # a short read at the end: size says how much
    head = client.one(READ, session=opened.session, size=10, offset=0)
    assert head.data == rig.ep.component_metadata.files[GENERAL][:10]


def test_a_session_never_opened_or_already_closed_is_nak_invalid_session(rig):
    client = FtpClient(rig)
    for opcode in (READ, BURST, TERMINATE):
        assert client.one(opcode, session=7, size=239).error == INVALID_SESSION
    opened = client.open("/" + GENERAL)
    assert client.one(TERMINATE, session=opened.session).opcode == ACK
    assert client.one(READ, session=opened.session, size=239).error == INVALID_SESSION
    # another ground station cannot read or close this one's session
    mine = client.open("/" + GENERAL)
    port = rig.ep.local_address("gcs")[1]
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=254, source_component=190,
                                      dialect="ardupilotmega")
    try:
        other = FtpClient(rig, conn=conn)
        assert other.one(READ, session=mine.session, size=239).error == INVALID_SESSION
        assert other.one(TERMINATE, session=mine.session).error == INVALID_SESSION
    finally:
        conn.close()
    assert client.one(READ, session=mine.session, size=239).opcode == ACK


def test_too_many_sessions_is_nak_no_sessions_available_until_reset_sessions(rig):
    client = FtpClient(rig)
    sessions = [client.open("/" + GENERAL, session=0) for _ in range(4)]
    assert all(r.opcode == ACK for r in sessions) and len({r.session for r in sessions}) == 4
    r = client.open("/" + GENERAL)
    assert (r.opcode, r.error) == (NAK, NO_SESSIONS)
    assert client.one(RESET).opcode == ACK
    assert client.open("/" + GENERAL).opcode == ACK


def test_writes_are_nak_file_protected_and_unknown_opcodes_unknown_command(rig):
    client = FtpClient(rig)
    for opcode in (CREATE, WRITE, REMOVE, 9, 10, 11, 12, 13):
        assert client.one(opcode, data=b"/" + GENERAL.encode()).error == FILE_PROTECTED, opcode
    for opcode in (16, 99, ACK, NAK, 255):
        r = client.one(opcode)
        assert (r.opcode, r.error, r.req_opcode) == (NAK, UNKNOWN_COMMAND, opcode)
    assert client.one(NONE).opcode == ACK
    assert rig.ep.component_metadata.files[GENERAL] == build_component_metadata(
        rig.ep.params.definitions(), 1, (0, 1, 0)).files[GENERAL]


def test_a_size_past_the_payload_is_counted_and_nak_invalid_data_size(rig):
    client = FtpClient(rig)
    for size in (240, 255):
        r = client.one(OPEN_RO, size=size, data=b"/" + GENERAL.encode())
        assert (r.opcode, r.error) == (NAK, INVALID_DATA_SIZE)
    assert rig.ep.stats.ftp.bad_requests == 2 and rig.ep.stats.handler_errors == 0


def test_a_frame_cut_short_is_counted_and_dropped_and_ftp_goes_on(rig):
    """A FILE_TRANSFER_PROTOCOL frame cut in transit fails the parser's checks: counted, never answered."""
    frames: list[bytes] = []

    class Sink:
        def write(self, buf: bytes) -> None:
            frames.append(bytes(buf))

    enc = mavlink.MAVLink(Sink(), srcSystem=255, srcComponent=190)
    enc.send(mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, _payload(1, 0, OPEN_RO,
                                                                              data=b"/" + GENERAL.encode())))
    before = rig.ep.stats
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(frames[0][:20], rig.ep.local_address("gcs"))
        mark = rig.mark()
        rig.step(20)
    after = rig.ep.stats
    assert rig.collect("FILE_TRANSFER_PROTOCOL", mark) == []
    assert (after.rx_truncated + after.rx_bad_data) > (before.rx_truncated + before.rx_bad_data)
    assert after.ftp.requests == before.ftp.requests and after.handler_errors == 0
    assert FtpClient(rig).open("/" + GENERAL).opcode == ACK


def test_a_retransmitted_request_gets_the_same_replies_and_opens_no_second_session(rig):
    client = FtpClient(rig)
    first = client.send(OPEN_RO, seq=41, data=b"/" + GENERAL.encode())
    again = client.send(OPEN_RO, seq=41, data=b"/" + GENERAL.encode())
    assert first == again and first[0].seq == 42
    burst = client.send(BURST, seq=43, session=first[0].session, size=239)
    assert client.send(BURST, seq=43, session=first[0].session, size=239) == burst
    stats = rig.ep.stats.ftp
    assert (stats.sessions_opened, stats.retransmissions) == (1, 2)


def test_list_directory_gives_the_files_with_their_sizes_then_eof(rig):
    client = FtpClient(rig)
    files = rig.ep.component_metadata.files
    root = client.one(LIST, data=b"/")
    assert root.opcode == ACK and root.data == b"Dcomponent_information\0"
    listing = client.one(LIST, data=b"/component_information")
    assert listing.data.split(b"\0")[:-1] == [f"F{name.split('/')[1]}\t{len(files[name])}".encode()
                                              for name in sorted(files)]
    assert client.one(LIST, data=b"/component_information", offset=2).error == EOF
    assert client.one(LIST, data=b"/component_information", offset=1).data.startswith(b"Fparameters.json\t")
    crc = client.one(CALC_CRC32, data=b"/" + GENERAL.encode())
    assert struct.unpack("<I", crc.data) == (rig.ep.component_metadata.general_crc,)


def test_ftp_for_another_component_or_system_is_not_answered(rig):
    for target in ((1, 190), (2, 1)):
        client = FtpClient(rig, target=target)
        assert client.send(OPEN_RO, data=b"/" + GENERAL.encode(), expect=False) == []
    assert rig.ep.stats.not_for_us == 2 and rig.ep.stats.ftp.requests == 0


# ---------------------------------------------------------------- the server and the CRC on their own
def test_the_crc_is_mavlinks_crc32_as_px4_and_qgroundcontrol_compute_it_not_zlibs():
    assert ftp.mavlink_crc32(b"123456789") == _crc32_px4(b"123456789") == 0x2DFD2D88
    assert zlib.crc32(b"123456789") == 0xCBF43926  # the ISO 3309 one, for contrast
    rng = np.random.default_rng(14)
    for n in (0, 1, 239, 5000):
        data = rng.integers(0, 256, n).astype(np.uint8).tobytes()
        assert ftp.mavlink_crc32(data) == _crc32_px4(data)
        assert ftp.mavlink_crc32(data[n // 2:], ftp.mavlink_crc32(data[:n // 2])) == _crc32_px4(data)


def test_the_server_counts_and_drops_a_payload_shorter_than_the_header():
    server = ftp.FtpServer({"a/b": b"x"})
    assert server.handle("c", b"\x01\x00\x00\x04") == [] and server.handle("c", bytes(300)) == []
    assert (server.stats.requests, server.stats.bad_requests) == (2, 2)


def test_the_server_never_raises_on_random_payloads_and_stays_bounded():
    server = ftp.FtpServer({"d/f": bytes(range(256)) * 20}, max_sessions_per_client=3, max_clients=4, burst_packets=5)
    rng = np.random.default_rng(2024)
    opcodes = [0, 1, 2, 3, 4, 5, 14, 15, 6, 200]
    for i in range(3000):
        payload = bytearray(rng.integers(0, 256, int(rng.integers(0, 260))).astype(np.uint8).tobytes())
        if len(payload) >= 12 and i % 2:
            payload[3] = opcodes[i % len(opcodes)]
            payload[4] = int(rng.integers(0, 12))
            payload[12:16] = b"d/f\0"
        replies = server.handle(int(rng.integers(0, 8)), bytes(payload))
        assert len(replies) <= 6 and all(len(r) == 251 for r in replies)
    assert server.session_count() <= 3 * 4


def test_the_server_sessions_are_per_client_and_a_forgotten_client_loses_its_own():
    server = ftp.FtpServer({"a": b"x" * 10}, max_clients=2)
    open_a = ftp.pack_payload(1, 0, ftp.Op.OPEN_FILE_RO, 0, 0, b"a")
    for client in ("gcs1", "gcs2"):
        [r] = server.handle(client, open_a)
        assert r[3] == ftp.Op.ACK and r[2] == 0  # both get the session id 0 they asked for
    assert server.session_count() == 2
    server.handle("gcs3", open_a)  # a third client: the one heard from least recently is forgotten
    assert (server.session_count("gcs1"), server.session_count("gcs2"), server.session_count()) == (0, 1, 2)
