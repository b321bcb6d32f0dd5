"""bench.json's layout ("dsmc-bench/1"): every figure declared once, with its unit and how
`dsmc bench --check` compares it. README "Benchmarks and the timing check" lists the same
keys (a test checks the two agree).

A figure's key is its path in bench.json joined by dots, e.g. `kernel.aem-dsmc/sign.step_ns.p50`
(percentiles are {p50, p99, p999, max, mean, n}, `logs.stats.percentiles`). How each compares:

    lower    a time (smaller is better): regression when (now / cal_now) / (base / cal_base)
             exceeds 1 + tolerance, cal the run's calibration workload named by `norm`
    higher   a throughput: the same with the ratio inverted
    count    compared exactly (allocations, gc collections, overruns at the generous rate)
    info     recorded, not compared (the context of a run: references, configuration, tails
             too noisy on this machine to judge; README says which and why)

A figure marked `held` is judged only where the loop held its rate (`held_problem`): on this
VM a tick costs 2-3x more when the loop idles before it than when it runs late, back to back
(10 kHz: an undisturbed tick 21.6 us in a loaded sitting whose loop skipped 69 % of its
deadlines, 34-43 us in a quiet one that skipped 26-42 %), so at a rate the loop does not hold
the figure measures the host's regime, not the code. `held="baseline"` (the tick's work): the
baseline must have held it; a run that then does not is still judged, since its ticks, back to
back, can only be cheaper unless the code is slower (a tick made 900 us slower at 1 kHz loses
the rate and must not escape the check that way). `held="both"` (lateness): both runs must have
held it, a loaded host's lateness being the host's. The skipped share itself
(`overrun_pct`) is recorded, not judged: where the loop holds its rate it is a handful of
deadlines (0-0.3 % of 2000-4000), too few for a ratio; overruns are counted exactly at the
generous rate instead.
"""
from __future__ import annotations

import fnmatch
import os
import platform
import sys
from dataclasses import dataclass

import numpy as np

from tools.verdict import OVERRUN_PCT_MAX

SCHEMA = "dsmc-bench/1"
HELD_OVERRUN_PCT = OVERRUN_PCT_MAX
"""a loop holds its rate when it skips at most this share of its deadlines (%): the share a
HIL session's verdict calls a starved loop beyond"""

HELD_BY = "loop.*.firmware.overrun_pct"
"""the figure `held` goes by, `*` the rate (an info figure: merged as the held figures are)"""


@dataclass(frozen=True)
class Figure:
    pattern: str
    compare: str  # lower | higher | count | info
    unit: str
    norm: str = "none"  # the calibration workload it is divided by: numpy | python | none
    doc: str = ""
    held: str = ""  # "baseline" | "both": judged only where the loop held the figure's rate in them (module doc)


FIGURES: tuple[Figure, ...] = (
    Figure("calibration.python_ns.p50", "info", "ns", doc="fixed pure-Python unit of work (calibration.py)"),
    Figure("calibration.numpy_ns.p50", "info", "ns", doc="fixed small-array numpy unit of work"),
    Figure("kernel.*/*.step_ns.p50", "lower", "ns", "numpy", "median per-step time over blocks of 400 steps"),
    Figure("kernel.*/*.step_per_calibration", "lower", "x", doc="step time / its block's own calibration (MixedUnit)"),
    Figure("kernel.*/*.alloc_bytes_per_step", "count", "B", doc="retained per step + transient peak (tracemalloc)"),
    Figure("kernel.*/*.ratio_to_c", "info", "x", doc="our step / the same step in C"),
    Figure("kernel.*/*.ratio_to_numpy_allocating", "info", "x", doc="plain allocating numpy step / ours"),
    Figure("kernel.reference.*.step_ns.p50", "info", "ns", doc="the references' own step"),
    Figure("loop.*.spin_*", "info", "", doc="the references: the machine's floor, not our code"),
    Figure("loop.*.firmware.without.*", "info", "", doc="the RT ablation: context"),
    Figure("loop.*.firmware.exec_us.p50", "lower", "us", "python", "the tick's work (the sync window excluded): the "
           "typical tick pays for the host's slow phases as the calibration taken while the loop suite ran does (14 "
           "runs at 1 kHz: P90/P10 61 % raw, 40 % over it)", held="baseline"),
    Figure("loop.*.firmware.exec_us.p99", "lower", "us", "python", "the tick's work, tail: a run that loses its rate "
           "has its stalls in it, so both runs must have held it", held="both"),
    Figure("loop.*.firmware.exec_floor_us", "lower", "us", doc="the work of a tick with a step, 5th percentile: its "
           "cost undisturbed, which a slow phase of the host hardly moves (14 runs at 1 kHz: P90/P10 27 % raw, 41 % "
           "over the calibration): not normalised", held="baseline"),
    Figure("loop.*.firmware.lateness_us.p50", "lower", "us", doc="wake-up lateness (scheduling: not normalised)",
           held="both"),
    Figure("loop.*.firmware.lateness_us.p99", "lower", "us", held="both"),
    Figure("loop.*.firmware.lateness_us.p999", "lower", "us", held="both"),
    Figure(HELD_BY, "info", "%", doc="deadlines skipped: what `held` is judged by (module doc)"),
    Figure("loop.200.firmware.overruns_own", "count", "deadlines", doc="overruns of the loop's own making at 200 Hz"),
    Figure("loop.200.firmware.overruns", "info", "deadlines", doc="all overruns at 200 Hz (the host's too)"),
    Figure("loop.200.firmware.gc_collections", "count", "collections", doc="gc collections inside the loop"),
    Figure("loop.200.firmware.alloc_objects_per_tick", "count", "objects", doc="objects the loop keeps per tick"),
    Figure("plant.*_ns*", "lower", "ns", "numpy"),
    Figure("codec.*", "lower", "us", "python"),
    Figure("link.*.p50", "lower", "us", "python"),
    Figure("log.write_median_ns", "lower", "ns", "numpy"),
    Figure("log.logger_cpu_us_per_msg", "lower", "us", "python"),
    Figure("study.simulation_s", "lower", "s", "numpy"),
    Figure("gains.*.seconds", "lower", "s", "python", "wall time of a search (paper c1, bound objective)"),
    Figure("gains.*.sdps", "count", "SDPs", doc="SDPs a search solves (deterministic)"),
    Figure("lockstep.sim_s_per_wall_s", "higher", "s/s", "python", "simulated seconds per wall second"),
    Figure("hil.*.overrun_pct", "lower", "%"),
    Figure("hil.*.lateness_us.p99", "lower", "us"),
    Figure("hil.*.exec_us.p50", "lower", "us", "python"),
    Figure("hil.*.rtt_us.p50", "lower", "us", "python"),
    Figure("campaign.scenario_seconds_per_wall_second", "higher", "s/s", "numpy"),
    Figure("mavlink.after_tick_ns", "lower", "ns", "python", "the loop's MAVLink call on a hand-off tick"),
    Figure("mavlink.publish_and_pending_ns", "lower", "ns", "python", "the bare hand-off: one row, one look"),
    Figure("mavlink.*", "info", "", doc="per-tick averages at 1 and 5 kHz, the modulo test, steal, settings"),
    Figure("gainfuzz.failure_count", "count", "files", doc="mutated files accepted with another behaviour, or a "
           "traceback (0)"),
    Figure("gainfuzz.*", "info", "", doc="counts per category and loader, the settings"),
)


def flatten(doc: dict, prefix: str = "") -> dict[str, object]:
    """{"a": {"b": 1}} -> {"a.b": 1}; lists and strings stay leaves."""
    out: dict[str, object] = {}
    for k, v in doc.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def figure_of(key: str) -> Figure | None:
    """The declaration a flattened key falls under (the first match), or None."""
    for f in FIGURES:
        if fnmatch.fnmatchcase(key, f.pattern):
            return f
    return None


def compared(doc: dict, suites: list[str]) -> dict[str, tuple[Figure, float]]:
    """Every numeric figure of `suites` that the schema compares (not info): key -> (figure, value)."""
    out: dict[str, tuple[Figure, float]] = {}
    for s in suites:
        for k, v in flatten({s: doc.get(s, {})}).items():
            f = figure_of(k)
            if f is None or f.compare == "info" or isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            out[k] = (f, v)
    return out


def value_at(doc: dict, key: str) -> object:
    """A flattened key's value in a nested doc (`flatten`'s inverse for one key), or None."""
    node: object = doc
    for part in key.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def held_problem(doc: dict, key: str) -> str | None:
    """Why the loop of a `held` figure's rate did not hold it in the run `doc` (it skipped more
    than HELD_OVERRUN_PCT % of its deadlines, or has no overrun figure), or None."""
    rate = key.split(".")[1]
    by = HELD_BY.replace("*", rate, 1)
    pct = value_at(doc, by)
    if not isinstance(pct, (int, float)) or isinstance(pct, bool):
        return f"no {by}"
    if pct > HELD_OVERRUN_PCT:
        return f"the {rate} Hz loop skipped {pct:.3g} % of its deadlines (held: <= {HELD_OVERRUN_PCT:g} %)"
    return None


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


HOST_FIGURES = ("steal_pct", "busy_pct", "loadavg_1min")
"""what a run records of the host it shared (`usage.host_figures`), beside every figure it judges"""


def machine(host: dict | None = None) -> dict:
    """What ran the bench: CPU, cores, Python, numpy, kernel, and (given `usage.host_figures`
    of the run) the CPU steal and load during it."""
    out = {"cpu_model": cpu_model(), "cores": os.cpu_count(), "python": sys.version.split()[0],
           "implementation": platform.python_implementation(), "numpy": np.__version__,
           "kernel": platform.release(), "platform": platform.platform()}
    if host:
        out.update({k: host[k] for k in HOST_FIGURES if k in host})
    return out
