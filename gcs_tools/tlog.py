"""MAVLink telemetry logs (.tlog), the format MAVProxy and QGroundControl write and pymavlink reads.

A tlog is a plain concatenation of records: an 8-byte big-endian unsigned timestamp (microseconds since
the Unix epoch, the receive time) followed by one raw MAVLink 1 or 2 packet exactly as it came off the
link (header, payload, CRC, signature if any). There is no file header and no index, which is why a
file cut short by a kill is still readable up to its last whole record: ``TlogWriter`` writes each
record in one ``write`` and flushes it, so at most the record being written is lost.

``read_tlog`` reads records back with pymavlink's decoder, tolerating damage: a truncated last record is
counted (``truncated_bytes``) and dropped; a record whose packet does not decode (bad CRC, bad length) or
whose timestamp is implausible is skipped by scanning forward one byte at a time to the next record
that decodes, as pymavlink's ``mavlogfile`` scans for a timestamp; everything skipped is counted.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from gcs_tools.link import SequenceCounter, mavlink, packet_header

__all__ = ["TlogWriter", "TlogStats", "TlogRecord", "iter_tlog", "read_tlog", "packet_length"]

_TS = struct.Struct(">Q")
_MAX_TS_JUMP_US = 3 * 24 * 3600 * 10**6  # pymavlink's mavlogfile also rejects jumps over 3 days


def packet_length(buf: bytes | bytearray, offset: int) -> int | None:
    """Length of the MAVLink packet starting at ``offset`` from its header (v1: 8 + payload; v2: 12 +
    payload, + 13 if signed), or None if no packet starts there or the header is cut off."""
    if offset >= len(buf):
        return None
    magic = buf[offset]
    if magic == mavlink.PROTOCOL_MARKER_V2:
        if offset + 3 > len(buf):
            return None
        n = buf[offset + 1] + mavlink.HEADER_LEN_V2 + 2
        if buf[offset + 2] & mavlink.MAVLINK_IFLAG_SIGNED:
            n += mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
        return n
    if magic == mavlink.PROTOCOL_MARKER_V1:
        if offset + 2 > len(buf):
            return None
        return buf[offset + 1] + mavlink.HEADER_LEN_V1 + 2
    return None


class TlogWriter:
    """Append-only tlog writer; every record is written whole and flushed (``flush_every`` = 1).

    ``write(wall_time_s, raw_packet)``; ``close()`` (or use as a context manager). Counts records and
    bytes. The file is opened for writing (truncating) unless ``append``.
    """

    def __init__(self, path: str | Path, append: bool = False, flush_every: int = 1) -> None:
        self.path = Path(path)
        self._f = open(self.path, "ab" if append else "wb")  # noqa: SIM115 - closed in close()
        self.records = 0
        self.bytes = 0
        self._flush_every = max(1, int(flush_every))

    def write(self, wall_time_s: float, raw: bytes | bytearray) -> None:
        usec = max(0, int(round(wall_time_s * 1e6)))
        rec = _TS.pack(usec) + bytes(raw)
        self._f.write(rec)
        self.records += 1
        self.bytes += len(rec)
        if self.records % self._flush_every == 0:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class TlogRecord:
    """One decoded record: receive time (us since the epoch) and the pymavlink message."""

    time_us: int
    msg: object


@dataclass
class TlogStats:
    """What reading a tlog found. ``seq`` counts sequence gaps per sender (system, component)."""

    records: int = 0
    bytes_read: int = 0
    skipped_bytes: int = 0
    bad_records: int = 0
    truncated_bytes: int = 0
    unknown_messages: int = 0
    seq: SequenceCounter = field(default_factory=SequenceCounter)

    @property
    def sequence_gaps(self) -> int:
        return self.seq.total_gaps

    def as_dict(self) -> dict:
        return {"records": self.records, "bytes": self.bytes_read, "skipped_bytes": self.skipped_bytes,
                "bad_records": self.bad_records, "truncated_bytes": self.truncated_bytes,
                "unknown_messages": self.unknown_messages, "sequence_gaps": self.sequence_gaps,
                "sequence_duplicates": self.seq.duplicates}


def iter_tlog(data: bytes, stats: TlogStats | None = None) -> Iterator[TlogRecord]:
    """Decode the records of a tlog held in memory (see the module docstring for damage handling)."""
    st = stats if stats is not None else TlogStats()
    st.bytes_read = len(data)
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    pos, n = 0, len(data)
    last_ts: int | None = None
    resyncing = False
    while pos < n:
        if pos + 8 + 8 > n:  # a timestamp and the shortest packet (MAVLink 1, empty payload) no longer fit
            st.truncated_bytes += n - pos
            break
        (ts,) = _TS.unpack_from(data, pos)
        plen = packet_length(data, pos + 8)
        plausible_ts = last_ts is None or abs(ts - last_ts) <= _MAX_TS_JUMP_US
        if plen is not None and plausible_ts and pos + 8 + plen > n and not resyncing:
            st.truncated_bytes += n - pos  # the last record was cut short
            break
        msg = None
        if plen is not None and plausible_ts and pos + 8 + plen <= n:
            try:
                msg = mav.decode(bytearray(data[pos + 8 : pos + 8 + plen]))
            except Exception:  # noqa: BLE001 - pymavlink raises MAVError (and struct errors) on damage
                msg = None
            if msg is not None and resyncing and msg.get_type().startswith("UNKNOWN_"):
                msg = None  # unknown ids carry no CRC check: do not resynchronize on one
        if msg is None:
            if not resyncing:
                st.bad_records += 1
            resyncing = True
            st.skipped_bytes += 1
            pos += 1
            continue
        resyncing = False
        raw = data[pos + 8 : pos + 8 + plen]
        hdr = packet_header(raw)
        if hdr is not None:
            st.seq.update(hdr[1], hdr[2], hdr[0])
        if msg.get_type().startswith("UNKNOWN_"):
            st.unknown_messages += 1
        st.records += 1
        last_ts = ts
        pos += 8 + plen
        yield TlogRecord(ts, msg)


def read_tlog(path: str | Path) -> tuple[list[TlogRecord], TlogStats]:
    """All records of a tlog file and what reading it found (see ``iter_tlog``)."""
    data = Path(path).read_bytes()
    stats = TlogStats()
    return list(iter_tlog(data, stats)), stats
