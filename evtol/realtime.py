"""What a process shell does so that its 1 ms step keeps its wall-clock deadline: quiet garbage collection,
fine timer slack, and a pacer that sleeps most of a wait and spins the end of it.

Why each (measured in docs/performance.md, "Real time"):

- **Garbage collection.** A process that has imported numpy, scipy, numba and pymavlink holds hundreds of
  thousands of tracked objects; a full (generation 2) collection walks all of them and stops the step for
  milliseconds. ``quiet_gc()`` moves everything alive at the end of start-up into CPython's permanent
  generation (``gc.freeze``), so a collection in the loop looks only at what the loop allocated since.
  Even so a young collection in the autopilot took up to 1 ms (measured), and CPython starts one wherever an
  allocation crosses the threshold, in the middle of a step as likely as not. ``DeferredGc`` turns the
  automatic collector off and runs the collection CPython would have run (same thresholds, same generation)
  at a moment the shell chooses: just after a step's commands are sent, off the critical path.
  ``GcPauses`` times every collection (``gc.callbacks``) so that the count and the longest pause are reported,
  not guessed.
- **Timer slack.** Linux lets a sleeping thread's wake-up slip by its timer slack, 50 us by default, to batch
  wake-ups; ``fine_timer_slack()`` sets it to 1 us for this process (``prctl(PR_SET_TIMERSLACK)``; a no-op
  where that call does not exist).
- **Timeouts finer than a millisecond.** ``epoll`` (``selectors.DefaultSelector`` on Linux) takes its timeout
  in whole milliseconds and Python rounds it up, so a wait "until 0.3 ms from now" blocks up to 1 ms: a
  free-running plant that waits for its commands until the step's deadline then overshoots it by up to a
  step. ``fine_selector()`` is ``select(2)`` with a microsecond timeout, for sockets that wait on deadlines
  (each of ours waits on one to twenty descriptors, where ``select`` costs what ``epoll`` does).
- **Pacing.** ``Pacer.wait_until(t)`` sleeps until ``spin_s`` before t and then polls the clock, running
  ``between()`` (the shell's non-blocking work, for example counting late frames) while it waits: a sleep on
  this machine overshoots by 60-200 us now and then, the spin does not.

All of it is opt-in per shell, and nothing here changes what a step computes (a collection frees only
unreachable objects; when it runs never changes a number).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import selectors
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

#: prctl option that sets the calling thread's timer slack, ns (linux/prctl.h).
_PR_SET_TIMERSLACK = 29


def fine_selector() -> selectors.BaseSelector:
    """A selector whose timeout has microsecond resolution (``select(2)``; epoll's is a millisecond)."""
    return selectors.SelectSelector()


def quiet_gc() -> int:
    """Collect once, then freeze every object alive now (start-up's modules, tables, compiled code) out of
    the collector's way. Returns the number of frozen objects. Call at the end of start-up."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def fine_timer_slack(slack_ns: int = 1000) -> bool:
    """Set this thread's timer slack to ``slack_ns`` (Linux); True if it was set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(int(slack_ns)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class DeferredGc:
    """The automatic collector off between ``start()`` and ``stop()``; ``collect_if_due()`` collects what it
    would have collected by now: generation 0 once ``threshold0`` allocations are pending, an older one once
    more than ``threshold1`` / ``threshold2`` collections of the one below have run since its last
    (``gc.get_threshold()``). CPython's extra condition for a full collection (a quarter of the long-lived
    objects new) is left out: with start-up frozen, a full collection looks only at what the loop kept."""

    def __init__(self) -> None:
        self._was_enabled = gc.isenabled()
        self._on = False

    def start(self) -> DeferredGc:
        if not self._on:
            self._was_enabled = gc.isenabled()
            gc.disable()
            self._on = True
        return self

    def stop(self) -> None:
        if self._on:
            self._on = False
            if self._was_enabled:
                gc.enable()

    def collect_if_due(self) -> int:
        """Collect the generation that is due, if any; returns it (-1: none was)."""
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = gc.get_threshold()
        if t0 <= 0 or c0 < t0:
            return -1
        gen = 2 if c2 > t2 else 1 if c1 > t1 else 0  # CPython's choice: the oldest generation over its threshold
        gc.collect(gen)
        return gen


@dataclass
class GcPauseStats:
    """Collections seen since ``GcPauses.start``: count per generation, total and longest pause, s."""

    collections: tuple[int, int, int] = (0, 0, 0)
    total_s: float = 0.0
    max_s: float = 0.0

    def as_dict(self) -> dict:
        return {"collections": list(self.collections), "total_ms": 1e3 * self.total_s, "max_ms": 1e3 * self.max_s}


class GcPauses:
    """Times every garbage collection of this process through ``gc.callbacks`` (two clock reads each)."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self._clock = clock
        self._t0 = 0.0
        self._counts = [0, 0, 0]
        self._total = 0.0
        self._max = 0.0
        self._on = False

    def start(self) -> GcPauses:
        if not self._on:
            gc.callbacks.append(self._callback)
            self._on = True
        return self

    def stop(self) -> None:
        if self._on:
            gc.callbacks.remove(self._callback)
            self._on = False

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = self._clock()
            return
        dt = self._clock() - self._t0
        gen = int(info.get("generation", 0))
        self._counts[min(2, max(0, gen))] += 1
        self._total += dt
        if dt > self._max:
            self._max = dt

    @property
    def stats(self) -> GcPauseStats:
        return GcPauseStats((self._counts[0], self._counts[1], self._counts[2]), self._total, self._max)


class Pacer:
    """``wait_until(target)``: return at ``target`` (a ``clock`` time, s) or just after, sleeping while more
    than ``spin_s`` is left and polling the clock for the rest. ``between()``, if given, runs on every turn
    (keep it short and non-blocking); its time counts."""

    def __init__(self, spin_s: float = 300e-6, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not (0.0 <= spin_s < 1.0):
            raise ValueError(f"spin_s must be in [0, 1) s, got {spin_s!r}")
        self.spin_s = float(spin_s)
        self._clock = clock
        self._sleep = sleep

    def wait_until(self, target: float, between: Callable[[], None] | None = None) -> float:
        """Wait until ``target``; returns the clock time on return (>= target)."""
        clock, spin = self._clock, self.spin_s
        while True:
            if between is not None:
                between()
            now = clock()
            left = target - now
            if left <= 0.0:
                return now
            if left > spin:
                self._sleep(min(left - spin, 0.002))
