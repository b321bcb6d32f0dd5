"""Specification of the deadline clock (firmware_py.clock) and the RT-measure bookkeeping
(firmware_py.rt). Timing is asserted as orderings, counts and ratios, never absolute times."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from firmware_py.logs.stats import percentiles_us
from firmware_py.rt import clock
from firmware_py.rt import sched as rt


def test_sleep_until_never_wakes_before_the_deadline():
    for spin_ns in (0, 200_000):
        for _ in range(50):
            d = time.monotonic_ns() + 300_000
            assert clock.sleep_until(d, spin_ns) >= d


def test_sleep_until_a_past_deadline_neither_sleeps_nor_spins(monkeypatch):
    slept, woke = [], []
    monkeypatch.setattr(clock.time, "sleep", lambda s: slept.append(s))
    d = time.monotonic_ns() - 10_000_000
    t = clock.sleep_until(d, 300_000, on_wake=lambda: woke.append(1))
    assert slept == [] and woke == []  # no sleep, so no wake-up hook either
    assert t >= d


def test_the_wake_hook_runs_only_with_enough_of_the_margin_left():
    """A sleep that overslept into the margin goes straight to the spin (loops.WARM_MIN_NS):
    here the margin is 1 ms and the hook asks for more than is left (1 s), or for nothing."""
    woke: list[int] = []
    d = time.monotonic_ns() + 3_000_000
    assert clock.sleep_until(d, 1_000_000, lambda: woke.append(1), wake_min_ns=1_000_000_000) >= d
    assert woke == []
    d = time.monotonic_ns() + 3_000_000
    assert clock.sleep_until(d, 1_000_000, lambda: woke.append(1), wake_min_ns=0) >= d
    assert woke == [1]


def test_spin_baseline_returns_one_lateness_per_tick_and_never_negative():
    deadlines, lat = clock.measure_spin_baseline(2000.0, 400)
    assert lat.shape == deadlines.shape == (400,) and lat.dtype == np.int64
    assert lat.min() >= 0
    assert np.all(np.diff(deadlines) % 500_000 == 0) and np.all(np.diff(deadlines) > 0)


def test_sleep_then_spin_wakes_earlier_than_sleep_alone():
    """The reason for the spin margin: sleep alone wakes later than sleep-then-spin (timer
    slack and wake-up cost)."""
    h = 1_000_000

    def loop(spin_ns):
        out = []
        t0 = time.monotonic_ns() + h
        for k in range(300):
            d = t0 + k * h
            out.append(clock.sleep_until(d, spin_ns) - d)
        return np.median(out)

    with_margin = loop(300_000)
    sleep_only = loop(0)
    # on a quiet machine with_margin is within a few us of `spin`; on a loaded one CFS delays
    # every wake-up by up to milliseconds (see firmware_py/rt.py), so only the order is asserted
    assert with_margin <= sleep_only


def test_percentiles_are_in_microseconds():
    p = percentiles_us(np.arange(1001) * 1000)
    assert p["p50"] == 500.0 and p["max"] == 1000.0 and p["n"] == 1001
    assert percentiles_us([])["n"] == 0


def test_baseline_rejects_a_bad_rate():
    with pytest.raises(ValueError, match="rate_hz"):
        clock.measure_spin_baseline(0.0, 10)


def test_rt_off_requests_nothing_and_says_so():
    r = rt.apply_rt("off")
    assert r["granted"] == {} and r["refused"] == {"all": "--rt off"}


@pytest.mark.integration
def test_sched_fifo_is_refused_for_a_loop_that_spins_most_of_the_period():
    import multiprocessing as mp
    # in a child, so this test process keeps its scheduling
    with mp.get_context("spawn").Pool(1) as pool:
        r = pool.apply(rt.apply_rt, ("auto",), {"period_ns": 1_000_000, "spin_ns": 600_000, "phase_ns": 200_000})
    assert "sched_fifo" not in r["granted"]
    assert "RT throttling" in r["refused"]["sched_fifo"]
    assert set(r["requested"]) >= {"affinity", "mlockall", "sched_fifo"}
    for name in r["requested"]:  # every measure is either granted or refused with a reason
        assert (name in r["granted"]) != (name in r["refused"])


def test_busy_fraction_counts_spin_phase_and_execution():
    assert rt.busy_fraction(1_000_000, 300_000, 200_000, 150_000) == pytest.approx(0.65)
    assert rt.busy_fraction(200_000, 300_000, 50_000) == 1.0


def test_the_deadline_grid_keeps_half_a_grid_step_from_the_kernel_tick():
    """grid_start: the first deadline two periods on, g/2 past the 1 ms grid (g = gcd(h, 1 ms)),
    so no deadline of the loop falls within g/2 after a whole ms, where every HZ in use ticks."""
    from firmware_py.rt.clock import TICK_GRID_NS, grid_start

    for rate_hz in (100.0, 200.0, 1000.0, 2000.0, 5000.0, 10000.0):
        h = int(round(1e9 / rate_hz))
        g = math.gcd(h, TICK_GRID_NS)
        for after in (0, 1, 123_456_789, 10**15 + 499_999, 10**15 + 500_001):
            t0 = grid_start(after, h)
            assert after + 2 * h <= t0 < after + 2 * h + g
            after_tick = (t0 + np.arange(4000) * h) % TICK_GRID_NS % g
            assert after_tick.min() == after_tick.max() == g // 2, (rate_hz, after)
    assert grid_start(0, 1_000_000) % TICK_GRID_NS == 500_000
