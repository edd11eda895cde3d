"""evtol.wire.busy_poll: poll within the budget while it pays off, block otherwise (fake clock)."""

from __future__ import annotations

import pytest

from evtol.wire.busy_poll import ALPHA, BusyPoll


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _poller(clock: FakeClock, ready_after_s: float | None, step_s: float = 50e-6):
    """poll() that advances the clock by step_s per call and returns data once ready_after_s passed."""
    start = clock.t

    def poll():
        clock.t += step_s
        return ["frame"] if ready_after_s is not None and clock.t - start >= ready_after_s else []

    return poll


def test_data_within_the_budget_is_returned_without_blocking():
    clock = FakeClock()
    bp = BusyPoll(500e-6, clock=clock)
    blocked = []
    got = bp.wait(_poller(clock, 200e-6), lambda t: blocked.append(t) or ["late"], 0.02)
    assert got == ["frame"] and blocked == []
    assert bp.stats.hits == 1 and bp.stats.misses == 0 and bp.polling


def test_a_poll_that_runs_out_of_budget_blocks_once_with_the_whole_timeout():
    clock = FakeClock()
    bp = BusyPoll(500e-6, clock=clock)
    blocked = []
    got = bp.wait(_poller(clock, None), lambda t: blocked.append(t) or ["late"], 0.02)
    assert got == ["late"] and blocked == [0.02]
    assert bp.stats.misses == 1 and clock.t == pytest.approx(500e-6, abs=60e-6)
    assert bp.score == pytest.approx(1.0 - ALPHA)


def test_polling_switches_off_when_it_keeps_missing_and_probes_every_backoff_waits():
    clock = FakeClock()
    bp = BusyPoll(500e-6, backoff=10, clock=clock)
    for _ in range(7):  # 0.9**7 < 0.5
        bp.wait(_poller(clock, None), lambda t: [], 0.02)
    assert not bp.polling and bp.stats.misses == 7
    t0 = clock.t
    for _ in range(9):  # blocked, no polling: the clock does not move
        bp.wait(_poller(clock, None), lambda t: [], 0.02)
    assert clock.t == t0 and bp.stats.blocked == 9
    bp.wait(_poller(clock, 100e-6), lambda t: [], 0.02)  # the 10th wait probes, and hits
    assert bp.stats.hits == 1 and clock.t > t0


def test_one_miss_in_four_keeps_polling_on():
    """A lockstep autopilot solving its QP every 4th step makes the plant wait longer once in four."""
    clock = FakeClock()
    bp = BusyPoll(500e-6, clock=clock)
    for k in range(400):
        bp.wait(_poller(clock, 900e-6 if k % 4 == 3 else 150e-6), lambda t: ["late"], 0.02)
    assert bp.polling and bp.stats.misses == 100 and bp.stats.hits == 300


def test_zero_budget_always_blocks_and_bad_settings_are_refused():
    clock = FakeClock()
    bp = BusyPoll(0.0, clock=clock)
    assert bp.wait(_poller(clock, 0.0), lambda t: ["blocked"], 0.02) == ["blocked"]
    assert clock.t == 0.0 and not bp.polling
    for bad in (-1e-6, 1.0, float("nan")):
        with pytest.raises(ValueError):
            BusyPoll(bad)
    for bad in (0, -3, True, 2.5):
        with pytest.raises(ValueError):
            BusyPoll(1e-4, backoff=bad)
