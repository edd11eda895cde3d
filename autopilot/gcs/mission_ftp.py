"""The mission protocol of a vehicle without missions, and the NAK that declines MAVLink FTP.

Inputs: MISSION_REQUEST_LIST, MISSION_CLEAR_ALL, MISSION_COUNT, MISSION_REQUEST(_INT) and
FILE_TRANSFER_PROTOCOL (through the endpoint's dispatch table).
Outputs: MISSION_COUNT 0 and MISSION_ACK answers for every mission type (mission, fence, rally), a
STATUSTEXT to the sender when a non-empty upload is refused, and an FTP NAK (FileNotFound) for every FTP request.
Counters: not_for_us. No state.
"""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.links import Sender

FTP_OPCODE_NAK = 129
FTP_ERR_FILE_NOT_FOUND = 10


def ftp_nak_payload(request: bytes) -> list[int] | None:
    """The 251-byte FTP payload answering ``request`` with NAK FileNotFound, or None if it is too short.

    Payload: seq u16, session u8, opcode u8, size u8, req_opcode u8, burst_complete u8, padding u8,
    offset u32, data (size bytes). The answer's seq is the request's + 1; its one data byte the error.
    """
    if len(request) < 12:
        return None
    seq = (request[0] | request[1] << 8) + 1
    nak = bytearray(251)
    nak[0], nak[1] = seq & 0xFF, (seq >> 8) & 0xFF
    nak[2] = request[2]  # session
    nak[3] = FTP_OPCODE_NAK
    nak[4] = 1  # size: one error byte
    nak[5] = request[3]  # the request's opcode
    nak[12] = FTP_ERR_FILE_NOT_FOUND
    return list(nak)


class MissionFtp:
    """Handlers of the (empty) mission protocol and of FTP requests.

    ``refusal(sender, text)`` is the endpoint's (rate-limited) STATUSTEXT to one ground station.
    """

    def __init__(self, config: GcsConfig, stats: GcsStats, refusal: Callable[..., None]) -> None:
        self._cfg = config
        self._stats = stats
        self._refusal = refusal

    def on_mission_request_list(self, lk: Sender, m) -> None:
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        lk.send(mavlink.MAVLink_mission_count_message(
            m.get_srcSystem(), m.get_srcComponent(), 0, getattr(m, "mission_type", 0)))

    def on_mission_clear_all(self, lk: Sender, m) -> None:
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        lk.send(mavlink.MAVLink_mission_ack_message(
            m.get_srcSystem(), m.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, getattr(m, "mission_type", 0)))

    def on_mission_count(self, lk: Sender, m) -> None:
        """An upload: an empty one is accepted, anything else is MAV_MISSION_UNSUPPORTED."""
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        result = mavlink.MAV_MISSION_ACCEPTED if m.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
        lk.send(mavlink.MAVLink_mission_ack_message(
            m.get_srcSystem(), m.get_srcComponent(), result, getattr(m, "mission_type", 0)))
        if m.count != 0:
            self._refusal(lk, "missions are not supported (hover only)")

    def on_mission_request(self, lk: Sender, m) -> None:
        """There are no items to request."""
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        lk.send(mavlink.MAVLink_mission_ack_message(
            m.get_srcSystem(), m.get_srcComponent(), mavlink.MAV_MISSION_INVALID_SEQUENCE,
            getattr(m, "mission_type", 0)))

    def on_ftp(self, lk: Sender, m) -> None:
        """MAVLink FTP is not supported: answer every request with a NAK (FileNotFound) at once, so a
        client that tries FTP first (MAVProxy's parameter download) falls back without waiting for its
        retries to time out. Requests whose payload is too short are dropped."""
        if m.target_system not in (0, self._cfg.system_id):
            self._stats.not_for_us += 1
            return
        payload = ftp_nak_payload(bytes(m.payload))
        if payload is None:
            return
        lk.send(mavlink.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(), m.get_srcComponent(), payload))
