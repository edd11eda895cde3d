"""The mission protocol of a vehicle without missions.

Inputs: MISSION_REQUEST_LIST, MISSION_CLEAR_ALL, MISSION_COUNT, MISSION_REQUEST(_INT) (through the endpoint's
dispatch table).
Outputs: MISSION_COUNT 0 and MISSION_ACK answers for every mission type (mission, fence, rally), a
STATUSTEXT to the sender when a non-empty upload is refused.
Counters: not_for_us. No state.

(This module also declined every MAVLink FTP request with a NAK until FTP was served: the read-only FTP
server of the component metadata is ``ftp``, wired by the endpoint; the module keeps its name.)
"""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.links import Sender


class MissionFtp:
    """Handlers of the (empty) mission protocol.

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
