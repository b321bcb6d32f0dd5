"""The timing regression checks (`pytest -m timing`), and the proof that each one bites.

None asserts a wall-clock number: each compares two measurements of the same test (our kernel
against an allocating reference, timed in interleaved blocks), or counts (bytes allocated,
objects kept, gc collections, overruns at a generous 200 Hz). Each check runs on the real code
and then on the same code with a regression planted (tools/timing/plants.py: a monkeypatch
applied by a test-only wrapper; nothing in the firmware knows of it), in the same test: the
unmodified code passes and the planted one fails.
"""
from __future__ import annotations

import itertools
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tools.timing import kernel_suite, loop_suite, plants
from tools.timing.kernel_suite import Y, AllocatingReference, alloc_bytes_per_step, kernel_for

pytestmark = pytest.mark.timing
ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


@pytest.fixture
def plant(monkeypatch):
    """plant("kernel_alloc=1"): plant into this process until the test ends."""
    monkeypatch.setattr(plants, "ACTIVE", {})

    def apply(spec: str) -> dict:
        return plants.apply(plants.parse(spec), patch=monkeypatch.setattr)

    return apply


# --------------------------------------------------------------------------- the kernel
@pytest.mark.parametrize("method, law", kernel_suite.cases())
def test_every_kernel_step_allocates_nothing(method, law):
    k = kernel_for(method, law)
    assert alloc_bytes_per_step(k.step, Y) == 0


def test_the_kernel_allocation_check_fails_on_a_planted_allocation(plant):
    k = kernel_for("aem-dsmc", "sign")
    assert alloc_bytes_per_step(k.step, Y) == 0
    plant("kernel_alloc=1")
    assert alloc_bytes_per_step(k.step, Y) >= 8  # one float64 of data, at least


def speedup_over_reference(method: str, law: str, rounds: int = 120, block: int = 200) -> float:
    """Median step time of the allocating reference over ours, in interleaved blocks."""
    k, ref = kernel_for(method, law), AllocatingReference(kernel_for(method, law))
    ours, theirs = [], []
    pc = time.perf_counter_ns
    for _ in range(rounds):
        t0 = pc()
        for _ in itertools.repeat(None, block):
            k.step(Y)
        t1 = pc()
        for _ in itertools.repeat(None, block):
            ref.step(Y)
        t2 = pc()
        ours.append(t1 - t0)
        theirs.append(t2 - t1)
    return statistics.median(theirs) / statistics.median(ours)


@pytest.mark.parametrize("law", ["sign", "projected"])
def test_the_proposed_kernel_is_at_least_1_5x_faster_than_an_allocating_numpy_step(law):
    assert speedup_over_reference("aem-dsmc", law) >= 1.5


def test_the_speed_check_fails_on_a_planted_3x_slower_kernel(plant):
    assert speedup_over_reference("aem-dsmc", "sign") >= 1.5
    applied = plant("kernel_slowdown=3")
    assert applied["kernel_slowdown"]["measured"] > 2.0  # the plant is what it says
    assert speedup_over_reference("aem-dsmc", "sign") < 1.5


def test_without_a_c_compiler_the_c_figures_are_skipped_with_the_reason(monkeypatch):
    from tools.timing.native import compile_native

    monkeypatch.setenv("CC", "/nonexistent/cc")
    why = compile_native()
    assert "no C compiler" in why
    from tools.timing.calibration import Calibration

    doc = kernel_suite.run(Calibration(), why, rounds=2)
    assert doc["reference"]["c"] == {"skipped": why}
    assert "ratio_to_c" not in doc["aem-dsmc/sign"] and doc["aem-dsmc/sign"]["step_ns"]["n"] == 2


def test_the_c_reference_is_the_same_step():
    from tools.timing.native import CKernel, Native, compile_native

    native = compile_native()
    if not isinstance(native, Native):
        pytest.skip(native)
    try:
        for method, law in kernel_suite.cases():
            ours, theirs = kernel_for(method, law), kernel_for(method, law)
            ck = CKernel(native, theirs)
            for i in range(300):
                y = np.array([0.01 * np.sin(0.09 * i), 0.02 * np.cos(0.05 * i)])
                assert abs(ours.step(y).item(0) - ck.step(y)) <= 1e-12, (method, law, i)
            ck.close()
    finally:
        native.close()


# --------------------------------------------------------------------------- the real loop
def generous(tmp_path: Path, plant_spec: str = "") -> dict:
    """The real node at 200 Hz for 2 s against the scripted drive (loop_suite.generous_counts:
    tracemalloc from tick 133 to 266, gc collections inside the loop, overruns)."""
    return loop_suite.generous_counts(tmp_path, tmp_path, 2.0, plant=plant_spec)


@pytest.mark.integration
def test_the_real_loop_keeps_nothing_per_tick_collects_no_garbage_and_never_overruns_at_200_hz(tmp_path):
    """Overruns of the loop's own making: in a tick that had the CPU for more than half a
    period (the thread's CPU time per tick), so another session's RT loop on the core or RT
    throttling is not held against it. This VM's host has also stalled a vCPU for 25 ms in a
    way the guest counts as the thread's CPU time (once, while other sessions loaded it): a
    regression overruns in every session, such a stall in one, so up to three sessions are run
    for the overruns; memory and gc must hold in every one."""
    for _ in range(3):
        c = generous(tmp_path)
        assert c.get("alloc_error") is None and c["alloc_window_ticks"] == 133
        assert c["alloc_objects_per_tick"] == 0
        assert c["alloc_kept_bytes"] < loop_suite.MIN_OBJECT_BYTES * c["alloc_window_ticks"]
        assert c["gc_collections"] == 0
        if c["overruns_own"] == 0:
            break
    assert c["overruns_own"] == 0 and c["ticks"] + c["overruns"] >= 400
    # the same checks on the same loop with a leak, a gc.collect, then a 6 ms tick, planted
    leak = generous(tmp_path, "tick_alloc=1")
    assert leak["alloc_objects_per_tick"] >= 1
    assert leak["gc_collections"] == 0
    collect = generous(tmp_path, "tick_gc=1")
    assert collect["gc_collections"] >= collect["alloc_window_ticks"]
    assert collect["alloc_objects_per_tick"] == 0
    long_tick = generous(tmp_path, "tick_busy_us=6000")
    assert long_tick["overruns_own"] >= 100


def test_the_probe_observes_the_loop_the_node_runs():
    """The probe wraps the functions the node calls, not copies: if loops or node move them,
    this fails before any count is trusted."""
    from firmware_py import loops, node

    assert node.run_realtime is loops.run_realtime and node.run_lockstep is loops.run_lockstep
    assert callable(loops.ControlStep.__call__)


def test_the_loop_suites_calibration_runs_on_the_core_its_loops_run_on(monkeypatch):
    """Each vCPU of this VM has its own slow phases, so the calibration a loop figure is divided
    by is timed on the loop's core, and the process's affinity is given back afterwards."""
    import os

    from tools.timing.calibration import Calibration

    allowed = os.sched_getaffinity(0)
    if loop_suite.BENCH_CPU not in allowed or len(allowed) < 2:
        pytest.skip(f"needs core {loop_suite.BENCH_CPU} and another: this process may use {sorted(allowed)}")
    cal = Calibration()
    seen: list[set[int]] = []
    real = cal._blocks
    monkeypatch.setattr(cal, "_blocks", lambda n: (seen.append(os.sched_getaffinity(0)), real(n)))
    cal.block()
    cal.cpu = loop_suite.BENCH_CPU
    cal.block(2)
    assert seen == [allowed, {loop_suite.BENCH_CPU}]
    assert os.sched_getaffinity(0) == allowed and len(cal.python_ns) == 3


@pytest.mark.integration
def test_the_bare_loops_run_on_the_core_the_firmware_loop_runs_on(tmp_path):
    """The firmware loop over each bare loop is a ratio of two tails: both from the same core
    (core 0 takes the kernel's housekeeping, the other core does not), and on the same deadline
    grid (where the kernel's tick falls against it decides a turn's tail)."""
    from tools.timing.native import compile_native

    for lang in ("python", "c"):
        native = compile_native() if lang == "c" else "not needed"
        got = loop_suite.run_spin(lang, 1000.0, 0.05, 300.0, 200.0, tmp_path, f"core-{lang}", native)
        if not isinstance(native, str):
            native.close()
        if "skipped" in got.get("error", ""):
            continue
        assert "error" not in got, got
        assert got["rt"]["granted"].get("affinity") == [loop_suite.BENCH_CPU], got["rt"]
        # and on the firmware's deadline grid: 500 us past a whole ms at 1 kHz (rt/clock.py)
        assert set((got["rows"]["deadline_ns"] % 1_000_000).tolist()) == {500_000}, lang


@pytest.mark.integration
def test_the_loop_suite_keeps_every_turn_with_the_firmware_loops_own_sleep_traced(tmp_path):
    """`--loop-keep-turns`: the rows of every turn stay, and the firmware's trace is of the
    loop's own sleep (the function the loop binds, replaced in the node's process): one row per
    tick, its deadline and wake-up the /timing row's, its steps in order."""
    from tools.timing.calibration import Calibration

    res = loop_suite.run(tmp_path, Calibration(), "no C loop in this test", rates=(1000.0,), seconds=0.4,
                         rounds=1, variants="auto", generous_s=0.5, keep_turns=True)
    kept = tmp_path / "loop" / "turns"
    assert res["config"]["turns_kept"] == str(kept)
    assert (kept / "1000-auto-spin_python-0.npy").exists() and (kept / "generous.rows.npy").exists()
    rows = np.load(kept / "1000-auto-firmware-0.rows.npy")
    trace = np.load(kept / "1000-auto-firmware-0.rows.sleep.npy")
    assert len(rows) >= 300 and len(trace) == len(rows)
    assert np.array_equal(trace["deadline_ns"], rows["deadline_ns"])
    assert np.array_equal(trace["wake_ns"] - trace["deadline_ns"], rows["lateness_ns"])
    steps = [trace[n] for n in ("sleep_from_ns", "slept_ns", "spin_from_ns", "wake_ns")]
    assert all((a <= b).all() for a, b in zip(steps, steps[1:]))
    assert (trace["wake_ns"] >= trace["deadline_ns"]).all()
    assert not list((tmp_path / "loop").glob("loop-*")), "the work folder was moved, not left beside"


# --------------------------------------------------------------------------- dsmc bench --check
SMALL = ["--kernel-rounds", "30", "--loop-rates", "10000", "--loop-seconds", "0.6", "--loop-rounds", "1",
         "--loop-variants", "auto", "--generous-s", "2"]
JUDGE_ONLY = ["--tolerance", "*=1000", "--tolerance", "kernel.*/*.step_per_calibration=0.5",
              "--tolerance", "loop.10000.firmware.exec_floor_us=0.6"]
"""the figures each planted regression must move, judged; every other ratio figure passes (the
committed tolerances are for the full-length suites; this test runs them short). The tick's
undisturbed cost at 10 kHz (`exec_floor_us`, named exactly: judged although the loop does not
hold 10 kHz, against a baseline of the same minute): ~18-25 us between sessions on one host of
this VM, where the p50 moves 20-50 %; the planted busy wait is twice the baseline's floor"""


def dsmc_bench(args: list[str], plant_spec: str = "") -> subprocess.CompletedProcess:
    pre = ["-m", "tools.timing.planted", plant_spec] if plant_spec else ["-m", "tools.cli"]
    return subprocess.run([PY, *pre, "bench", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def regressed(out: Path) -> set[str]:
    return {r["key"] for r in json.loads((out / "check.json").read_text())["regressions"]}


@pytest.mark.integration
def test_bench_check_passes_the_unmodified_code_and_names_each_planted_regression(tmp_path):
    base = tmp_path / "base"
    r = dsmc_bench(["--only", "kernel,loop", *SMALL, "--out", str(base)])
    assert r.returncode == 0, r.stderr[-2000:]
    baseline = str(base / "bench.json")
    doc = json.loads((base / "bench.json").read_text())
    assert doc["schema"] == "dsmc-bench/1" and doc["config"]["suites"] == ["calibration", "kernel", "loop"]
    assert {"cpu_model", "cores", "python", "numpy", "kernel", "steal_pct", "loadavg_1min"} <= set(doc["machine"])
    assert set(doc["kernel"]) >= {f"{m}/{law}" for m, law in kernel_suite.cases()} | {"reference"}
    assert set(doc["kernel"]["aem-dsmc/sign"]["step_ns"]) == {"p50", "p99", "p999", "max", "mean", "n"}
    assert set(doc["loop"]["10000"]) >= {"firmware", "spin_python", "spin_c"}

    # the unmodified code against a baseline taken moments before passes; a host that slowed
    # for the whole minute of the check's three attempts (fresh-ci saw the 10 kHz floor 24.5 ->
    # 37.9 us with the calibration 1.37x slower) is met by taking the baseline again, twice at most
    for attempt in range(3):
        if attempt:
            r = dsmc_bench(["--only", "kernel,loop", *SMALL, "--out", str(base)])
            assert r.returncode == 0, r.stderr[-2000:]
        same = dsmc_bench(["--check", baseline, *JUDGE_ONLY, "--out", str(tmp_path / "same")])
        assert same.returncode in (0, 1), same.stderr[-2000:]
        if same.returncode == 0:
            break
    assert same.returncode == 0, same.stdout[-3000:]
    assert json.loads((tmp_path / "same" / "check.json").read_text())["passed"] is True

    # the kernel's: a real slow-down and an allocation survive the reruns a check gives them
    kern = dsmc_bench(["--check", baseline, "--only", "kernel", *JUDGE_ONLY, "--out", str(tmp_path / "kernel")],
                      "kernel_slowdown=3,kernel_alloc=1")
    assert kern.returncode == 1, kern.stdout[-3000:]
    assert {"kernel.aem-dsmc/sign.step_per_calibration", "kernel.aem-dsmc/sign.alloc_bytes_per_step",
            "kernel.aem-dsmc/projected.alloc_bytes_per_step"} <= regressed(tmp_path / "kernel")
    assert len(json.loads((tmp_path / "kernel" / "check.json").read_text())["attempts"]) == 3
    assert "REGRESSION kernel.aem-dsmc/sign.alloc_bytes_per_step: baseline 0" in kern.stdout

    counts = dsmc_bench(["--check", baseline, "--only", "loop", *JUDGE_ONLY, "--retries", "0",
                         "--out", str(tmp_path / "counts")], "tick_gc=1,tick_alloc=1")
    assert counts.returncode == 1, counts.stdout[-3000:]
    assert {"loop.200.firmware.gc_collections", "loop.200.firmware.alloc_objects_per_tick"} <= regressed(
        tmp_path / "counts")

    # a busy wait of twice the baseline's undisturbed tick cost in every tick: 3x the floor in
    # the same regime. Sized from the floor, not fixed: at 10 kHz the floor was 18-25 us on the
    # Intel Xeon host of 2026-12-15 and 93 us on the AMD EPYC host of 2026-12-23; and each vCPU
    # switches on its own between two speeds 1.5x apart for seconds (calibration.py), which a
    # wall-clock busy wait does not follow: a baseline on a slow core against a planted run on a
    # fast one sees (F + 2F) / 1.5F = 2x, still over the 1.6 judged. A fixed 20 us was 1.3x there
    # (CI, 2026-12-15: three attempts missed it). A baseline is taken again, loop only, up to
    # twice; the unmodified code never passes for the planted one (it passed the same baseline above)
    for attempt in range(3):
        if attempt:
            base = tmp_path / f"base{attempt}"
            r = dsmc_bench(["--only", "loop", *SMALL, "--out", str(base)])
            assert r.returncode == 0, r.stderr[-2000:]
        floor_us = json.loads((base / "bench.json").read_text())["loop"]["10000"]["firmware"]["exec_floor_us"]
        busy = dsmc_bench(["--check", str(base / "bench.json"), "--only", "loop", *JUDGE_ONLY, "--retries", "0",
                           "--out", str(tmp_path / f"busy{attempt}")], f"tick_busy_us={2 * floor_us:.1f}")
        assert busy.returncode in (0, 1), busy.stderr[-2000:]
        if "loop.10000.firmware.exec_floor_us" in regressed(tmp_path / f"busy{attempt}"):
            break
    assert busy.returncode == 1, busy.stdout[-3000:]
    assert "loop.10000.firmware.exec_floor_us" in regressed(tmp_path / f"busy{attempt}"), busy.stdout[-3000:]


def test_bench_check_refuses_another_schema_and_a_missing_suite_with_exit_2(tmp_path):
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"schema": "dsmc-report/2"}))
    r = dsmc_bench(["--check", str(other), "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and "schema 'dsmc-report/2', expected 'dsmc-bench/1'" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"schema": "dsmc-bench/1", "config": {"suites": ["calibration", "kernel"]},
                                "kernel": {}, "calibration": {}}))
    r = dsmc_bench(["--check", str(mine), "--only", "loop", "--out", str(tmp_path / "m")])
    assert r.returncode == 2 and "has no suite loop (it has: calibration, kernel)" in r.stderr
    r = dsmc_bench(["--check", str(mine), "--tolerance", "kernel.*=lots", "--out", str(tmp_path / "t")])
    assert r.returncode == 2 and "--tolerance 'kernel.*=lots': not a number" in r.stderr


def test_bench_check_refuses_a_baseline_of_another_machine_unless_told(tmp_path):
    """The tick's floor and the lateness are not normalised (a slower CPU is not a slower code
    in them): a baseline of another CPU model or core count is refused before anything runs."""
    from firmware_py.rt.params import ParamError
    from tools.bench import BenchOptions
    from tools.timing import schema

    here = schema.machine()
    doc = {"schema": "dsmc-bench/1", "config": {"suites": ["calibration", "kernel"]}, "kernel": {}, "calibration": {},
           "machine": dict(here, cpu_model="Some Other CPU 9000")}
    other = tmp_path / "other.json"
    other.write_text(json.dumps(doc))
    r = dsmc_bench(["--check", str(other), "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"CPU 'Some Other CPU 9000' there, {here['cpu_model']!r} here" in r.stderr and "--any-machine" in r.stderr
    assert not (tmp_path / "o" / "bench.json").exists()
    BenchOptions(check=str(other), any_machine=True).validate()  # told: judged
    doc["machine"] = dict(here, cores=here["cores"] + 2)
    other.write_text(json.dumps(doc))
    with pytest.raises(ParamError, match=f"cores {here['cores'] + 2} there, {here['cores']} here"):
        BenchOptions(check=str(other)).validate()
    doc["machine"] = here
    other.write_text(json.dumps(doc))
    BenchOptions(check=str(other)).validate()  # the same machine: accepted
    # one machine's runs make its tolerances
    mixed = tmp_path / "mixed.json"
    mixed.write_text(json.dumps(dict(doc, machine=dict(here, cpu_model="Some Other CPU 9000"))))
    with pytest.raises(ParamError, match=f"--spread {mixed}: measured on another machine: CPU {here['cpu_model']!r} "
                                         f"in {other}, 'Some Other CPU 9000' in this one"):
        BenchOptions(spread=(str(other), str(mixed))).validate()


def test_bench_check_takes_the_tolerances_of_the_baselines_machine_and_refuses_a_broken_file(tmp_path):
    from tools.bench import BenchOptions
    from tools.timing import check as chk

    mine = tmp_path / "tol.json"
    mine.write_text(json.dumps({"schema": "dsmc-bench/1/tolerances", "tolerances": {"kernel.*": 0.25}}))
    assert chk.load_tolerances(mine) == {"kernel.*": 0.25}
    assert BenchOptions().tolerances is None  # the one beside the baseline, or the committed file
    pair = tmp_path / "bench_baseline-other.json"
    assert chk.tolerances_beside(pair) == chk.TOLERANCES
    (tmp_path / "bench_tolerances-other.json").write_text(mine.read_text())
    assert chk.tolerances_beside(pair) == tmp_path / "bench_tolerances-other.json"
    assert chk.tolerances_beside(chk.TOLERANCES.with_name("bench_baseline.json")) == chk.TOLERANCES
    paired = tmp_path / "bench_baseline-other.json"
    paired.write_text(json.dumps({"schema": "dsmc-bench/1", "config": {"suites": ["calibration", "kernel"]},
                                  "kernel": {}, "calibration": {}}))
    (tmp_path / "bench_tolerances-other.json").write_text("{")
    t0 = time.monotonic()
    r = dsmc_bench(["--check", str(paired), "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and r.stderr.strip() == (f"dsmc bench: error: {tmp_path}/bench_tolerances-other.json: "
                                                      "not JSON: Expecting property name enclosed in double quotes: "
                                                      "line 1 column 2 (char 1)"), r.stderr
    assert not (tmp_path / "o" / "bench.json").exists() and time.monotonic() - t0 < 30  # nothing was measured
    base = tmp_path / "base.json"
    base.write_text(json.dumps({"schema": "dsmc-bench/1", "config": {"suites": ["calibration", "kernel"]},
                                "kernel": {}, "calibration": {}}))
    for text, why in (("{", "not JSON"), (json.dumps({"schema": "dsmc-bench/1"}), "schema 'dsmc-bench/1', expected"),
                      (json.dumps({"schema": "dsmc-bench/1/tolerances", "tolerances": {"k": -1}}),
                       "tolerances k: each must be a finite number >= 0")):
        mine.write_text(text)
        r = dsmc_bench(["--check", str(base), "--tolerances", str(mine), "--out", str(tmp_path / "o")])
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and why in r.stderr, r.stderr


def test_a_planted_run_is_refused_as_a_baseline(tmp_path):
    doc = tmp_path / "planted.json"
    doc.write_text(json.dumps({"schema": "dsmc-bench/1", "planted": {"tick_gc": 1}, "config": {"suites": []}}))
    r = dsmc_bench(["--check", str(doc), "--out", str(tmp_path / "p")])
    assert r.returncode == 2 and "planted regressions" in r.stderr


def test_check_judges_ratios_to_the_calibration_and_counts_exactly():
    from tools.timing.check import compare

    def run(step_ns, cal_ns, allocs):
        return {"calibration": {"numpy_ns": {"p50": cal_ns}, "python_ns": {"p50": 1.0}},
                "kernel": {"aem-dsmc/sign": {"step_ns": {"p50": step_ns}, "alloc_bytes_per_step": allocs}}}

    base = run(1000.0, 100.0, 0)
    # 30 % slower, but so is the calibration workload: the machine, not the code
    assert compare(base, run(1300.0, 130.0, 0), ["kernel"], {}, [("*", 0.1)])["passed"]
    res = compare(base, run(1300.0, 100.0, 0), ["kernel"], {}, [("*", 0.1)])
    assert [(r["key"], r["ratio"], r["tolerance"]) for r in res["regressions"]] == [
        ("kernel.aem-dsmc/sign.step_ns.p50", 1.3, 0.1)]
    res = compare(base, run(1000.0, 100.0, 8), ["kernel"], {}, [("*", 0.1)])
    assert [(r["key"], r["baseline"], r["now"]) for r in res["regressions"]] == [
        ("kernel.aem-dsmc/sign.alloc_bytes_per_step", 0, 8)]
    # faster beyond the tolerance: passed, and named as an improvement (the baseline is stale)
    res = compare(base, run(800.0, 100.0, 0), ["kernel"], {}, [("*", 0.1)])
    assert res["passed"] and [(r["key"], r["ratio"]) for r in res["improvements"]] == [
        ("kernel.aem-dsmc/sign.step_ns.p50", 0.8)]
    assert compare(base, run(950.0, 100.0, 0), ["kernel"], {}, [("*", 0.1)])["improvements"] == []
    # no tolerance anywhere: the ratio figure is listed as not judged, the count still is
    res = compare(base, run(5000.0, 100.0, 0), ["kernel"], {}, [])
    assert res["passed"] and "kernel.aem-dsmc/sign.step_ns.p50" in res["noise"]["unjudged"]


def _run(step_ns, lateness_us, cal_ns=100.0, allocs=0):
    return {"schema": "dsmc-bench/1", "config": {"suites": ["calibration", "kernel", "loop"]},
            "calibration": {"numpy_ns": {"p50": cal_ns}, "python_ns": {"p50": 1.0}},
            "kernel": {"aem-dsmc/sign": {"step_ns": {"p50": step_ns}, "alloc_bytes_per_step": allocs}},
            "loop": {"1000": {"firmware": {"lateness_us": {"p99": lateness_us}, "overrun_pct": 0.0}}}}


def test_spread_sets_each_tolerance_from_the_runs_and_leaves_the_noisy_unjudged():
    from tools.timing.check import spread

    runs = [_run(1000.0 + 10 * i, 1.0 + 3 * i) for i in range(11)]
    doc = spread(runs, [f"r{i}" for i in range(11)])
    key = "kernel.aem-dsmc/sign.step_ns.p50"
    assert doc["spread"][key] == round(10.9 / 10.1 - 1, 4)        # P90 / P10 of the normalised values
    assert doc["max_over_min"][key] == 0.1
    assert doc["tolerances"] == {key: 0.12}                          # 1.5 x 7.9 %, rounded up
    assert doc["too_noisy"] == {"loop.1000.firmware.lateness_us.p99": 6.0}



def test_a_figure_newer_than_some_runs_gets_its_tolerance_from_those_that_have_it():
    from tools.timing.check import MIN_RUNS, spread

    runs = [_run(1000.0 + 10 * i, 1.0) for i in range(11)]
    for r in runs[: 11 - MIN_RUNS]:  # older runs, taken before the figure existed
        del r["loop"]
    doc = spread(runs, [f"r{i}" for i in range(11)])
    assert doc["runs_with_figure"] == {"loop.1000.firmware.lateness_us.p99": MIN_RUNS}
    assert doc["tolerances"]["loop.1000.firmware.lateness_us.p99"] == 0.05  # the floor: the same in every run
    del runs[-1]["loop"]  # one run fewer than MIN_RUNS have it: no tolerance
    assert "loop.1000.firmware.lateness_us.p99" not in spread(runs, [f"r{i}" for i in range(11)])["tolerances"]


def _loop_run(floor_us, overrun_pct):
    return {"schema": "dsmc-bench/1", "config": {"suites": ["calibration", "loop"]},
            "calibration": {"numpy_ns": {"p50": 1.0}, "python_ns": {"p50": 1.0}},
            "loop": {"2000": {"firmware": {"exec_floor_us": floor_us, "overrun_pct": overrun_pct}}}}


def test_tick_work_is_judged_only_where_the_baseline_held_its_rate_and_lateness_where_both_did():
    """A quiet host's 2 kHz loop that holds its rate idles before each tick and pays 65-69 us
    for it; a loaded one that skips 43 % runs its ticks back to back for 44 us: against such a
    baseline the tick's work is not judged. Against a baseline that held it, it is, whatever the
    run: a tick made much slower loses the rate, and must not escape the check by that."""
    from tools.timing.check import compare

    key = "loop.2000.firmware.exec_floor_us"
    loaded, quiet, slower = _loop_run(44.0, 43.0), _loop_run(67.0, 0.2), _loop_run(100.0, 0.5)
    res = compare(loaded, quiet, ["loop"], {key: 0.3}, [])
    assert res["passed"] and res["noise"]["unjudged"][key].startswith("baseline: the 2000 Hz loop skipped 43 %")
    res = compare(quiet, loaded, ["loop"], {key: 0.3}, [])          # back to back: cheaper, judged
    assert res["passed"] and key not in res["noise"]["unjudged"] and res["noise"]["largest_ratios"][key] < 1
    assert [r["key"] for r in compare(quiet, slower, ["loop"], {key: 0.3}, [])["regressions"]] == [key]
    assert [r["key"] for r in compare(quiet, _loop_run(967.0, 80.0), ["loop"], {key: 0.3}, [])["regressions"]] == [key]
    # lateness: both runs must have held the rate
    late = "loop.2000.firmware.lateness_us.p99"
    q, l = _loop_run(67.0, 0.2), _loop_run(44.0, 43.0)
    q["loop"]["2000"]["firmware"]["lateness_us"] = {"p99": 20.0}
    l["loop"]["2000"]["firmware"]["lateness_us"] = {"p99": 900.0}
    res = compare(q, l, ["loop"], {late: 0.3}, [])
    assert res["passed"] and res["noise"]["unjudged"][late].startswith("now: the 2000 Hz loop skipped 43 %")
    # a --tolerance naming the key exactly judges it anyway (a baseline taken moments before)
    assert [r["key"] for r in compare(loaded, _loop_run(70.0, 43.0), ["loop"], {}, [(key, 0.3)])["regressions"]] == [key]
    assert compare(loaded, _loop_run(70.0, 43.0), ["loop"], {}, [("loop.*", 0.3)])["passed"]


def test_the_spread_and_the_baseline_of_a_held_figure_come_from_the_runs_that_held_its_rate():
    from tools.timing.check import merged_baseline, spread

    runs = [_loop_run(66.0 + i, 0.1) for i in range(6)] + [_loop_run(40.0, 40.0), _loop_run(30.0, 60.0)]
    names = [f"r{i}" for i in range(len(runs))]
    key = "loop.2000.firmware.exec_floor_us"
    doc = spread(runs, names)
    assert doc["runs_with_figure"][key] == 6 and doc["spread"][key] == round(70.5 / 66.5 - 1, 4)
    base = merged_baseline(runs, names)["loop"]["2000"]["firmware"]
    assert base["exec_floor_us"] == 68.5 and base["overrun_pct"] == 0.1
    # fewer than half held it: the median of all, and a baseline that did not hold the rate
    base = merged_baseline(runs[:2] + runs[6:] + [_loop_run(35.0, 50.0)], names[:5])["loop"]["2000"]["firmware"]
    assert base["overrun_pct"] == 40.0


def test_the_merged_baseline_is_the_median_of_normalised_runs_and_the_least_of_counts():
    from tools.timing.check import merged_baseline

    runs = [_run(1000.0, 5.0, 100.0), _run(2200.0, 7.0, 200.0), _run(1200.0, 6.0, 100.0)]
    doc = merged_baseline(runs, ["a", "b", "c"])
    assert doc["calibration"]["numpy_ns"]["p50"] == 100.0
    assert doc["kernel"]["aem-dsmc/sign"]["step_ns"]["p50"] == 1100.0   # median of 10, 11, 12 x 100
    assert doc["loop"]["1000"]["firmware"]["lateness_us"]["p99"] == 6.0
    doc = merged_baseline([_run(1000.0, 5.0, allocs=8), _run(1000.0, 5.0, allocs=0)], ["a", "b"])
    assert doc["kernel"]["aem-dsmc/sign"]["alloc_bytes_per_step"] == 0
    assert doc["counts_varied"] == {"kernel.aem-dsmc/sign.alloc_bytes_per_step": [8, 0]}


def test_the_merged_baseline_is_divided_by_the_same_calibration_a_check_divides_it_by():
    """compare divides a figure by the calibration taken while its suite ran where both runs
    have one: the merged baseline carries the runs' median of that one, so that a run checked
    against a baseline made from it alone has ratio 1."""
    from tools.timing.check import compare, merged_baseline

    def run(step_ns, whole_ns, during_kernel_ns):
        doc = _run(step_ns, 1.0, whole_ns)
        doc["calibration"]["by_suite"] = {"kernel": {"numpy_ns": {"p50": during_kernel_ns}, "python_ns": {"p50": 1.0}}}
        return doc

    runs = [run(1000.0, 100.0, 200.0), run(1500.0, 100.0, 300.0), run(1300.0, 200.0, 200.0)]
    base = merged_baseline(runs, ["a", "b", "c"])
    assert base["calibration"]["by_suite"]["kernel"]["numpy_ns"]["p50"] == 200.0
    assert base["kernel"]["aem-dsmc/sign"]["step_ns"]["p50"] == 1000.0      # median of 5, 5, 6.5 x 200
    key = "kernel.aem-dsmc/sign.step_ns.p50"
    assert compare(base, runs[0], ["kernel"], {key: 0.05}, [])["noise"]["largest_ratios"][key] == 1.0
    assert compare(base, runs[2], ["kernel"], {key: 0.05}, [])["noise"]["largest_ratios"][key] == 1.3


def test_a_figure_regresses_only_if_it_regressed_in_every_attempt():
    from tools.timing.check import merge_attempts

    a = {"regressions": [{"key": "k1", "ratio": 1.5}, {"key": "k2", "ratio": 1.3}]}
    b = {"regressions": [{"key": "k1", "ratio": 1.4}]}
    assert merge_attempts([a, b]) == [{"key": "k1", "ratio": 1.4}]


def test_the_readme_documents_every_figure_of_the_schema_with_how_it_is_compared():
    from tools.timing.schema import FIGURES

    rows = {line.split("|")[1].strip(): line for line in (ROOT / "README.md").read_text().splitlines()
            if line.startswith("| `")}
    for f in FIGURES:
        row = rows.get(f"`{f.pattern}`")
        assert row is not None, f"README has no row for {f.pattern}"
        assert f.compare in row.split("|")[3], (f.pattern, f.compare)


def test_bench_table_of_check_verdicts_gives_one_row_each_with_its_host(tmp_path):
    """`dsmc bench --table DIR/check.json...`: the README's false-alarm and detection table, made
    from the verdicts as written, planted ones too; mixed with bench.json runs it is refused."""
    base = {"schema": "dsmc-bench/1/check", "passed": True, "regressions": [], "attempts": [{}],
            "noise": {"calibration_now_over_baseline": {"python": 0.91, "numpy": 0.84}},
            "machine": {"steal_pct": 0.03, "busy_pct": 48.2, "loadavg_1min": 0.8},
            "created_unix_s": 1766527200.0, "planted": None}
    caught = dict(base, passed=False, attempts=[{}, {}, {}], planted={"kernel_slowdown": {"requested": 1.2, "burn_iterations": 5, "measured": 1.183}},
                  regressions=[{"key": f"kernel.{c}/sign.step_per_calibration"} for c in ("aem-dsmc", "sf-smc")]
                  + [{"key": "loop.1000.firmware.exec_floor_us"}])
    files = []
    for name, doc in (("clean-1", base), ("kernel-1", caught)):
        (tmp_path / name).mkdir()
        files.append(tmp_path / name / "check.json")
        files[-1].write_text(json.dumps(doc))
    r = dsmc_bench(["--table", *map(str, files)])
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines() if line.startswith("| 2")]
    assert rows == ["| 22:00:00 | clean-1 | - | exit 0 | 1 | none | 0.91 / 0.84 | 0.03 | 48.2 | 0.8 |",
                    "| 22:00:00 | kernel-1 | kernel_slowdown=1.2 (measured 1.18) | exit 1 | 3 | 3 figures, 2 `step_per_calibration` "
                    "| 0.91 / 0.84 | 0.03 | 48.2 | 0.8 |"]
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"schema": "dsmc-bench/1"}))
    r = dsmc_bench(["--table", str(files[0]), str(bench)])
    assert r.returncode == 2 and r.stderr.strip() == ("dsmc bench: error: --table: check.json and bench.json files "
                                                      "mixed: one table at a time")
    files[0].write_text(json.dumps({"schema": "other/1"}))
    r = dsmc_bench(["--table", str(files[0])])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "schema 'other/1'" in r.stderr


@pytest.mark.parametrize("suffix", ["", "-amd-epyc"])
def test_each_committed_baseline_and_its_tolerances_are_what_their_runs_make(suffix):
    """One machine's pair, made by one `--spread` command of the runs it names: derived again
    from those committed runs, equal figure for figure (a hand edit or a run gone missing fails).
    The tolerances take every sitting's runs, the baseline the newest sitting's."""
    from tools.timing import check as chk

    base_path = ROOT / "tools" / f"bench_baseline{suffix}.json"
    tol_path = chk.tolerances_beside(base_path)
    assert tol_path.name == f"bench_tolerances{suffix}.json"
    base, tol = json.loads(base_path.read_text()), json.loads(tol_path.read_text())
    names = [r["file"] for r in tol["runs"]]
    runs = [chk.load_bench(ROOT / n) for n in names]
    assert len({(r["machine"]["cpu_model"], r["machine"]["cores"]) for r in runs}) == 1
    assert json.loads(json.dumps(chk.spread(runs, names))) == tol
    b_runs, b_names = chk.newest_sitting(runs, names)
    assert [m["file"] for m in base["merged_from"]] == b_names
    assert json.loads(json.dumps(chk.merged_baseline(b_runs, b_names))) == base


def test_tolerances_take_the_widest_sitting_and_the_baseline_the_newest():
    """Two sittings whose code differs by 30 %: within each the step spreads by a few percent,
    so the tolerance is the wider sitting's (not the spread of both pooled), and the baseline is
    the newer code's; a sitting of fewer than MIN_RUNS runs is left out, and none at all is refused."""
    from tools.timing import check as chk

    def run(t_s, step_ns):
        return {"schema": "dsmc-bench/1", "created_unix_s": t_s, "machine": {"cpu_model": "x", "cores": 2},
                "config": {"suites": ["calibration", "kernel"]},
                "calibration": {"numpy_ns": {"p50": 100.0}, "python_ns": {"p50": 100.0}},
                "kernel": {"aem-dsmc/sign": {"step_ns": {"p50": step_ns}, "alloc_bytes_per_step": 0}}}

    key = "kernel.aem-dsmc/sign.step_ns.p50"
    old = [run(1000.0 + 60 * i, 1000.0 * (1 + 0.02 * i)) for i in range(5)]
    new = [run(90000.0 + 60 * i, 700.0 * (1 + 0.04 * i)) for i in range(5)]  # 24 h later, 30 % faster
    names = [f"old-{i}" for i in range(5)] + [f"new-{i}" for i in range(5)]
    assert chk.sittings(old + new) == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]
    tol = chk.spread(old + new, names)
    alone_old, alone_new = (chk.spread(r, n)["tolerances"][key] for r, n in ((old, names[:5]), (new, names[5:])))
    pooled = chk._spread_within(old + new, ["calibration", "kernel"])
    assert alone_old == 0.1 and alone_new == 0.19 and tol["tolerances"][key] == alone_new
    assert key in pooled["too_noisy"] or pooled["tolerances"][key] > 0.5
    assert [s["used"] for s in tol["sittings"]] == [True, True]
    b_runs, b_names = chk.newest_sitting(old + new, names)
    assert b_names == names[5:]
    assert chk.merged_baseline(b_runs, b_names)["kernel"]["aem-dsmc/sign"]["step_ns"]["p50"] == 756.0
    few = chk.spread(old + new[:2], names[:7])
    assert [s["used"] for s in few["sittings"]] == [True, False] and few["tolerances"][key] == alone_old
    with pytest.raises(chk.BadInput, match="no sitting has 5 runs"):
        chk.spread(old[:2] + new[:2], names[:4])
