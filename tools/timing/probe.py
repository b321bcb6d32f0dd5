"""The real controller node, run with its loop observed from outside:

    python -m tools.timing.probe --out PROBE.json [--rows ROWS.npy] [--alloc-ticks N] [--plant SPEC] -- NODE ARGS

runs `python -m firmware_py NODE ARGS` in this process with `loops.run_realtime` /
`loops.run_lockstep` wrapped (as `firmware_py.node` calls them; nothing in the loop changes):
around the call, the gc collections that start while the supervisor is not yet STOPPED
(gc.callbacks; the loop runs with gc frozen and disabled, so any is a regression) and, with
--alloc-ticks N, tracemalloc's traced memory at the end of the loop's tick N against the end
of its tick 2N (`node.logs.flush`, which the loop calls once at the end of every tick, is
wrapped for this node only; with --tick-cpu it also reads the thread's CPU time there): memory the loop keeps per tick shows as `kept_bytes`, and the
first ticks' one-time allocations (first frames of each id, lazy imports) are outside the
window. PROBE.json: the exit code, ticks, steps, gc collections,
allocation, the RT measures granted and the node's summary; ROWS.npy: the loop's /timing rows.

With --sleep-trace, `rt.clock.sleep_until` (which the loop binds when it starts) is replaced
by the same sleep timed at each of its steps, and ROWS.sleep.npy holds one row per call
(SLEEP_TRACE: monotonic ns): a tick late with margin still left when its spin began lost the
time inside the spin, a loop of clock reads the bare loops share, so the machine took it, not
the tick's work. It adds four clock reads and a row store (~1 us) to each tick.
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
import tracemalloc
from typing import Any

import numpy as np

LOOP: dict[str, Any] = {}


MAX_TICKS_CPU = 1 << 16
SLEEP_TRACE = np.dtype([("deadline_ns", np.int64), ("sleep_from_ns", np.int64), ("slept_ns", np.int64),
                        ("spin_from_ns", np.int64), ("wake_ns", np.int64)])
"""--sleep-trace rows: the deadline; when the sleep began; when it ended (= sleep_from_ns without a
sleep); when the spin began (after the drain `on_wake` ran, if it did); the wake-up returned"""


def traced_sleep_until(trace: np.ndarray, used: list[int]):
    """`rt.clock.sleep_until` with the time of each of its steps stored in `trace` (SLEEP_TRACE),
    `used[0]` rows so far; the same steps in the same order, so the loop's timing is the same
    but for the reads and the store."""
    from firmware_py.rt import clock

    now, sleep, cap = clock.now_ns, time.sleep, len(trace)
    deadline_f, sleep_f, slept_f, spin_f, wake_f = (trace[n] for n in SLEEP_TRACE.names)

    def sleep_until(deadline_ns: int, spin_ns: int, on_wake=None, wake_min_ns: int = 0) -> int:
        t_from = now()
        t_slept = t_spin = t_from
        remaining = deadline_ns - spin_ns - t_from
        if remaining > 0:
            sleep(remaining * 1e-9)
            t_slept = t_spin = now()
            if on_wake is not None and deadline_ns - t_slept >= wake_min_ns:
                on_wake()
                t_spin = now()
        t = now()
        while t < deadline_ns:
            t = now()
        i = used[0]
        if i < cap:
            deadline_f[i], sleep_f[i], slept_f[i], spin_f[i], wake_f[i] = deadline_ns, t_from, t_slept, t_spin, t
            used[0] = i + 1
        return t

    return sleep_until


def _observe(run, alloc_ticks: int, tick_cpu: bool):
    def observed(node) -> None:
        from firmware_py.bus import ControllerState

        collections = [0]

        def on_gc(phase: str, _info: dict) -> None:
            if phase == "start" and node.sup.state != ControllerState.STOPPED:
                collections[0] += 1

        cpu = np.zeros(MAX_TICKS_CPU, np.int64) if tick_cpu else None
        if alloc_ticks or tick_cpu:
            node.logs.flush = _sampling(node, node.logs.flush, alloc_ticks, cpu)
        gc.callbacks.append(on_gc)
        try:
            run(node)
        finally:
            gc.callbacks.remove(on_gc)
            if alloc_ticks or tick_cpu:
                del node.logs.flush
            if cpu is not None:
                LOOP["tick_cpu_ns"] = np.diff(cpu[: min(node.counters.ticks, MAX_TICKS_CPU) + 1])
            if alloc_ticks:
                if tracemalloc.is_tracing():
                    tracemalloc.stop()
                LOOP.setdefault("alloc", {"error": f"the loop ended before tick {2 * alloc_ticks}"})
            LOOP.update(ticks=node.counters.ticks, steps=node.counters.steps, gc_collections=collections[0],
                        overruns=node.counters.overruns)
            LOOP["node"] = node
            LOOP["rows"] = node.logs.recorder.rows()

    return observed


def _sampling(node, flush, n: int, cpu: np.ndarray | None):
    """`node.logs.flush` (called once at the end of every tick) that also reads tracemalloc:
    tracing from tick n // 2, read at ticks n and 2n. Tracing starts before the first reading
    so that the state the loop turns over (the link's last frames, the newest ints) is traced
    at both readings alike; what it keeps for good per tick is the difference. With `cpu`, it
    also stores the thread's CPU time at the end of each tick (differences: each tick's CPU)."""
    state = {"base": 0}
    thread_ns = time.thread_time_ns
    if cpu is not None:
        cpu[0] = thread_ns()

    def sampling_flush() -> None:
        flush()
        t = node.counters.ticks
        if cpu is not None and t < MAX_TICKS_CPU:
            cpu[t] = thread_ns()
        if not n:
            return
        if t == n // 2:
            tracemalloc.start()
        elif t == n and tracemalloc.is_tracing():
            state["base"] = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
        elif t == 2 * n and tracemalloc.is_tracing():
            cur, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            LOOP["alloc"] = {"from_tick": n, "to_tick": 2 * n, "kept_bytes": cur - state["base"],
                             "peak_bytes": peak - state["base"]}

    return sampling_flush


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        sys.stderr.write("python -m tools.timing.probe: error: give the node's arguments after --\n")
        return 2
    i = argv.index("--")
    ap = argparse.ArgumentParser(prog="python -m tools.timing.probe", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="probe JSON")
    ap.add_argument("--rows", help="the loop's /timing rows (.npy)")
    ap.add_argument("--alloc-ticks", type=int, default=0, metavar="N",
                    help="tracemalloc from the loop's tick N to tick 2N (0: off)")
    ap.add_argument("--tick-cpu", action="store_true", help="the thread's CPU time of every tick (ROWS: cpu_ns)")
    ap.add_argument("--plant", default="", help="planted regressions (tools/timing/plants.py)")
    ap.add_argument("--sleep-trace", action="store_true",
                    help="time each step of the loop's sleep (ROWS.sleep.npy: SLEEP_TRACE; needs --rows)")
    a = ap.parse_args(argv[:i])
    if a.sleep_trace and not a.rows:
        sys.stderr.write("python -m tools.timing.probe: error: --sleep-trace needs --rows\n")
        return 2
    from firmware_py import node as node_module
    from firmware_py.__main__ import main as node_main
    from tools.timing import plants

    if a.plant:
        plants.apply(plants.parse(a.plant))
    node_module.run_realtime = _observe(node_module.run_realtime, a.alloc_ticks, a.tick_cpu)
    node_module.run_lockstep = _observe(node_module.run_lockstep, a.alloc_ticks, a.tick_cpu)
    trace, used = np.zeros(MAX_TICKS_CPU if a.sleep_trace else 0, SLEEP_TRACE), [0]
    if a.sleep_trace:
        from firmware_py.rt import clock

        clock.sleep_until = traced_sleep_until(trace, used)
    code = node_main(argv[i + 1:])
    node = LOOP.pop("node", None)
    rows = LOOP.pop("rows", None)
    cpu = LOOP.pop("tick_cpu_ns", None)
    if a.rows and rows is not None:
        np.save(a.rows, rows)
        if cpu is not None:
            np.save(a.rows.removesuffix(".npy") + ".cpu.npy", cpu)
        if a.sleep_trace:
            np.save(a.rows.removesuffix(".npy") + ".sleep.npy", trace[: used[0]])
    doc = {"exit_code": code, "loop": LOOP, "planted": plants.ACTIVE,
           "rt": node.rt_info if node is not None else {},
           "summary": node.summary_doc if node is not None else {}}
    with open(a.out, "w") as f:
        json.dump(doc, f, indent=1, default=str)
    return code


if __name__ == "__main__":
    sys.exit(main())
