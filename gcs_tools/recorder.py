"""Record everything a vehicle sends into a .tlog (and optionally a flat telemetry CSV).

Every valid packet received is written as it arrives (receive wall time + the raw packet, see
gcs_tools/tlog.py) and flushed, so a recording cut short by a kill is readable up to its last message;
the CSV is flushed per row too. Sequence gaps are counted per sender from the MAVLink sequence numbers
(``SequenceCounter``) and reported at the end, with bad data and per-type counts. Packets that fail
their CRC cannot be represented in a tlog and are only counted.

The recording stops after ``duration_s`` (wall seconds from the first packet), on SIGINT/SIGTERM, or
when ``stop()`` returns True; it fails (``ToolError``) when nothing arrives within ``timeout_s``.
"""

from __future__ import annotations

import contextlib
import csv
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from gcs_tools.commands import ToolError
from gcs_tools.link import MavLink
from gcs_tools.telemetry import CSV_COLUMNS, TelemetryState, csv_row
from gcs_tools.tlog import TlogWriter

__all__ = ["RecordReport", "record"]


@dataclass
class RecordReport:
    path: Path
    records: int = 0
    bytes: int = 0
    wall_s: float = 0.0
    sim_start_s: float | None = None
    sim_end_s: float | None = None
    sequence_gaps: int = 0
    sequence_duplicates: int = 0
    bad_data: int = 0
    csv_rows: int = 0
    stopped_by: str = "duration"
    counts: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        sim = ""
        if self.sim_start_s is not None and self.sim_end_s is not None:
            sim = f", sim time {self.sim_start_s:.3f} .. {self.sim_end_s:.3f} s"
        return (f"recorded {self.records} messages ({self.bytes} bytes) in {self.wall_s:.1f} s{sim} to {self.path}; "
                f"sequence gaps {self.sequence_gaps}, duplicates {self.sequence_duplicates}, bad data {self.bad_data}"
                + (f"; {self.csv_rows} CSV rows" if self.csv_rows else ""))


@contextlib.contextmanager
def _stop_on_signals(flag: list[str]):
    """SIGINT/SIGTERM set ``flag`` instead of killing us (main thread only; elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame) -> None:
        flag.append(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def record(port: int, out: str | Path, *, csv_path: str | Path | None = None, duration_s: float | None = None,
           timeout_s: float = 10.0, host: str = "127.0.0.1", stop: Callable[[], bool] | None = None,
           heartbeat_hz: float = 1.0, signing_key: bytes | None = None) -> RecordReport:
    """Record from udp host:port (see the module docstring); returns what was recorded. With ``signing_key``
    the heartbeats it sends are signed and only signed packets are recorded."""
    out = Path(out)
    rep = RecordReport(out)
    state = TelemetryState()
    signals: list[str] = []
    with contextlib.ExitStack() as es:
        link = es.enter_context(MavLink(port, host, heartbeat_hz=heartbeat_hz, signing_key=signing_key))
        try:
            writer = es.enter_context(TlogWriter(out))
        except OSError as exc:
            raise ToolError(f"cannot write {out}: {exc.strerror or exc}") from None
        rows = None
        if csv_path is not None:
            try:
                fcsv = es.enter_context(open(csv_path, "w", newline=""))  # noqa: SIM115
            except OSError as exc:
                raise ToolError(f"cannot write {csv_path}: {exc.strerror or exc}") from None
            rows = csv.writer(fcsv)
            rows.writerow(CSV_COLUMNS)
            fcsv.flush()

        def on_packet(wall: float, raw: bytes, msg) -> None:
            writer.write(wall, raw)

        def on_msg(m) -> None:
            state.update(m)
            if m.get_type() == "STATUSTEXT" and link.texts:
                state.note_text(link.texts[-1].severity, link.texts[-1].text)
            if rows is not None and m.get_type() == "LOCAL_POSITION_NED":
                rows.writerow(csv_row(state))
                fcsv.flush()
                rep.csv_rows += 1

        link.add_raw_handler(on_packet)
        link.add_handler("*", on_msg)
        es.enter_context(_stop_on_signals(signals))
        t_start = link.clock()
        if not link.run_for(timeout_s, until=lambda: link.stats.messages > 0 or bool(signals)):
            raise ToolError(f"no MAVLink received on udp {host}:{port} within {timeout_s:g} s "
                            "(is the autopilot running and sending to this port?)")
        t_first = link.clock()
        while True:
            if signals:
                rep.stopped_by = signals[0]
                break
            if stop is not None and stop():
                rep.stopped_by = "stop"
                break
            if duration_s is not None and link.clock() - t_first >= duration_s:
                break
            link.poll(0.05)
            if not (state.time_s == state.time_s):  # NaN until a timed message
                continue
            if rep.sim_start_s is None:
                rep.sim_start_s = state.time_s
            rep.sim_end_s = state.time_s
        rep.records, rep.bytes = writer.records, writer.bytes
        rep.wall_s = link.clock() - t_start
        rep.sequence_gaps = link.seq.total_gaps
        rep.sequence_duplicates = link.seq.duplicates
        rep.bad_data = link.stats.bad_data
        rep.counts = dict(state.counts)
    return rep
