"""The 60 Hz pacer: absolute deadlines, overruns, the sleep-then-yield wait and its probes."""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from tracker_daemon.pacer import Pacer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WALK = REPO / "examples" / "walk.jsonl.gz"





class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += max(s, 1e-5)  # a yield (sleep(0)) still lets a little time pass


def test_pacer_absolute_deadlines_do_not_drift():
    c = FakeClock()
    p = Pacer(60.0, clock=c, sleep=c.sleep)
    p.start()
    starts = []
    for k in range(600):
        p.wait()
        starts.append(c.t)
        c.t += 0.003  # the work
        p.finish()
    starts = np.array(starts) - 100.0
    ideal = np.arange(600) / 60.0
    assert np.abs(starts - ideal).max() < 1e-4  # tick k starts at t0 + k/60, no accumulated drift
    assert p.overruns == 0


def test_pacer_counts_an_overrun_and_does_not_delay_the_next_tick():
    c = FakeClock()
    p = Pacer(60.0, clock=c, sleep=c.sleep)
    p.start()
    period = 1 / 60
    p.wait()
    c.t += 0.025  # tick 0 overruns into tick 1's slot
    assert p.finish() is True
    assert p.overruns == 1
    late = p.wait()  # tick 1: its deadline has passed -> runs at once
    assert late > 0 and abs(c.t - (100.0 + 0.025)) < 1e-9
    c.t += 0.002
    p.finish()
    p.wait()  # tick 2 runs on the grid, not one period after tick 1
    assert abs(c.t - (100.0 + 2 * period)) < 1e-4
    # a long stall skips the slots missed entirely instead of bursting through them
    c.t += 0.1
    p.finish()
    assert p.missed >= 4
    p.wait()
    t_run = c.t
    c.t += 0.001
    p.finish()
    p.wait()
    assert abs((c.t - 100.0) / period - round((c.t - 100.0) / period)) < 1e-3  # back on the grid
    assert c.t - t_run < period + 1e-6


def test_pacer_sleeps_then_yields_near_the_deadline():
    c = FakeClock()
    p = Pacer(60.0, clock=c, sleep=c.sleep, margin_s=0.002)
    p.start()
    p.wait()
    c.t += 0.001
    p.finish()
    c.sleeps.clear()
    p.wait()
    assert c.sleeps[0] == pytest.approx(1 / 60 - 0.001 - 0.002, abs=1e-6)  # one sleep to ~2 ms before
    assert all(s == 0 for s in c.sleeps[1:]) and len(c.sleeps) > 1  # then yields


@pytest.mark.parametrize("phase, work", [(0.0, 0.002), (0.0052, 0.001), (0.0104, 0.004)])
def test_pacer_margin_grows_where_sleeps_overshoot(phase, work):
    """A Windows-like 15.6 ms timer: sleeps overshoot, the margin adapts, deadlines are still met,
    and the probes for a finer timer (every 5, 10, 20... s of yielding) cost a late tick only rarely."""

    class CoarseClock(FakeClock):
        def sleep(self, s: float) -> None:
            if s <= 0:
                self.t += 1e-5
                return
            q = 0.0156
            self.t = (math.floor(self.t / q) + 1) * q + (math.ceil(s / q) - 1) * q  # next timer ticks

    c = CoarseClock()
    c.t += phase  # where the deadlines fall in the timer's 15.6 ms cycle
    p = Pacer(60.0, clock=c, sleep=c.sleep)
    p.start()
    late = []
    for _ in range(3600):  # a minute: long enough for several probes
        late.append(p.wait())
        c.t += work
        p.finish()
    assert p.margin > 0.01
    late = np.array(late[50:])
    assert np.percentile(late, 99) < 0.001  # after adapting, the ticks start on time
    assert (late > 0.001).sum() <= 5  # of 3550 ticks (measured 0-4 over 21 phases and loads)
    assert 1 <= p.probes <= 6 and p.overruns <= 5


def test_pacer_recovers_from_one_late_wake_up():
    """One sleep that overshot by 20 ms (the game took the core) must not leave the loop yielding
    a whole core for good: after PROBE_AFTER_S of yielding one real sleep is tried, and fine."""
    from tracker_daemon.pacer import PROBE_AFTER_S

    c = FakeClock()
    spike = [True]

    def sleep(s: float) -> None:
        c.sleep(s)
        if s > 0 and spike[0]:
            spike[0] = False
            c.t += 0.020

    p = Pacer(60.0, clock=c, sleep=sleep)
    p.start()
    per_second = []
    for second in range(12):
        c.sleeps.clear()
        for _ in range(60):
            p.wait()
            c.t += 0.002
            p.finish()
        per_second.append((sum(1 for x in c.sleeps if x > 0), sum(1 for x in c.sleeps if x == 0)))
    assert p.margin < p.period  # the spike is forgotten
    assert p.probes == 1
    stuck = [s for s, (r, _) in enumerate(per_second) if r == 0]
    assert stuck and len(stuck) <= PROBE_AFTER_S + 1  # it did yield only, but not for longer than that
    real, yields = per_second[-1]
    assert real >= 60  # back to a real sleep every tick, yielding only the last 2 ms:
    assert yields < 0.25 * per_second[stuck[0]][1]  # far fewer yields than while it was stuck


def test_pacer_real_clock_never_early():
    """On the real clock and sleep, no tick starts before its absolute deadline, and the slots are
    consecutive while the work is short. (How tightly 60 Hz is held is measured by `bench`.)"""
    p = Pacer(60.0)
    p.start()
    slots = []
    for _ in range(30):
        late = p.wait()
        now = time.perf_counter()
        assert late >= 0 and now >= p.deadline()
        slots.append(p.k)
        p.finish()
    assert slots[0] == 0 and all(b > a for a, b in zip(slots, slots[1:]))
    assert slots[-1] - p.missed == 29  # skipped slots are only those a (rare) stall made us miss
