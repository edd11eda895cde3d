"""Adaptive busy polling for the lockstep links: poll without blocking for a short budget before
blocking, for as long as that pays off.

Why: in lockstep the plant and the autopilot wait for each other every 1 ms step. A process that
blocks in ``select`` gives up its core; the wake-up and the cold caches afterwards cost more than the
work of a step on a virtual machine (measured: every piece of the step 2-4x slower than in a tight
loop, docs/performance.md). Polling for a few hundred microseconds keeps both processes on their
cores while the reply is on its way. It pays only when the reply does come within the budget:

- two processes on two free cores at ``--speed-factor max``: the reply takes ~0.1-0.4 ms (longer on
  the autopilot's QP steps), polling wins on most steps;
- real-time pacing (``--speed-factor 1``, ``--no-lockstep``): the next step is ~0.7-1 ms away, more
  than the budget, so polling would burn it every step for nothing;
- both processes on one core (a loaded machine): the peer cannot run while we poll, so the reply
  never comes within the budget.

So polling is kept on only while it pays: a score (exponential average, weight ``ALPHA``, of 1 for a
poll that found data, 0 for one that ran out of budget) must stay at 0.5 or above. Below it, waits
block, and every ``backoff``-th one probes with a poll again. A lockstep autopilot that solves its QP
every 4th step (a longer wait for the plant) keeps a score near 0.75: polling stays on. Pacing or a
shared core drive it below 0.5 within 7 waits; then the cost is one budget per ``backoff`` waits
(0.5 ms per 100 by default: 0.5% of a core).

State: the budget, the score, the back-off counter and the hit/miss counters. ``clock`` is injectable
for tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")

#: Default budget of one busy poll, s (the autopilot's ``--busy-poll-us``): the plant's step is shorter,
#: and under real-time pacing the autopilot's wait (~0.7-1 ms) is longer, so polling stays off there.
DEFAULT_BUDGET_S = 500e-6
#: The plant's default (its ``--busy-poll-us``): it waits for the autopilot, whose QP steps take longer
#: (a 500 us budget missed on 6% of the steps of case 3, 1000 us on 0.8%).
PLANT_DEFAULT_BUDGET_S = 1000e-6
#: While polling is off, every this many waits probe with one poll.
DEFAULT_BACKOFF = 100
#: Weight of the newest outcome in the score.
ALPHA = 0.1


@dataclass
class BusyPollStats:
    hits: int = 0  # polls that found data within the budget
    misses: int = 0  # polls that ran out of budget (then blocked)
    blocked: int = 0  # waits that blocked without polling (backing off, or polling disabled)


class BusyPoll:
    """``wait(poll, block, timeout_s)``: call ``poll()`` (non-blocking) until it returns something truthy
    or the budget is spent, then, if nothing came, ``block(timeout_s)`` once. Returns what the last
    call returned (``poll``'s truthy result, or ``block``'s).

    budget_s: 0 disables polling (always block). backoff: while the score is below 0.5, every
    ``backoff``-th wait probes with a poll (>= 1).
    """

    def __init__(self, budget_s: float = DEFAULT_BUDGET_S, backoff: int = DEFAULT_BACKOFF,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        if not (budget_s >= 0.0 and budget_s < 1.0):
            raise ValueError(f"busy-poll budget must be in [0, 1) s, got {budget_s!r}")
        if isinstance(backoff, bool) or not isinstance(backoff, int) or backoff < 1:
            raise ValueError(f"backoff must be an int >= 1, got {backoff!r}")
        self.budget_s = float(budget_s)
        self.backoff = backoff
        self._clock = clock
        self.score = 1.0
        self._since_probe = 0
        self.stats = BusyPollStats()

    @property
    def polling(self) -> bool:
        """True while busy polling pays off (the score is at least 0.5)."""
        return self.budget_s > 0.0 and self.score >= 0.5

    def wait(self, poll: Callable[[], T], block: Callable[[float], T], timeout_s: float) -> T:
        probe = False
        if self.budget_s > 0.0 and timeout_s > 0.0 and not self.polling:
            self._since_probe += 1
            if self._since_probe >= self.backoff:
                self._since_probe = 0
                probe = True
        if self.budget_s > 0.0 and timeout_s > 0.0 and (self.polling or probe):
            end = self._clock() + min(self.budget_s, timeout_s)
            while True:
                got = poll()
                if got:
                    self.stats.hits += 1
                    self.score += ALPHA * (1.0 - self.score)
                    return got
                if self._clock() >= end:
                    break
            self.stats.misses += 1
            self.score -= ALPHA * self.score
        else:
            self.stats.blocked += 1
        return block(timeout_s)


#: Paced steps: start polling this long before the next step is due (ArrivalClock).
DEFAULT_LEAD_S = 200e-6


class ArrivalClock:
    """When the peer's steps come at a steady wall-clock period (a plant paced at ``--speed-factor 1``), the
    time until polling should start for the next one: block until ``lead_s`` before it is due, then poll.

    Why: paced, a step is ~1 ms away after this process has answered the last one, longer than the polling
    budget, so ``BusyPoll`` would block and every step would start with a wake-up from a halted core (on this
    machine 100 us and more, and the first microseconds after it run slowly). Blocking until just before the
    step is due and polling the rest takes the wake-up out of the step at the cost of ``lead_s`` of polling.

    ``arrived(t)`` after each step that came (clock time ``t``); ``block_for(now)``: seconds to block first
    (0: poll at once). The period is an exponential average (weight ``ALPHA``) of the gaps between arrivals;
    it is used only while the gaps are steady (mean absolute deviation under a quarter of the period) and the
    period is longer than twice the lead. As fast as possible (lockstep, ``--speed-factor max``) the next
    step is never far enough ahead, so nothing changes there.
    """

    def __init__(self, lead_s: float = DEFAULT_LEAD_S, min_block_s: float = 100e-6) -> None:
        if not (0.0 <= lead_s < 0.1) or not (0.0 <= min_block_s < 0.1):
            raise ValueError(f"lead_s and min_block_s must be in [0, 0.1) s, got {lead_s!r}, {min_block_s!r}")
        self.lead_s = float(lead_s)
        self.min_block_s = float(min_block_s)
        self.period_s: float | None = None
        self.deviation_s = 0.0
        self._last: float | None = None

    def arrived(self, t: float) -> None:
        last, self._last = self._last, t
        if last is None:
            return
        gap = t - last
        if not (0.0 < gap < 0.1):  # a pause, a reconnect: start over
            self.period_s, self.deviation_s = None, 0.0
            return
        if self.period_s is None:
            self.period_s = gap
            return
        self.deviation_s += ALPHA * (abs(gap - self.period_s) - self.deviation_s)
        self.period_s += ALPHA * (gap - self.period_s)

    @property
    def steady(self) -> bool:
        p = self.period_s
        return p is not None and p > 2.0 * self.lead_s and self.deviation_s < 0.25 * p

    def block_for(self, now: float) -> float:
        if self._last is None or not self.steady:
            return 0.0
        t = self._last + self.period_s - self.lead_s - now
        return t if t >= self.min_block_s else 0.0
