"""The calibration workload: a fixed amount of CPU work, pure Python and numpy, timed in blocks
throughout a bench run, by which `dsmc bench --check` normalises every CPU-bound figure.

Why: on a shared VM the same code runs 10-40 % slower when a neighbour is busy (CPU steal,
shared caches, a slower clock). A figure divided by the same run's calibration cancels that;
a change of our code does not cancel. Two workloads, because the kernel and the loop are
dominated by different things: `numpy_ns` is small-array ufunc dispatch (what a kernel step
is made of), `python_ns` the interpreter's own bytecode (what a loop tick is made of).
The workloads are fixed: changing them invalidates every baseline (the schema's version).
"""
from __future__ import annotations

import os
import time

import numpy as np

from firmware_py.logs.stats import percentiles

PY_UNITS_PER_BLOCK = 40
NP_UNITS_PER_BLOCK = 200


def python_unit() -> float:
    """A fixed piece of interpreter work: float arithmetic, a branch, a list and a dict."""
    x, acc, d, lst = 0.5, 0.0, {}, []
    for i in range(100):
        x = x * 1.000001 + 0.25
        if i & 1:
            acc += x
        lst.append(i)
        d[i & 7] = x
    return acc + len(lst) + len(d)


class NumpyUnit:
    """A fixed piece of numpy dispatch: the kernel's kind of calls on arrays of its sizes."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.M = rng.standard_normal((7, 8))
        self.w = rng.standard_normal(8)
        self.o = np.zeros(7)
        self.a, self.b, self.c = rng.standard_normal(6), rng.standard_normal(6), np.zeros(6)

    def __call__(self) -> None:
        np.dot(self.M, self.w, out=self.o)
        np.add(self.a, self.b, out=self.c)
        np.subtract(self.c, self.a, out=self.b)
        np.multiply(self.b, self.a, out=self.c)


def short_python() -> float:
    """A short piece of interpreter work (float arithmetic and a branch), ~0.5 us."""
    x, acc = 0.5, 0.0
    for i in range(12):
        x = x * 1.000001 + 0.25
        if i & 1:
            acc += x
    return acc


class MixedUnit:
    """The numpy unit and a short piece of interpreter work: the mix a kernel step is made of
    (about two thirds numpy dispatch, one third bytecode). A kernel block divided by this,
    timed right before it, moved 5 % between runs where divided by the numpy unit alone it
    moved 14 % and undivided 2.1x (six runs on this VM, tools/timing/kernel_suite.py)."""

    def __init__(self, np_unit: NumpyUnit) -> None:
        self._np = np_unit

    def __call__(self) -> None:
        self._np()
        short_python()


class Calibration:
    """Collects calibration blocks during a run (`block()` anywhere, cheap: ~1 ms each)."""

    def __init__(self) -> None:
        self._np = NumpyUnit()
        self.mixed_unit = MixedUnit(self._np)
        """for a suite that pairs its blocks with their own calibration (the kernel's)"""
        self.python_ns: list[float] = []
        self.numpy_ns: list[float] = []
        self.suite = ""
        """the suite the next blocks belong to (`by_suite`: each suite is judged against the
        calibration taken while it ran, whatever else the run measured)"""
        self._by_suite: dict[str, tuple[list[float], list[float]]] = {}
        self.cpu: int | None = None
        """the core the next blocks run on (None: wherever the process is). On this VM each
        vCPU switches on its own between two speeds 1.5x apart, for 0.2 s to minutes at a
        time (2026-12-23: the python unit 24 / 36 us on core 0 and 1 alternately, 4000
        blocks), so a suite whose figures come from a pinned loop is calibrated on its core"""

    def block(self, n: int = 1) -> None:
        """Time `n` blocks of each workload (ns per unit), on `self.cpu` if set."""
        before = os.sched_getaffinity(0) if self.cpu is not None else None
        if before is not None and self.cpu in before:
            os.sched_setaffinity(0, {self.cpu})
        try:
            self._blocks(n)
        finally:
            if before is not None:
                os.sched_setaffinity(0, before)

    def _blocks(self, n: int) -> None:
        pc = time.perf_counter_ns
        npu = self._np
        for _ in range(n):
            t0 = pc()
            for _ in range(PY_UNITS_PER_BLOCK):
                python_unit()
            t1 = pc()
            for _ in range(NP_UNITS_PER_BLOCK):
                npu()
            t2 = pc()
            self.python_ns.append((t1 - t0) / PY_UNITS_PER_BLOCK)
            self.numpy_ns.append((t2 - t1) / NP_UNITS_PER_BLOCK)
            if self.suite:
                py, nu = self._by_suite.setdefault(self.suite, ([], []))
                py.append(self.python_ns[-1])
                nu.append(self.numpy_ns[-1])

    def figures(self) -> dict:
        """The suite's figures: ns per unit of each workload over its blocks."""
        return {"python_ns": percentiles(self.python_ns), "numpy_ns": percentiles(self.numpy_ns),
                "units_per_block": {"python": PY_UNITS_PER_BLOCK, "numpy": NP_UNITS_PER_BLOCK},
                "by_suite": {s: {"python_ns": percentiles(py), "numpy_ns": percentiles(nu)}
                             for s, (py, nu) in self._by_suite.items()}}
