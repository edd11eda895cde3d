"""Step accounting of the motor bus: ``StepTracker`` (counters per ESC) and ``StepCollector`` (the lockstep gate).

Every frame carries the step k as k modulo 2**32 (``STEP_MODULUS``); both compare steps modulo
2**32, so the wrap (49.7 days at 1 kHz) is harmless.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from evtol.messages import N_ROTORS as N_ESC
from evtol.wire.motor_bus.frames import STEP_MODULUS, EscFrame, _check_step


class StepEvent(enum.Enum):
    """What one observed step counter meant, relative to the last one of the same ESC."""

    FIRST = "first"  # first frame of this ESC
    NEXT = "next"  # exactly last + 1
    GAP = "gap"  # last + d with d > 1: d - 1 steps lost
    DUPLICATE = "duplicate"  # same step again
    OUT_OF_ORDER = "out_of_order"  # older than the last one (late or reordered); last is kept


@dataclass(frozen=True, slots=True)
class StepCounts:
    """Per-ESC counters of a StepTracker."""

    received: int = 0
    lost: int = 0  # steps skipped (sum of d - 1 over gaps)
    duplicate: int = 0
    out_of_order: int = 0


class StepTracker:
    """Checks the step counters of one frame stream per ESC (lockstep depends on them).

    Steps are compared modulo ``modulus`` (2**32 on the wire): a forward difference d in
    [1, modulus/2) is progress (d > 1 counts d - 1 lost steps), 0 is a duplicate, anything else is
    out of order (an old frame: ignored, ``last_step`` kept). Pass the wire value or the full step
    k; both reduce modulo ``modulus``.
    """

    def __init__(self, n_esc: int = N_ESC, modulus: int = STEP_MODULUS) -> None:
        if n_esc < 1 or modulus < 4:
            raise ValueError("n_esc must be >= 1 and modulus >= 4")
        self.n_esc = n_esc
        self.modulus = modulus
        self._last: list[int | None] = [None] * n_esc
        self._counts: list[list[int]] = [[0, 0, 0, 0] for _ in range(n_esc)]

    def observe(self, esc: int, step: int) -> StepEvent:
        """Record a frame of ESC ``esc`` (1..n_esc) carrying ``step``; returns what it was."""
        if not 1 <= esc <= self.n_esc:
            raise ValueError(f"esc must be in 1..{self.n_esc}, got {esc}")
        i = esc - 1
        s = step % self.modulus
        c = self._counts[i]
        c[0] += 1
        last = self._last[i]
        if last is None:
            self._last[i] = s
            return StepEvent.FIRST
        d = (s - last) % self.modulus
        if d == 1:
            self._last[i] = s
            return StepEvent.NEXT
        if d == 0:
            c[2] += 1
            return StepEvent.DUPLICATE
        if d < self.modulus // 2:
            c[1] += d - 1
            self._last[i] = s
            return StepEvent.GAP
        c[3] += 1
        return StepEvent.OUT_OF_ORDER

    def last_step(self, esc: int) -> int | None:
        """Newest step seen from ESC ``esc`` (modulo ``modulus``), or None."""
        return self._last[esc - 1]

    def counts(self, esc: int) -> StepCounts:
        """Counters of ESC ``esc``."""
        return StepCounts(*self._counts[esc - 1])

    def totals(self) -> StepCounts:
        """Counters summed over all ESCs."""
        return StepCounts(*(sum(c[j] for c in self._counts) for j in range(4)))

    def reset(self) -> None:
        """Forget all history (e.g. after a reconnect)."""
        self._last = [None] * self.n_esc
        self._counts = [[0, 0, 0, 0] for _ in range(self.n_esc)]


class StepCollector:
    """Gathers one frame per ESC for an expected step (the lockstep gate).

    ``offer(frame)`` keeps a frame whose step equals ``expected_step`` modulo 2**32 (the first one
    per ESC wins; a repeat returns False) and ignores others. ``complete`` is True once all ESCs are
    present; ``take()`` returns them ordered by ESC (tuple of length n_esc) and advances to the next
    step. Use a StepTracker alongside to count what was ignored.
    """

    def __init__(self, expected_step: int, n_esc: int = N_ESC) -> None:
        self.n_esc = n_esc
        self.expected_step = _check_step(expected_step)
        self._frames: list[EscFrame | None] = [None] * n_esc
        self._n = 0

    def offer(self, frame: EscFrame) -> bool:
        """True if ``frame`` was kept for the expected step."""
        if (frame.step - self.expected_step) % STEP_MODULUS != 0 or not 1 <= frame.esc <= self.n_esc:
            return False
        i = frame.esc - 1
        if self._frames[i] is not None:
            return False
        self._frames[i] = frame
        self._n += 1
        return True

    @property
    def complete(self) -> bool:
        return self._n == self.n_esc

    def missing(self) -> tuple[int, ...]:
        """ESC numbers not yet present for the expected step."""
        return tuple(i + 1 for i, f in enumerate(self._frames) if f is None)

    def take(self) -> tuple[EscFrame, ...]:
        """The complete set, ordered by ESC; advances ``expected_step`` by one. Raises if incomplete."""
        if not self.complete:
            raise RuntimeError(f"step {self.expected_step} incomplete: missing ESCs {self.missing()}")
        out = tuple(f for f in self._frames if f is not None)
        self.reset(self.expected_step + 1)
        return out

    def reset(self, expected_step: int) -> None:
        """Drop what was gathered and wait for ``expected_step``."""
        self.expected_step = _check_step(expected_step)
        self._frames = [None] * self.n_esc
        self._n = 0


class StatusFill:
    """The newest ``EscStatus`` of each ESC, to stand in for one lost on the bus.

    ``observe(status)`` keeps the status if it is the newest of its ESC (by step, modulo 2**32).
    ``fill(got)``: ``got`` maps ESC (1..n_esc) -> status for one step, some ESCs missing; returns
    (a complete map, the ESCs filled with their previous status) or None when a missing ESC has never
    reported (nothing to stand in). ``filled`` counts the statuses filled so far.
    """

    def __init__(self, n_esc: int = N_ESC) -> None:
        self.n_esc = n_esc
        self._last: list = [None] * n_esc
        self.filled = 0

    def observe(self, status) -> None:
        i = status.esc - 1
        last = self._last[i]
        if last is None or (status.step - last.step) % STEP_MODULUS < STEP_MODULUS // 2:
            self._last[i] = status

    def last(self, esc: int):
        """The newest status of ESC ``esc``, or None."""
        return self._last[esc - 1]

    def fill(self, got: dict) -> tuple[dict, tuple[int, ...]] | None:
        missing = tuple(i for i in range(1, self.n_esc + 1) if i not in got)
        if any(self._last[i - 1] is None for i in missing):
            return None
        if not missing:
            return got, ()
        out = dict(got)
        for i in missing:
            out[i] = self._last[i - 1]
        self.filled += len(missing)
        return out, missing
