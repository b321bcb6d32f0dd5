"""Planted regressions: the proof that each timing check bites (tests/test_timing.py).

A plant is a monkeypatch applied in-process at start by a test-only wrapper (`planted.py` for
`dsmc bench`, `probe.py --plant` for a node): nothing in the firmware's hot path knows of it.

    kernel_slowdown=F   every kernel step costs F times as much (extra interpreter work after
                        the step, sized at apply time against the unplanted step: `measured`)
    kernel_alloc=1      every kernel step allocates a temporary (a forgotten `out=`)
    tick_busy_us=X      every control step of the loop busy-waits X us first
    tick_gc=1           every control step of the loop runs gc.collect()
    tick_alloc=1        every control step of the loop keeps a new object (a leak)
"""
from __future__ import annotations

import gc
import itertools
import statistics
import time

import numpy as np

KINDS = {"kernel_slowdown": float, "kernel_alloc": int, "tick_busy_us": float, "tick_gc": int, "tick_alloc": int}
ACTIVE: dict = {}
"""what `apply` planted in this process (recorded in bench.json's `planted`)"""
KEPT: list = []


def parse(spec: str) -> dict:
    """"name=value,..." -> {name: value}. :raises ValueError: naming a bad entry."""
    out: dict = {}
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        name, _, val = part.partition("=")
        if name not in KINDS:
            raise ValueError(f"plant {name!r}: valid: {', '.join(KINDS)}")
        try:
            out[name] = KINDS[name](val or "1")
        except ValueError:
            raise ValueError(f"plant {name}={val!r}: not a number") from None
    return out


def spec_text(plants: dict) -> str:
    return ",".join(f"{k}={v:g}" for k, v in plants.items())


def apply(plants: dict, patch=setattr) -> dict:
    """Apply the plants to this process (once); returns `ACTIVE`. `patch(obj, name, value)`
    sets each patched attribute (pytest's `monkeypatch.setattr` undoes them after a test)."""
    from firmware_py.kernels import SampledKernel
    from firmware_py.loops import ControlStep

    if ACTIVE:
        raise RuntimeError("plants are already applied in this process")
    if "kernel_slowdown" in plants or "kernel_alloc" in plants:
        ACTIVE.update(_plant_kernel(SampledKernel, plants.get("kernel_slowdown", 1.0), bool(plants.get("kernel_alloc")),
                                    patch))
    tick = {k: v for k, v in plants.items() if k.startswith("tick_")}
    if tick:
        _plant_tick(ControlStep, tick, patch)
        ACTIVE.update(tick)
    return ACTIVE


def _burn(n: int) -> None:
    i = n  # n <= 256: the small-int cache, so the loop allocates nothing
    while i:
        i -= 1
        j = 2
        while j:
            j -= 1


def _plant_kernel(cls, factor: float, alloc: bool, patch) -> dict:
    orig = cls.step  # step_predicted steps through it too
    extra = [0]

    def planted(self, y):
        r = orig(self, y)
        _burn(extra[0])
        if alloc:
            np.add(self.u, 0.0)  # the result is a fresh array: the forgotten out=
        return r

    out: dict = {}
    if alloc:
        out["kernel_alloc"] = 1
    patch(cls, "step", planted)
    if factor != 1.0:
        base, t0, t32 = _step_ns(cls, [(orig, 0), (planted, 0), (planted, 32)], extra)
        per = (t32 - t0) / 32
        n = max(0, min(256, round(((factor - 1.0) * base - (t0 - base)) / per)))
        base, now = _step_ns(cls, [(orig, 0), (planted, n)], extra)
        n = max(0, min(256, n + round((factor * base - now) / per)))  # one correction, measured again
        base, now = _step_ns(cls, [(orig, 0), (planted, n)], extra)
        extra[0] = n
        out["kernel_slowdown"] = {"requested": factor, "burn_iterations": extra[0], "measured": round(now / base, 3)}
    return out


def _step_ns(cls, variants: list, extra: list, reps: int = 41) -> list[float]:
    """Median ns of the proposed kernel's step for each (advance, burn iterations), timed in
    interleaved blocks (a slow phase of the host hits them alike)."""
    from tools.timing.kernel_suite import Y, kernel_for

    saved = cls.step
    k = kernel_for("aem-dsmc", "sign")
    times: list[list[float]] = [[] for _ in variants]
    try:
        for _ in range(reps):
            for i, (advance, n) in enumerate(variants):
                cls.step, extra[0] = advance, n
                step = k.step
                t0 = time.perf_counter_ns()
                for _ in itertools.repeat(None, 200):
                    step(Y)
                times[i].append((time.perf_counter_ns() - t0) / 200)
        return [statistics.median(t) for t in times]
    finally:
        cls.step = saved


def _plant_tick(cls, tick: dict, patch) -> None:
    orig = cls.__call__
    busy_ns = int(tick.get("tick_busy_us", 0.0) * 1e3)
    collect, leak = bool(tick.get("tick_gc")), bool(tick.get("tick_alloc"))
    now = time.monotonic_ns

    def planted(self, t_k, predicted):
        if busy_ns:
            end = now() + busy_ns
            while now() < end:
                pass
        if collect:
            gc.collect()
        if leak:
            KEPT.append(t_k * 1.0001)
        return orig(self, t_k, predicted)

    patch(cls, "__call__", planted)
