"""MAVLink 2 signing of the ground-station links (issue 13, item 2) and the remote-bind policy (item 3).

In process against ``GcsEndpoint`` over real UDP on 127.0.0.1 (fast, deterministic: seeded attacks, sim time
driven by the test); one two-process run of the real stack for MAVProxy's ``signing`` module. The key file
rules, the CLI's one-line errors, 1,000 unsigned / wrongly signed / replayed commands (none accepted), every
gcs_tools command with the key (all accepted), SETUP_SIGNING, and the key never showing in what is sent or
logged.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs import GcsConfig, GcsEndpoint, LinkConfig
from autopilot.gcs import cli as gcs_cli
from autopilot.gcs import signing as ap_signing
from autopilot.gcs.dialect import decode_component_metadata, decode_protocol_version
from autopilot.gcs.signing import SetupAction, SigningKey, SigningKeyError, load_key_file, setup_signing_action
from autopilot.tunables import default_store
from gcs_tools import signing as tool_signing
from tests.procs import free_ports, stack, wait
from tests.test_gcs_endpoint import FakeVehicle

PASSPHRASE = "correct-horse-battery-staple"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()
MAX_STEPS = 400


def _key_file(tmp_path: Path, data: bytes, mode: int = 0o600, name: str = "key") -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    p.chmod(mode)
    return p


# ------------------------------------------------------------------------------------------ the key file
def test_a_passphrase_file_gives_mavproxys_key_and_32_raw_bytes_are_the_key(tmp_path):
    from MAVProxy.modules.mavproxy_signing import SigningModule

    mavproxy_key = SigningModule.passphrase_to_key(None, PASSPHRASE)  # MAVProxy 1.8.75's own function
    assert load_key_file(_key_file(tmp_path, (PASSPHRASE + "\n").encode())).secret == mavproxy_key == KEY
    assert tool_signing.load_key_file(_key_file(tmp_path, PASSPHRASE.encode(), name="k2")) == KEY
    raw = bytes(range(1, 33))
    assert load_key_file(_key_file(tmp_path, raw, 0o400, "raw")).secret == raw
    assert tool_signing.load_key_file(tmp_path / "raw") == raw
    k = SigningKey(raw)
    assert raw.hex() not in repr(k) and raw.hex() not in str(k) and "fingerprint" in repr(k)


@pytest.mark.parametrize("data, mode, match", [
    (None, 0o600, "no such file"),
    (b"x" * 32, 0o644, "lets others read it"),
    (b"x" * 32, 0o640, "lets others read it"),
    (b"", 0o600, "0 bytes"),
    (b"a" * 2000, 0o600, "2000 bytes"),
    (b"two\nlines\n", 0o600, "one passphrase line"),
    (b"has space\n", 0o600, "without spaces"),
    (bytes(32), 0o600, "all-zero"),
])
def test_bad_key_files_are_refused_with_one_line_that_never_holds_the_key(tmp_path, data, mode, match):
    path = tmp_path / "key" if data is None else _key_file(tmp_path, data, mode)
    for loader, error in ((load_key_file, SigningKeyError), (tool_signing.load_key_file, tool_signing.KeyFileError)):
        with pytest.raises(error, match=match) as exc:
            loader(path)
        msg = str(exc.value)
        assert "\n" not in msg and (data is None or len(data) < 8 or data.decode("latin-1") not in msg)


def test_a_directory_is_not_a_key_file(tmp_path):
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_key_file(d)


def _gcs_args(*argv: str):
    from autopilot.__main__ import build_parser

    return build_parser().parse_args(list(argv))


def test_the_cli_binds_off_loopback_only_with_signing_or_the_loud_opt_out(tmp_path, capsys, caplog):
    kf = str(_key_file(tmp_path, (PASSPHRASE + "\n").encode()))
    with pytest.raises(gcs_cli.GcsOptionError, match="needs signing"):
        gcs_cli.config_from_args(_gcs_args("--gcs-host", "0.0.0.0"))
    cfg = gcs_cli.config_from_args(_gcs_args("--gcs-host", "0.0.0.0", "--signing-key-file", kf))
    assert cfg.signing_key is not None and cfg.remote_bound and cfg.allow_non_loopback
    assert {lk.bind_host for lk in cfg.links} == {"0.0.0.0"}
    with caplog.at_level(logging.WARNING, logger="autopilot.gcs"):
        cfg = gcs_cli.config_from_args(_gcs_args("--gcs-host", "0.0.0.0", "--insecure-unsigned-remote"))
    assert cfg.signing_key is None and cfg.remote_bound
    assert "WITHOUT signing" in capsys.readouterr().err and "INSECURE" in caplog.text
    default = gcs_cli.config_from_args(_gcs_args())
    assert default.signing_key is None and not default.remote_bound and not default.allow_non_loopback
    for argv, match in ((("--gcs-host", "224.0.0.1", "--signing-key-file", kf), "multicast"),
                        (("--gcs-remote-host", "10.1.2.3"), "needs --gcs-host"),
                        (("--signing-key-file", str(tmp_path / "missing")), "no such file")):
        with pytest.raises(gcs_cli.GcsOptionError, match=match):
            gcs_cli.config_from_args(_gcs_args(*argv))


def test_a_bad_key_file_ends_both_clis_with_exit_2_and_one_line(tmp_path):
    kf = _key_file(tmp_path, b"k" * 32, 0o644)
    with stack() as st:
        ap = st.start("autopilot", "--signing-key-file", str(kf), "--reconnect-timeout", "1", log=tmp_path / "ap.txt")
        tool = st.start("gcs_tools", "params", "list", "--signing-key-file", str(kf), "--timeout", "1",
                        log=tmp_path / "tool.txt")
        codes = (wait(ap, 120), wait(tool, 60))
    for code, name in zip(codes, ("ap.txt", "tool.txt"), strict=True):
        out = (tmp_path / name).read_text()
        lines = out.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "lets others read it" in lines[0], out
        assert "kkkk" not in out


# ------------------------------------------------------------------------------------------ in process
class _Sink:
    def __init__(self) -> None:
        self.buf = b""

    def write(self, b: bytes) -> None:
        self.buf = bytes(b)


@dataclass
class Station:
    """A ground station on a raw UDP socket: its own encoder (signed with ``key`` or not) and what it received."""

    sock: socket.socket
    dest: tuple[str, int]
    key: bytes | None
    sysid: int = 255
    mav: mavlink.MAVLink = field(init=False)
    parser: mavlink.MAVLink = field(init=False)
    inbox: list = field(default_factory=list)
    raw_in: list = field(default_factory=list)
    sent: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.mav = mavlink.MAVLink(_Sink(), srcSystem=self.sysid, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        if self.key is not None:
            tool_signing.enable(self.mav, self.key, time.time())
            # the vehicle must sign everything: nothing is accepted unsigned here
            self.parser.signing.secret_key = self.key

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def pack(self, msg) -> bytes:
        self.mav.send(msg)
        return self.mav.file.buf

    def send(self, msg) -> bytes:
        data = self.pack(msg)
        self.sock.sendto(data, self.dest)
        self.sent.append(data)
        return data

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def drain(self) -> None:
        for _ in range(100_000):
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            self.raw_in.append(data)
            for m in self.parser.parse_buffer(data) or []:
                self.inbox.append(m)
            self.parser.buf, self.parser.buf_index = bytearray(), 0
            self.parser.expected_length = mavlink.HEADER_LEN_V1 + 2

    def of(self, mtype: str, since: int = 0, pred=lambda m: True) -> list:
        return [m for m in self.inbox[since:] if m.get_type() == mtype and pred(m)]


@dataclass
class SRig:
    ep: GcsEndpoint
    vehicle: FakeVehicle
    stations: list[Station]
    t: float = 0.0

    def step(self, n: int = 1, dt: float = 0.001) -> None:
        for _ in range(n):
            self.t += dt
            self.ep.poll(self.t)
            for s in self.stations:
                s.drain()

    def until(self, pred, steps: int = MAX_STEPS) -> None:
        for _ in range(steps):
            if pred():
                return
            self.step()
        raise AssertionError("condition not reached")

    def station(self, key: bytes | None, sysid: int = 255) -> Station:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        s = Station(sock, self.ep.local_address("gcs"), key, sysid)
        self.stations.append(s)
        return s


@contextlib.contextmanager
def signed_rig(key: bytes | None = KEY, **overrides) -> Iterator[tuple[SRig, Station]]:
    """Endpoint (signing with ``key``) + a ground station on its default remote, signing with the same key."""
    with contextlib.ExitStack() as es:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        es.callback(sock.close)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        cfg = GcsConfig(links=(LinkConfig("gcs", "127.0.0.1", 0, "127.0.0.1", sock.getsockname()[1]),),
                        signing_key=None if key is None else SigningKey(key), **overrides)
        vehicle = FakeVehicle()
        ep = GcsEndpoint(vehicle, default_store(), cfg)
        es.callback(ep.close)
        gcs = Station(sock, ep.local_address("gcs"), key)
        rig = SRig(ep, vehicle, [gcs])
        es.callback(lambda: [s.sock.close() for s in rig.stations[1:]])
        rig.until(lambda: gcs.of("HEARTBEAT"))
        yield rig, gcs


def _arm(st: Station, arm: float = 1.0, target=(1, 1)):
    return mavlink.MAVLink_command_long_message(target[0], target[1], mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                arm, 0, 0, 0, 0, 0, 0)


def test_everything_the_vehicle_sends_is_signed_with_the_key():
    with signed_rig() as (rig, gcs):
        rig.step(300)
        assert len(gcs.raw_in) > 50
        assert all(d[0] == mavlink.PROTOCOL_MARKER_V2 and d[2] & mavlink.MAVLINK_IFLAG_SIGNED for d in gcs.raw_in)
        assert gcs.parser.signing.badsig_count == 0 and gcs.parser.signing.goodsig_count >= len(gcs.raw_in)
        assert not gcs.of("BAD_DATA") and {"HEARTBEAT", "ATTITUDE"} <= {m.get_type() for m in gcs.inbox}


def _signing_timestamp(frame: bytes) -> int:
    """The 48-bit timestamp of a signed MAVLink 2 frame (10 us units since 2015)."""
    return int.from_bytes(frame[-12:-6], "little")


def test_protocol_version_from_the_generated_dialect_carries_a_valid_signature_both_ways():
    """PROTOCOL_VERSION (300) is no ardupilotmega message: the station's parser hands it on as UNKNOWN_300
    without looking at its signature, so the dialect's parser checks it: valid with the key, not with another,
    signed after the ACK by the same encoder (its timestamp is later)."""
    with signed_rig() as (rig, gcs):
        for command, param1 in ((mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1), (mavlink.MAV_CMD_REQUEST_MESSAGE, 300)):
            since = len(gcs.inbox)
            gcs.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, param1, 0, 0, 0, 0, 0, 0))
            rig.until(lambda since=since: gcs.of("UNKNOWN_300", since))
            [ack] = gcs.of("COMMAND_ACK", since, lambda m, c=command: m.command == c)
            [frame] = gcs.of("UNKNOWN_300", since)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.get_signed()
            raw = bytes(frame.get_msgbuf())
            assert raw[0] == mavlink.PROTOCOL_MARKER_V2 and raw[2] & mavlink.MAVLINK_IFLAG_SIGNED
            assert _signing_timestamp(raw) > _signing_timestamp(bytes(ack.get_msgbuf()))
            pv = decode_protocol_version(raw, secret_key=KEY)
            assert pv is not None and (pv.version, pv.max_version) == (200, 200)
            assert decode_protocol_version(raw, secret_key=hashlib.sha256(b"another key").digest()) is None
        assert rig.ep.stats.handler_errors == 0 and gcs.parser.signing.badsig_count == 0


def test_component_metadata_and_its_ftp_download_are_signed_and_unsigned_ftp_gets_no_answer():
    """COMPONENT_METADATA (397, generated dialect) is signed after its ACK; FTP requests signed with the key get
    signed answers; an unsigned FTP request is refused by the parser (rx_bad_signature), never reaches the FTP
    server and gets nothing back."""
    from autopilot.gcs import ftp

    with signed_rig() as (rig, gcs):
        since = len(gcs.inbox)
        gcs.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 397, 0, 0, 0, 0, 0, 0))
        rig.until(lambda: gcs.of("UNKNOWN_397", since))
        [frame] = gcs.of("UNKNOWN_397", since)
        cm = decode_component_metadata(bytes(frame.get_msgbuf()), secret_key=KEY)
        assert cm is not None and cm.file_crc == rig.ep.component_metadata.general_crc
        assert decode_component_metadata(bytes(frame.get_msgbuf()), secret_key=hashlib.sha256(b"x").digest()) is None
        open_ro = ftp.pack_payload(1, 0, ftp.Op.OPEN_FILE_RO, 0, 0, b"/component_information/general.json")
        since = len(gcs.inbox)
        gcs.send(mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, open_ro))
        rig.until(lambda: gcs.of("FILE_TRANSFER_PROTOCOL", since))
        [reply] = gcs.of("FILE_TRANSFER_PROTOCOL", since)
        assert reply.get_signed() and bytes(reply.payload)[3] == ftp.Op.ACK
        other = rig.station(None)
        other.send(mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, open_ro))
        rig.step(50)
        assert other.inbox == [] and rig.ep.stats.rx_bad_signature == 1 and rig.ep.stats.ftp.requests == 1
        assert rig.ep.stats.handler_errors == 0 and gcs.parser.signing.badsig_count == 0


def _attack_packets(rng: np.random.Generator, legit: list[bytes], n: int = 1000) -> list[tuple[str, bytes]]:
    """n hostile packets: unsigned commands and parameter sets, the same signed with a wrong key, with a
    random signature, and replays of packets the real ground station sent (all seeded)."""
    unsigned = mavlink.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
    wrong = mavlink.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
    tool_signing.enable(wrong, bytes(rng.integers(0, 256, 32, dtype=np.uint8)), time.time() + 3600)
    right_ts = mavlink.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
    tool_signing.enable(right_ts, KEY, time.time() + 7200)  # packed, then its signature replaced

    def hostile_msg(i: int):
        k = i % 6
        if k == 0:
            return _arm(None, float(i % 2))
        if k == 1:
            return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                                        0, 0, 0, 0, 0)
        if k == 2:
            return mavlink.MAVLink_param_set_message(1, 1, b"SYS_FAILURE_EN", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        if k == 3:
            return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_INJECT_FAILURE, 0, 101, 1, 1, 0, 0,
                                                        0, 0)
        if k == 4:
            return mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16)
        return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 20)

    out: list[tuple[str, bytes]] = []
    for i in range(n):
        kind = ("unsigned", "wrong key", "bad signature", "replay")[i % 4]
        if kind == "unsigned":
            unsigned.send(hostile_msg(i))
            out.append((kind, unsigned.file.buf))
        elif kind == "wrong key":
            wrong.send(hostile_msg(i))
            out.append((kind, wrong.file.buf))
        elif kind == "bad signature":
            right_ts.send(hostile_msg(i))
            buf = bytearray(right_ts.file.buf)
            buf[-6:] = bytes(rng.integers(0, 256, 6, dtype=np.uint8))
            out.append((kind, bytes(buf)))
        else:
            out.append((kind, legit[int(rng.integers(0, len(legit)))]))
    return out


def test_none_of_1000_unsigned_wrongly_signed_or_replayed_commands_is_accepted():
    rng = np.random.default_rng(13)
    with signed_rig() as (rig, gcs):
        attacker = rig.station(None)
        store = rig.ep.params
        # The real ground station flies: arm, disarm, a parameter set (these are what is replayed later).
        since = len(gcs.inbox)
        gcs.send(_arm(gcs, 1.0))
        rig.until(lambda: gcs.of("COMMAND_ACK", since))
        gcs.send(_arm(gcs, 0.0))
        rig.until(lambda: len(gcs.of("COMMAND_ACK", since)) == 2)
        gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.0, mavlink.MAV_PARAM_TYPE_REAL32))
        rig.until(lambda: gcs.of("PARAM_VALUE", since, lambda m: m.param_id == "MIS_TAKEOFF_ALT"))
        assert [a.result for a in gcs.of("COMMAND_ACK", since)] == [mavlink.MAV_RESULT_ACCEPTED] * 2
        assert rig.vehicle.calls == [("arm", True, False), ("arm", False, False)] and store.get("MIS_TAKEOFF_ALT") == 7
        calls, values = list(rig.vehicle.calls), store.as_dict()
        # One forged packet with the largest timestamp first: it must not lock the real ground station out.
        forger = mavlink.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
        tool_signing.enable(forger, b"\x01" * 32, 0)
        forger.signing.timestamp = 2**48 - 2
        forger.send(_arm(None, 1.0))
        attacker.send_raw(forger.file.buf)
        attacks = _attack_packets(rng, list(gcs.sent), 1000)
        a_since = len(attacker.inbox)
        for i in range(0, len(attacks), 16):
            for _, data in attacks[i:i + 16]:
                attacker.send_raw(data)
            rig.step(2)
        rig.step(50)
        st = rig.ep.stats
        assert rig.vehicle.calls == calls and store.as_dict() == values  # 0 of 1,000 accepted
        assert st.rx_bad_signature == 1001 and st.param_sets_accepted == 1 and st.commands_received == 2
        assert attacker.of("COMMAND_ACK", a_since) == [] and attacker.of("PARAM_VALUE", a_since) == []
        assert rig.ep.destinations("gcs") == (("127.0.0.1", gcs.port),)  # the attacker never became a peer
        # ... and the real ground station still flies.
        since = len(gcs.inbox)
        gcs.send(_arm(gcs, 1.0))
        rig.until(lambda: gcs.of("COMMAND_ACK", since))
        assert gcs.of("COMMAND_ACK", since)[0].result == mavlink.MAV_RESULT_ACCEPTED
        assert rig.vehicle.calls[-1] == ("arm", True, False)
        print(f"\nsigning: 1000 hostile packets, {sum(k == 'unsigned' for k, _ in attacks)} unsigned, "
              f"{sum(k == 'wrong key' for k, _ in attacks)} wrong key, "
              f"{sum(k == 'bad signature' for k, _ in attacks)} bad signature, "
              f"{sum(k == 'replay' for k, _ in attacks)} replays: 0 accepted, {st.rx_bad_signature} refused")


def test_bound_to_every_interface_with_signing_only_signed_commands_fly():
    """--gcs-host 0.0.0.0 as the CLI builds it (signing on); the test still talks over 127.0.0.1 only."""
    with contextlib.ExitStack() as es:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        es.callback(sock.close)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        cfg = GcsConfig(links=(LinkConfig("gcs", "0.0.0.0", 0, "127.0.0.1", sock.getsockname()[1]),),
                        allow_non_loopback=True, signing_key=SigningKey(KEY))
        assert cfg.remote_bound
        vehicle = FakeVehicle()
        ep = GcsEndpoint(vehicle, default_store(), cfg)
        es.callback(ep.close)
        port = ep.local_address("gcs")[1]
        gcs = Station(sock, ("127.0.0.1", port), KEY)
        rig = SRig(ep, vehicle, [gcs])
        intruder = rig.station(None)
        intruder.dest = ("127.0.0.1", port)
        es.callback(intruder.sock.close)
        intruder.send(_arm(intruder))
        rig.step(50)
        assert rig.vehicle.calls == [] and intruder.inbox == []
        gcs.send(_arm(gcs))
        rig.until(lambda: gcs.of("COMMAND_ACK"))
        assert gcs.of("COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
        # signing cannot be switched off over the air while bound off loopback
        gcs.send(_arm(gcs, 0.0))
        rig.until(lambda: len(gcs.of("COMMAND_ACK")) == 2)
        gcs.send(mavlink.MAVLink_setup_signing_message(1, 1, [0] * 32, 0))
        rig.until(lambda: any("stays on" in m.text for m in gcs.of("STATUSTEXT")))
        assert rig.ep.signing_on


def test_unsigned_heartbeats_are_heard_but_make_no_peer_and_unsigned_requests_get_no_answer():
    with signed_rig() as (rig, gcs):
        other = rig.station(None)
        other.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        other.send(mavlink.MAVLink_param_request_list_message(1, 1))
        rig.step(100)
        st = rig.ep.stats
        assert st.rx_unsigned_allowed == 1 and st.rx_bad_signature == 1
        assert other.inbox == [] and len(rig.ep.destinations("gcs")) == 1


def test_signing_off_accepts_unsigned_and_signed_alike_as_before():
    with signed_rig(key=None) as (rig, gcs):
        signed = rig.station(KEY)
        signed.parser.signing.secret_key = None  # the vehicle answers unsigned: take it
        since = len(gcs.inbox)
        gcs.send(_arm(gcs))
        rig.until(lambda: gcs.of("COMMAND_ACK", since))
        signed.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MPC_N", -1))
        rig.until(lambda: signed.of("PARAM_VALUE"))
        assert rig.ep.stats.rx_bad_signature == 0 and not rig.ep.signing_on


def test_setup_signing_rules():
    k1, k2 = SigningKey(KEY), SigningKey(b"\x07" * 32)
    zero = bytes(32)
    assert setup_signing_action(None, KEY, False, False, True)[0] is SetupAction.ENABLE
    assert setup_signing_action(k1, KEY, False, False, True)[0] is SetupAction.CONFIRM
    assert setup_signing_action(k1, k2.secret, False, False, True)[0] is SetupAction.CHANGE
    assert setup_signing_action(k1, zero, False, False, True)[0] is SetupAction.DISABLE
    assert setup_signing_action(k1, zero, False, True, True)[0] is SetupAction.REFUSE  # remote bound
    assert setup_signing_action(k1, k2.secret, True, False, True)[0] is SetupAction.REFUSE  # armed
    assert setup_signing_action(k1, k2.secret, False, False, False)[0] is SetupAction.REFUSE  # not the pilot
    for key in (KEY, k2.secret):
        assert all(key.hex() not in setup_signing_action(k1, key, a, r, c)[1] for a in (0, 1) for r in (0, 1)
                   for c in (0, 1))


def test_setup_signing_turns_signing_on_and_the_vehicle_then_refuses_unsigned(caplog):
    with caplog.at_level(logging.DEBUG), signed_rig(key=None) as (rig, gcs):
        other = rig.station(None)
        gcs.send(mavlink.MAVLink_setup_signing_message(1, 1, list(KEY), ap_signing.signing_timestamp(time.time())))
        rig.step(20)
        assert rig.ep.signing_on
        since = len(other.inbox)
        other.send(_arm(other))
        rig.step(50)
        assert rig.vehicle.calls == [] and other.of("COMMAND_ACK", since) == []
        tool_signing.enable(gcs.mav, KEY, time.time())
        gcs.parser.signing.secret_key = KEY
        since = len(gcs.inbox)
        gcs.send(_arm(gcs))
        rig.until(lambda: gcs.of("COMMAND_ACK", since))
        assert gcs.of("COMMAND_ACK", since)[0].result == mavlink.MAV_RESULT_ACCEPTED
        # armed now: a new key is refused, and said so (to the sender), without the key
        gcs.send(mavlink.MAVLink_setup_signing_message(1, 1, [7] * 32, 0))
        rig.until(lambda: any("while armed" in m.text for m in gcs.of("STATUSTEXT")))
        assert rig.ep.signing_on
        texts = " ".join(m.text for m in gcs.of("STATUSTEXT"))
        for secret in (KEY, bytes([7] * 32)):
            assert secret.hex() not in caplog.text and secret.hex() not in texts
            assert not any(secret in d for d in gcs.raw_in)


# ------------------------------------------------------------------------------------------ gcs_tools with the key
@contextlib.contextmanager
def climbing_rig(key: SigningKey | None, speed: float = 4.0):
    """tests/test_gcs_tools.py's endpoint rig (the ClimbingVehicle polled by a thread at ``speed`` x real time),
    with signing; yields (port, vehicle); ``vehicle.endpoint_address`` is the endpoint's own address."""
    from tests.test_gcs_tools import ClimbingVehicle

    (port,) = free_ports(1, socket.SOCK_DGRAM)
    vehicle = ClimbingVehicle()
    cfg = GcsConfig(links=(LinkConfig("gcs", "127.0.0.1", 0, "127.0.0.1", port),), signing_key=key)
    ep = GcsEndpoint(vehicle, default_store(), cfg)
    vehicle.endpoint_address = ep.local_address("gcs")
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


def test_every_gcs_tools_command_is_accepted_with_the_key_and_refused_without(tmp_path, capsys):
    from gcs_tools.__main__ import main as gcs_main

    kf = str(_key_file(tmp_path, (PASSPHRASE + "\n").encode()))
    with climbing_rig(SigningKey(KEY)) as (port, vehicle):
        p = str(port)
        key = ["--port", p, "--signing-key-file", kf]
        # without the key: the vehicle is heard (telemetry is not secret) but nothing it is asked is done
        assert gcs_main(["params", "set", "MIS_TAKEOFF_ALT", "5", "--port", p, "--timeout", "2"]) == 1
        assert gcs_main(["params", "get", "MIS_TAKEOFF_ALT", *key]) == 0
        assert capsys.readouterr().out.strip().endswith("MIS_TAKEOFF_ALT = 10")
        runs = {
            "params list": ["params", "list", "--json", *key],
            "params set": ["params", "set", "MIS_TAKEOFF_ALT", "5", *key],
            "params get": ["params", "get", "MIS_TAKEOFF_ALT", *key],
            "hover": ["hover", "--alt", "3", "--hold", "0.5", "--timeout", "30", *key],
            "inject": ["inject", "--enable", "--motor", "1", "--power", "0.5", *key],
            "inject --restore": ["inject", "--motor", "1", "--restore", *key],
            "watch": ["watch", "--once", *key],
            "record": ["record", "--out", str(tmp_path / "s.tlog"), "--duration", "1", *key],
            "land": ["land", "--timeout", "30", *key],
            "hover --take-over": ["hover", "--alt", "2", "--hold", "0.5", "--timeout", "30", "--take-over", *key],
        }
        codes = {name: gcs_main(argv) for name, argv in runs.items()}
        out = capsys.readouterr()
        assert codes == dict.fromkeys(runs, 0), out.err
        assert "MIS_TAKEOFF_ALT = 5" in out.out and ("takeoff", 3.0) in vehicle.calls and ("land",) in vehicle.calls
        print(f"\ngcs_tools with the key: {len(codes)} of {len(runs)} commands accepted")


def _vehicle_frame(msg, key: bytes | None, timestamp: int | None = None, srcSystem: int = 1) -> bytes:
    """``msg`` packed as the vehicle (system 1, component 1) by an ardupilotmega encoder: unsigned without ``key``,
    else signed with it, at ``timestamp`` (10 us since 2015) if given."""
    enc = mavlink.MAVLink(_Sink(), srcSystem=srcSystem, srcComponent=1)
    if key is not None:
        tool_signing.enable(enc, key, time.time())
        if timestamp is not None:
            enc.signing.timestamp = timestamp
    enc.send(msg)
    return enc.file.buf


def test_gcs_tools_with_the_key_drop_an_unsigned_or_forged_unknown_message_and_take_a_signed_one():
    """pymavlink's parser hands an unknown id (here PROTOCOL_VERSION 300, COMPONENT_METADATA 397, 9999) on as
    UNKNOWN_<id> before it looks at any signature. With a key, gcs_tools' link checks the signature itself: an
    unsigned or wrongly signed one is counted in bad_data and goes nowhere (no remote learned, no handler, not
    in messages, not counted as a message); one signed with the key is taken, a replay of it is not, and a
    forged one with the largest timestamp does not lock the vehicle's stream out."""
    from autopilot.gcs.command_protocol import protocol_version_message
    from autopilot.gcs.component_metadata import build_component_metadata, component_metadata_message
    from gcs_tools.link import MavLink

    other_key = hashlib.sha256(b"not the vehicle's key").digest()
    cm = component_metadata_message(build_component_metadata(default_store().definitions(), 1), 5)
    unknown_9999 = _vehicle_frame(protocol_version_message(), None)
    unknown_9999 = unknown_9999[:7] + (9999).to_bytes(3, "little") + unknown_9999[10:]  # an id nobody defines
    forged = [
        _vehicle_frame(protocol_version_message(), None),
        _vehicle_frame(cm, None),
        unknown_9999,
        _vehicle_frame(cm, other_key, timestamp=2**48 - 2),
        _vehicle_frame(protocol_version_message(), other_key),
    ]
    [port] = free_ports(1, socket.SOCK_DGRAM)
    with MavLink(port, heartbeat_hz=0, signing_key=KEY) as link, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as v:
        seen: list = []
        link.add_handler("*", seen.append)
        link.add_raw_handler(lambda wall, raw, m: seen.append(raw))
        for frame in forged:
            v.sendto(frame, ("127.0.0.1", port))
        link.run_for(0.3)
        st = link.stats
        assert (st.datagrams, st.bad_data, st.messages, st.unknown_messages) == (len(forged), len(forged), 0, 0)
        assert link.remote is None and seen == [] and link.messages == {} and link.seq.received == 0
        good = _vehicle_frame(cm, KEY)
        v.sendto(good, ("127.0.0.1", port))
        got = link.wait_for(lambda m: m.get_type() == "UNKNOWN_397", 2.0)
        assert got is not None and bytes(got.get_msgbuf()) == good
        assert link.remote == ("127.0.0.1", v.getsockname()[1]) and st.unknown_messages == 1
        assert "UNKNOWN_397" in link.messages
        v.sendto(good, ("127.0.0.1", port))  # the same frame again: a replay
        link.run_for(0.2)
        assert (st.bad_data, st.unknown_messages) == (len(forged) + 1, 1)


def test_gcs_tools_keep_the_vehicles_stream_after_a_forged_message_with_the_largest_timestamp():
    """pymavlink stores a stream's timestamp before it checks the hash; the tools' parser puts it back, so a
    forged HEARTBEAT 'from the vehicle' with timestamp 2^48 - 2 does not make its genuine packets replays."""
    from gcs_tools.link import MavLink

    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
    [port] = free_ports(1, socket.SOCK_DGRAM)
    with MavLink(port, heartbeat_hz=0, signing_key=KEY) as link, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as v:
        v.sendto(_vehicle_frame(hb, hashlib.sha256(b"forger").digest(), timestamp=2**48 - 2), ("127.0.0.1", port))
        link.run_for(0.2)
        assert link.stats.bad_data == 1 and link.remote is None
        v.sendto(_vehicle_frame(hb, KEY), ("127.0.0.1", port))
        assert link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0) is not None
        assert link.stats.bad_data == 1 and link.target_system == 1


def test_record_without_the_key_still_hears_the_signed_telemetry(tmp_path):
    from gcs_tools.recorder import record

    with climbing_rig(SigningKey(KEY)) as (port, _):
        rep = record(port, tmp_path / "open.tlog", duration_s=0.5, timeout_s=5)
    assert rep.records > 10  # signing authenticates; it does not hide the telemetry


# ------------------------------------------------------------------------------------------ MAVProxy, two processes
def test_mavproxy_signing_module_interoperates(tmp_path):
    """MAVProxy 1.8.75 as a user runs it: unsigned, its arm is ignored; after ``signing key PASSPHRASE`` (the
    passphrase of the autopilot's key file) it arms, disarms and sets a parameter."""
    from tests.test_real_clients import HAVE_MAVPROXY, MavProxy, Monitor

    assert HAVE_MAVPROXY
    kf = _key_file(tmp_path, (PASSPHRASE + "\n").encode())
    t0 = time.monotonic()
    with stack() as st:
        st.plant("--speed-factor", "1", log=tmp_path / "plant.log")
        st.autopilot("--signing-key-file", str(kf), gcs=True, log=tmp_path / "ap.log")
        mon = Monitor(st.api_port)  # listens only: no key needed to read the (signed) telemetry
        mp = MavProxy(st, st.gcs_port, tmp_path)
        try:
            mp.expect(r"Detected vehicle 1:1", 60)
            mon.wait_for(Monitor.prearm_ok, 60, "arming checks pass")
            at = mp.send("arm throttle")
            time.sleep(3.0)
            assert mp.find(r"COMPONENT_ARM_DISARM", at) is None  # unsigned: dropped, no ACK at all
            at = mp.send(f"signing key {PASSPHRASE}")
            mp.expect(r"Setup signing key", 10, at)
            at = mp.send("arm throttle")
            mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 20, at)
            at = mp.send("disarm")
            mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 20, at)
            mp.expect(r"Received \d+ parameters", 60)  # the (signed) parameter download, after its FTP try
            mp.send("param set MIS_TAKEOFF_ALT 6")
            mon.wait_for(lambda m: ("MIS_TAKEOFF_ALT", 6.0) in m.params, 10, "PARAM_VALUE MIS_TAKEOFF_ALT 6")
        finally:
            mp.close()
            mon.close()
        log = (tmp_path / "ap.log").read_text()
    assert PASSPHRASE not in log and KEY.hex() not in log
    assert "refused (unsigned" in log  # the dropped arm is counted and logged (rate-limited)
    print(f"\nMAVProxy signing interop: {time.monotonic() - t0:.1f} s")

