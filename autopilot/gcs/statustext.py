"""STATUSTEXT: chunking of long texts, the encoder that numbers the chunks, and the state-change texts.

- ``statustext_chunks(text)``: pure, UTF-8 text -> 50-byte chunks as MAVLink 2 specifies.
- ``StatustextEncoder.messages(severity, text)``: validated STATUSTEXT messages; a text of several
  chunks gets a shared non-zero id (the only state: the last id used).
- ``StateChangeReporter.update(tel)``: the (severity, text) pairs a new telemetry snapshot calls for
  (armed, flight mode, landed state, critical system status, detected failure); state: what was reported.

The endpoint sends what these return, on every link or on one (``GcsEndpoint.statustext``).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.vehicle_api import VehicleTelemetry

STATUSTEXT_LEN = 50
MAX_STATUSTEXT_CHUNKS = 255  # chunk_seq is a uint8


def statustext_chunks(text: str) -> list[bytes]:
    """Split UTF-8 ``text`` into STATUSTEXT chunks of 50 bytes; the last one carries a NUL (an empty
    chunk is added when the text is an exact multiple of 50 bytes, as MAVLink 2 requires)."""
    raw = text.encode("utf-8")
    if len(raw) <= STATUSTEXT_LEN:
        return [raw]
    max_bytes = STATUSTEXT_LEN * MAX_STATUSTEXT_CHUNKS
    if len(raw) >= max_bytes:
        raw = raw[: max_bytes - 1]
    chunks = [raw[i : i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    return chunks


class StatustextEncoder:
    """STATUSTEXT messages of one text: chunk_seq 0, 1, ... and, for more than one chunk, an id 1..65535
    shared by the chunks (0 for a single chunk), counting up from text to text."""

    def __init__(self) -> None:
        self._last_id = 0

    def messages(self, severity: int, text: str) -> list[mavlink.MAVLink_statustext_message]:
        """Raises ValueError for a severity outside MAV_SEVERITY (0..7) or a text that is not a str."""
        if isinstance(severity, bool) or not isinstance(severity, int) or not 0 <= severity <= 7:
            raise ValueError(f"severity must be a MAV_SEVERITY (0..7), got {severity!r}")
        if not isinstance(text, str):
            raise ValueError("text must be a str")
        chunks = statustext_chunks(text)
        if len(chunks) == 1:
            msg_id = 0
        else:
            self._last_id = self._last_id % 65535 + 1
            msg_id = self._last_id
        return [mavlink.MAVLink_statustext_message(severity, chunk, msg_id, seq) for seq, chunk in enumerate(chunks)]


_LANDED_TEXT = {
    mavlink.MAV_LANDED_STATE_ON_GROUND: "landed",
    mavlink.MAV_LANDED_STATE_TAKEOFF: "taking off",
    mavlink.MAV_LANDED_STATE_IN_AIR: "in air",
    mavlink.MAV_LANDED_STATE_LANDING: "landing",
}


class StateChangeReporter:
    """The texts that report changes between telemetry snapshots.

    The first snapshot reports only what is alarming (e.g. an air start with a failure). A detected
    failure is reported when it appears, changes motor, or its remaining-power estimate moves by 5
    percentage points or more from the last reported one; smaller estimate changes are not.
    """

    def __init__(self) -> None:
        self._reported: dict[str, object] = {}

    def update(self, tel: VehicleTelemetry) -> list[tuple[int, str]]:
        """(MAV_SEVERITY, text) for each change ``tel`` shows, in the order they are to be sent."""
        out: list[tuple[int, str]] = []
        prev = self._reported
        first = not prev
        now = {
            "armed": tel.armed,
            "mode": tel.flight_mode,
            "landed": tel.landed_state,
            "status": tel.system_status,
            "failure": tel.detected_failure,
        }
        self._reported = now
        if first:
            # Only what is alarming is reported for the very first snapshot (e.g. an air start with a failure).
            prev = dict(now, status=mavlink.MAV_STATE_UNINIT, failure=None)
        if now["armed"] != prev["armed"]:
            out.append((mavlink.MAV_SEVERITY_INFO, "armed" if tel.armed else "disarmed"))
        if now["mode"] != prev["mode"]:
            out.append((mavlink.MAV_SEVERITY_INFO, f"flight mode: {tel.flight_mode.name} ({tel.flight_mode.px4_name})"))
        if now["landed"] != prev["landed"]:
            text = _LANDED_TEXT.get(tel.landed_state)
            if text:
                out.append((mavlink.MAV_SEVERITY_INFO, text))
        if now["status"] != prev["status"] and tel.system_status in (mavlink.MAV_STATE_CRITICAL,
                                                                      mavlink.MAV_STATE_EMERGENCY):
            sev = (mavlink.MAV_SEVERITY_EMERGENCY if tel.system_status == mavlink.MAV_STATE_EMERGENCY
                   else mavlink.MAV_SEVERITY_CRITICAL)
            out.append((sev, f"system status {mavlink.enums['MAV_STATE'][tel.system_status].name[10:]}"))
        old_f, new_f = prev["failure"], tel.detected_failure
        if new_f is not None and (
            old_f is None
            or old_f.motor != new_f.motor
            or abs(old_f.remaining_power_fraction - new_f.remaining_power_fraction) >= 0.05
        ):
            pct = round(100.0 * new_f.remaining_power_fraction)
            out.append((mavlink.MAV_SEVERITY_CRITICAL, f"motor {new_f.motor} lost power: {pct}% left"))
        elif new_f is None and old_f is not None:
            out.append((mavlink.MAV_SEVERITY_NOTICE, "motor failure cleared"))
        elif new_f is not None and old_f is not None:
            # small estimate changes are not reported; keep the last reported estimate as reference
            self._reported["failure"] = old_f
        return out
