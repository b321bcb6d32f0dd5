"""A bare sleep-and-spin loop on absolute deadlines, in Python or in C, in a process of its
own with the real-time measures of the node (`python -m tools.timing.spin --help`).

The loop is the firmware's without the work: sleep to d_k - spin (`rt.clock.sleep_until`, the
firmware's own function; in C clock_nanosleep to the absolute time), spin to d_k, lateness =
wake - d_k, deadlines already passed skipped and counted. The RT measures are
`rt.sched.apply_rt` with the node's arguments for the rate, so the OS grants both the same.
Writes the /timing rows (deadline, lateness, skipped) as an .npy of `logs.topics.TIMING`'s
dtype, so `logs.stats.timing_summary` computes the same figures as for the firmware.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import sys

import numpy as np

from firmware_py.logs.topics import TIMING
from firmware_py.rt import clock, sched
from tools.timing.native import declare


def python_loop(rate_hz: float, ticks: int, spin_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(deadline, lateness, skipped) ns arrays of `ticks` ticks of the bare Python loop."""
    h = int(round(1e9 / rate_hz))
    dl, late, skip = (np.zeros(ticks, np.int64) for _ in range(3))
    sleep_until, now = clock.sleep_until, clock.now_ns
    t0 = clock.grid_start(now(), h)  # the firmware's grid (rt/clock.py)
    k = 0
    for i in range(ticks):
        d = t0 + k * h
        t = sleep_until(d, spin_ns)
        dl[i], late[i] = d, t - d
        k += 1
        if t >= t0 + k * h:
            kn = (t - t0) // h + 1
            skip[i] = kn - k
            k = kn
    return dl, late, skip


def c_loop(lib_path: str, rate_hz: float, ticks: int, spin_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same loop in C (tools/timing/native.py `spin_loop`), its first deadline on the
    firmware's grid (CLOCK_MONOTONIC is `time.monotonic_ns`'s clock)."""
    lib = declare(ctypes.CDLL(lib_path))
    dl, late, skip = (np.zeros(ticks, np.int64) for _ in range(3))
    t0 = clock.grid_start(clock.now_ns(), int(round(1e9 / rate_hz)))
    lib.spin_loop(rate_hz, ticks, spin_ns, t0, dl.ctypes.data, late.ctypes.data, skip.ctypes.data)
    return dl, late, skip


def rows_of(dl: np.ndarray, late: np.ndarray, skip: np.ndarray) -> np.ndarray:
    """/timing rows of a bare loop: no work, so exec, io and the measurement fields are 0/-1."""
    rows = np.zeros(len(dl), TIMING.dtype)
    rows["deadline_ns"], rows["t_ns"], rows["lateness_ns"], rows["overrun"] = dl, dl + late, late, skip
    rows["meas_age_ns"] = -1
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.timing.spin", description=__doc__.splitlines()[0])
    ap.add_argument("--lang", choices=("python", "c"), required=True)
    ap.add_argument("--lib", help="the compiled C reference (for --lang c)")
    ap.add_argument("--rate", type=float, required=True, help="Hz")
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--spin-us", type=float, required=True, help="spin margin before each deadline, us")
    ap.add_argument("--phase-us", type=float, default=0.0, help="the node's sync window at this rate (for apply_rt)")
    ap.add_argument("--rt", default="auto", choices=("auto", "off"))
    ap.add_argument("--rt-skip", default="", help="comma-separated RT measures not to apply")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin to (as the node's --cpu)")
    ap.add_argument("--out", required=True, help=".npy of /timing rows")
    a = ap.parse_args(argv)
    if a.lang == "c" and not a.lib:
        ap.error("--lang c needs --lib")
    h_ns, spin_ns = int(round(1e9 / a.rate)), int(a.spin_us * 1e3)
    skip = tuple(s for s in a.rt_skip.split(",") if s)
    rt = sched.apply_rt(a.rt, cpu=a.cpu, period_ns=h_ns, spin_ns=spin_ns, phase_ns=int(a.phase_us * 1e3), skip=skip)
    ticks = max(1, int(a.seconds * a.rate))
    if a.lang == "python":
        res = python_loop(a.rate, ticks, spin_ns)
    else:
        res = c_loop(a.lib, a.rate, ticks, spin_ns)
    sched.drop_rt()
    np.save(a.out, rows_of(*res))
    sys.stdout.write(json.dumps({"rt": rt}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
