"""Absolute deadlines on the monotonic nanosecond clock: sleep to a margin, then spin.

Why both: on this VM `time.sleep` wakes 86-162 us late (50 us timer slack, more under load),
so a loop that only sleeps has a lateness floor of ~100 us; a loop that only spins burns the
whole core and, under SCHED_FIFO, trips the kernel's RT throttling (~50 ms stalls each
second). Sleeping to `spin_ns` before the deadline and spinning the rest gives the spin
loop's lateness at the cost of `spin_ns` of CPU per period.

All times are integers in ns of `time.monotonic_ns()`; lateness = wake-up time minus the
absolute deadline (never relative to the previous tick, so errors do not accumulate).

Why the deadline grid has a fixed phase (`grid_start`): the kernel's periodic tick (250 Hz on
this VM's kernel, `CONFIG_HZ=250`) fires on whole multiples of its period of this clock, and
its interrupt takes ~30 us here with a Python loop spinning. A loop whose deadlines fall just
after a tick has that interrupt in its spin, right before the deadline: in 1 s turns at 1 kHz
with the first deadline 2-10 us after a 4 ms boundary, 225-550 of 1000 ticks were 2-43 us
late (p99 6-43 us); with it 500 us after, 0-2 (p99 0.14-0.16 us) (AMD EPYC host, 2026-12-24,
`sleep_until` at 250 us of spin, SCHED_FIFO on core 0). Every HZ in use (100, 250, 1000) ticks
on the 1 ms grid, so deadlines half a grid step away from it never meet a tick.
"""

from __future__ import annotations

import math
import time

import numpy as np

now_ns = time.monotonic_ns

__all__ = ["now_ns", "sleep_until", "grid_start", "measure_spin_baseline", "TICK_GRID_NS"]

TICK_GRID_NS = 1_000_000
"""the grid the kernel's tick falls on for every HZ in use (100, 250, 1000): 1 ms"""


def grid_start(after_ns: int, h_ns: int) -> int:
    """The first deadline of a loop of period `h_ns`: the first time at least two periods after
    `after_ns` that lies g/2 past the grid, g = gcd(h_ns, 1 ms). Every later deadline t0 + k h
    then lies at least g/2 from the grid (500 us at 1 kHz, 250 at 2 kHz, 50 at 10 kHz), so the
    kernel's tick lands in a tick's work or sleep, never in its spin (module doc: why)."""
    g = math.gcd(h_ns, TICK_GRID_NS)
    t = after_ns + 2 * h_ns
    return t + (g // 2 - t) % g


def sleep_until(deadline_ns: int, spin_ns: int, on_wake=None, wake_min_ns: int = 0) -> int:
    """Sleep until `spin_ns` before `deadline_ns`, then spin to it; returns the wake-up time
    (monotonic ns, >= deadline_ns). `spin_ns` 0 means sleep only (the wake-up is then as late
    as the OS makes it, and the deadline may have passed by more than the timer slack).
    `on_wake()`, if given, runs once when the sleep ends, before the spin (the node drains the
    bus there: after a sleep the vCPU's first socket calls are slow on this VM), and only if
    the sleep left at least `wake_min_ns` before the deadline: a sleep that overslept into
    the margin goes straight to the spin, so that the work before it cannot make it late."""
    clock = now_ns
    remaining = deadline_ns - spin_ns - clock()
    if remaining > 0:
        time.sleep(remaining * 1e-9)
        if on_wake is not None and deadline_ns - clock() >= wake_min_ns:
            on_wake()
    t = clock()
    while t < deadline_ns:
        t = clock()
    return t


def measure_spin_baseline(rate_hz: float, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """A bare spin loop on absolute deadlines at `rate_hz`: (deadlines, wake-up lateness), ns,
    int64 arrays of `ticks`. The floor a Python loop on this machine can reach right now,
    against which the node's lateness is judged in the same run. Missed deadlines are
    skipped, as in the node.

    :raises ValueError: if rate_hz <= 0 or ticks < 1.
    """
    if not rate_hz > 0 or ticks < 1:
        raise ValueError(f"measure_spin_baseline: rate_hz {rate_hz} must be > 0 and ticks {ticks} >= 1")
    h = int(round(1e9 / rate_hz))
    late = np.zeros(int(ticks), np.int64)
    deadlines = np.zeros(int(ticks), np.int64)
    clock = now_ns
    t0 = clock() + h
    k = 0
    for i in range(int(ticks)):
        d = t0 + k * h
        t = clock()
        while t < d:
            t = clock()
        late[i] = t - d
        deadlines[i] = d
        k += 1
        if t >= t0 + k * h:  # stalled past the next deadline: skip, never catch up
            k = (t - t0) // h + 1
    return deadlines, late
