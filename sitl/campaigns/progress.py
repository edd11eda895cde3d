"""Campaign progress on stderr: a bar with the ETA redrawn in place on a terminal, plain lines otherwise.

The ETA is the mean wall time per run finished in this session times the runs left (runs done before a
``--resume`` are counted as done but not timed).
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from typing import TextIO

BAR_WIDTH = 30
TTY_REDRAW_S = 0.2
PLAIN_EVERY_S = 10.0


def format_duration(seconds: float) -> str:
    """'1h02m', '3m05s', '12s'; '?' for a negative or non-finite value."""
    if not (seconds >= 0 and seconds < 1e9):
        return "?"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


def progress_line(done: int, total: int, counts: Counter, elapsed_s: float, timed: int, bar: bool) -> str:
    """One progress line: done/total, percent, outcome counts, elapsed and ETA (``timed`` runs took
    ``elapsed_s``)."""
    left = total - done
    eta = elapsed_s / timed * left if timed else float("nan")
    pct = 100.0 * done / total if total else 100.0
    tally = " ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    head = f"{done}/{total} runs ({pct:.0f}%)"
    if bar:
        fill = int(BAR_WIDTH * done / total) if total else BAR_WIDTH
        head = f"[{'#' * fill}{'.' * (BAR_WIDTH - fill)}] {head}"
    return f"{head} {tally}, elapsed {format_duration(elapsed_s)}, ETA {format_duration(eta) if left else '0s'}"


class Progress:
    """Counts finished runs and reports them on ``stream`` (a bar on a TTY, a line every ``PLAIN_EVERY_S``
    otherwise); ``enabled`` False keeps it quiet. ``clock`` is injectable for tests."""

    def __init__(self, total: int, already_done: int = 0, stream: TextIO | None = None, enabled: bool = True,
                 clock=time.monotonic) -> None:
        self.total = total
        self.done = already_done
        self.timed = 0
        self.counts: Counter = Counter()
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.clock = clock
        self.t0 = clock()
        self._last = -1e9

    def update(self, outcome: str) -> None:
        """One more run finished with ``outcome``."""
        self.done += 1
        self.timed += 1
        self.counts[outcome] += 1
        now = self.clock()
        gap = TTY_REDRAW_S if self.tty else PLAIN_EVERY_S
        if self.enabled and (now - self._last >= gap or self.done == self.total):
            self._last = now
            self._emit(now)

    def _emit(self, now: float) -> None:
        line = progress_line(self.done, self.total, self.counts, now - self.t0, self.timed, self.tty)
        if self.tty:
            self.stream.write("\r" + line + ("\n" if self.done == self.total else ""))
        else:
            self.stream.write("campaign: " + line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End a bar that did not reach the total (an interrupted campaign) with a newline."""
        if self.enabled and self.tty and self.done != self.total:
            self.stream.write("\n")
            self.stream.flush()
