"""evtol.realtime: the pacer returns at its target without sleeping through it, garbage collections are timed,
start-up's objects are frozen out of the collector's way."""

from __future__ import annotations

import gc

import pytest

from evtol.realtime import DeferredGc, GcPauses, Pacer, quiet_gc
from evtol.wire.busy_poll import ArrivalClock


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        self.t += 1e-6  # every clock read costs a microsecond
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s + 50e-6  # every sleep overshoots by 50 us


def test_pacer_sleeps_until_the_spin_window_then_spins_to_the_target_and_never_past_the_overshoot():
    clock = FakeClock()
    p = Pacer(spin_s=300e-6, clock=clock, sleep=clock.sleep)
    turns = []
    now = p.wait_until(0.010, lambda: turns.append(clock.t))
    assert now >= 0.010
    assert now - 0.010 < 2e-6  # the spin ends within a clock read of the target, the sleeps' overshoot absorbed
    assert all(s <= 0.002 for s in clock.sleeps)  # bounded sleeps: the between() work runs at least every 2 ms
    assert sum(clock.sleeps) < 0.010 - 300e-6  # nothing slept inside the spin window
    assert len(turns) > len(clock.sleeps)  # between() ran on every turn, spins included


def test_pacer_returns_at_once_for_a_target_in_the_past():
    clock = FakeClock()
    clock.t = 1.0
    p = Pacer(clock=clock, sleep=clock.sleep)
    assert p.wait_until(0.5) >= 1.0 and clock.sleeps == []


def test_pacer_refuses_a_spin_window_outside_0_1_s():
    with pytest.raises(ValueError, match="spin_s"):
        Pacer(spin_s=-1e-6)
    with pytest.raises(ValueError, match="spin_s"):
        Pacer(spin_s=1.0)


def test_gc_pauses_counts_and_times_every_collection_per_generation_until_stopped():
    pauses = GcPauses().start()
    try:
        gc.collect(0)
        gc.collect(2)
    finally:
        pauses.stop()
    s = pauses.stats
    assert s.collections[0] >= 1 and s.collections[2] >= 1
    assert 0.0 < s.max_s <= s.total_s
    gc.collect(2)  # after stop: not counted
    assert pauses.stats.collections == s.collections


def test_quiet_gc_freezes_what_start_up_left_alive():
    try:
        n = quiet_gc()
        assert n > 1000 and gc.get_freeze_count() == n  # the interpreter, pytest and numpy, at least
    finally:
        gc.unfreeze()


def test_deferred_gc_runs_no_collection_by_itself_and_collects_the_due_generation_when_asked():
    pauses = GcPauses().start()
    deferred = DeferredGc().start()
    try:
        before = pauses.stats.collections
        junk = [[i] for i in range(5 * gc.get_threshold()[0])]  # far past the young threshold
        assert pauses.stats.collections == before  # nothing ran inside the "step"
        assert deferred.collect_if_due() == 0  # generation 0 is due, and runs now
        assert pauses.stats.collections[0] == before[0] + 1
        assert deferred.collect_if_due() == -1  # nothing pending any more
        del junk
    finally:
        deferred.stop()
        pauses.stop()
    assert gc.isenabled()


def test_arrival_clock_blocks_until_just_before_a_steady_step_and_never_as_fast_as_possible():
    clock = ArrivalClock(lead_s=200e-6)
    for k in range(50):  # paced: one step per millisecond, +-20 us
        clock.arrived(1.0 + 1e-3 * k + (20e-6 if k % 2 else -20e-6))
    assert clock.steady and clock.period_s == pytest.approx(1e-3, rel=0.05)
    last = 1.0 + 1e-3 * 49 + 20e-6
    # 400 us after the last step arrived: block until 200 us before the next is due
    assert clock.block_for(last + 400e-6) == pytest.approx(1e-3 - 200e-6 - 400e-6, abs=30e-6)
    assert clock.block_for(last + 750e-6) == 0.0  # inside the lead (or under min_block_s): poll at once
    fast = ArrivalClock(lead_s=200e-6)
    t = 0.0
    for k in range(50):  # as fast as possible: 250-350 us apart
        t += 250e-6 + (100e-6 if k % 3 == 0 else 0.0)
        fast.arrived(t)
    assert not fast.steady and fast.block_for(t + 50e-6) == 0.0  # never blocks first
    fast.arrived(t + 0.5)  # a pause (a reconnect): the estimate starts over
    assert fast.period_s is None and fast.block_for(t + 0.5001) == 0.0


def test_arrival_clock_forgets_a_period_that_becomes_irregular():
    clock = ArrivalClock()
    for k in range(30):
        clock.arrived(1e-3 * k)
    assert clock.steady
    t = 29e-3
    for k in range(30):  # gaps of 0.5 ms and 3 ms alternating
        t += 0.5e-3 if k % 2 else 3e-3
        clock.arrived(t)
    assert not clock.steady and clock.block_for(t + 1e-4) == 0.0
