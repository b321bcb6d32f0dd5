"""`dsmc bench --only loop`: the real controller loop against a bare sleep-and-spin loop in
Python and the same loop in C, at each rate, with all the RT measures the OS grants and
without each of them, interleaved (schema.py names the figures).

Firmware: the real node (`probe.py` around `python -m firmware_py`) against the scripted drive
(`peer.py`) on a bus of its own, with the paper's AEM-DSMC gains discretized for the rate.
Spin loops: `spin.py`, the node's spin margin and RT measures for the rate. Every (rate,
variant) runs its three loops back to back, in an order that rotates, for `seconds / rounds`
each, `rounds` times: a slow phase of the host hits the three alike. Percentiles are over all
ticks of all rounds (`logs.stats.timing_summary`, the node's own definition); the firmware's
over each bare loop's with a 95 % interval over the rounds, the typical turn's and the quiet
turns' (`ratios.py`: a spell of the host on one loop's turn is set aside with its round). With
`keep_turns` (`dsmc bench --loop-keep-turns`) every turn's rows stay, the firmware's with the
probe's trace of its sleep: where a late tick lost its time.

The generous rate (200 Hz) is for the counts a check compares exactly: one session of the
firmware loop with tracemalloc read at its ticks N and 2N (memory kept per tick), its gc
collections, and its overruns of its own making (`own_overruns`).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware_py.bus import allocate_session_bus
from firmware_py.config import NodeConfig, loop_timing
from firmware_py.logs.stats import timing_summary
from firmware_py.rt.sched import MEASURES
from tools.timing.calibration import Calibration
from tools.timing.native import Native
from tools.timing.ratios import lateness_ratio

ROOT = Path(__file__).resolve().parent.parent.parent
PAPER_GAINS = ROOT / "gains" / "paper-aem-dsmc-1000hz.json"
RATES_HZ = (1000.0, 2000.0, 5000.0, 10000.0)
GENEROUS_HZ = 200.0
LOOPS = ("firmware", "spin_python", "spin_c")
MIN_OBJECT_BYTES = 16
BENCH_CPU = 0
"""the core every timed loop is pinned to: the project's nodes pin theirs to the last core by
default, and on a machine shared by several sessions another one's SCHED_FIFO loop runs there
(seen: a 52 % busy node at the same priority); the scripted drive takes the other cores"""
NODE_TIMEOUTS = ["--position-timeout-ms", "1000", "--heartbeat-timeout-ms", "2000", "--mavlink", "none"]
"""a bench session must ride out a host stall (the loop does not change with the timeouts), and
talks to no ground station a user may have on 14550: the MAVLink hand-off's cost to the loop is
the `mavlink` suite's"""


def gain_file_at(rate_hz: float, folder: Path) -> Path:
    """The paper's AEM-DSMC gains discretized exactly for `rate_hz` (the firmware's numpy expm,
    as its gain-file validator recomputes them: every discrete field, the switching band too)."""
    from firmware_py.gainfile import load_gain_file
    from firmware_py.realization import discretize, expm_numpy

    if rate_hz == 1000.0:
        return PAPER_GAINS
    doc = json.loads(PAPER_GAINS.read_text())
    d = discretize(load_gain_file(PAPER_GAINS).realization, 1.0 / rate_hz, expm_numpy)
    doc["discrete"].update(rate_hz=rate_hz, h=1.0 / rate_hz, Phi=d.Phi.tolist(), Gamma_y=d.Gamma_y.tolist(),
                           Gamma_s=d.Gamma_s.tolist(), switch_width=d.switch_width.tolist(),
                           spectral_radius=float(max(abs(np.linalg.eigvals(d.Phi)))))
    path = folder / f"aem-dsmc-{rate_hz:g}hz.json"
    path.write_text(json.dumps(doc))
    return path


def _py(*args: str) -> list[str]:
    return [sys.executable, "-m", *args]


def run_firmware(gains: Path, seconds: float, folder: Path, tag: str, *, rt: str = "auto", rt_skip: str = "",
                 alloc_ticks: int = 0, tick_cpu: bool = False, plant: str = "", sleep_trace: bool = False,
                 node_args: tuple[str, ...] = ()) -> dict:
    """One session of the real node against the scripted drive: the probe's document, with
    the /timing rows under "rows" and with `sleep_trace` the probe's trace of the loop's sleep
    under "sleep" (None if the session failed: "error" says why)."""
    bus = allocate_session_bus()
    probe, rows = folder / f"{tag}.probe.json", folder / f"{tag}.rows.npy"
    peer = subprocess.Popen(_py("tools.timing.peer", "--bus", bus, "--max-s", f"{seconds + 60:g}",
                                "--avoid-cpu", str(BENCH_CPU)), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if peer.stdout is None or peer.stdout.readline().strip() != "READY":
            return {"error": "scripted drive did not start: " + (peer.stderr.read() if peer.stderr else "")[-300:]}
        cmd = _py("tools.timing.probe", "--out", str(probe), "--rows", str(rows))
        if alloc_ticks:
            cmd += ["--alloc-ticks", str(alloc_ticks)]
        if tick_cpu:
            cmd.append("--tick-cpu")
        if plant:
            cmd += ["--plant", plant]
        if sleep_trace:
            cmd.append("--sleep-trace")
        cmd += ["--", "--bus", bus, "--gains", str(gains), "--duration", f"{seconds:g}", "--baseline-s", "0",
                "--rt", rt, "--cpu", str(BENCH_CPU), *NODE_TIMEOUTS]
        if rt_skip:
            cmd += ["--rt-skip", rt_skip]
        cmd += list(node_args)
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=seconds + 60)
        if r.returncode != 0 or not probe.exists():
            return {"error": f"node exited {r.returncode}: {r.stderr.strip()[-300:]}"}
        doc = json.loads(probe.read_text())
        doc["rows"] = np.load(rows)
        cpu = rows.with_name(rows.name.removesuffix(".npy") + ".cpu.npy")
        if cpu.exists():
            doc["tick_cpu_ns"] = np.load(cpu)
        if sleep_trace:
            doc["sleep"] = np.load(rows.with_name(rows.name.removesuffix(".npy") + ".sleep.npy"))
        return doc
    finally:
        try:
            peer.wait(10)
        except subprocess.TimeoutExpired:
            peer.kill()
            peer.wait()


def run_spin(lang: str, rate_hz: float, seconds: float, spin_us: float, phase_us: float, folder: Path, tag: str,
             native: Native | str, *, rt: str = "auto", rt_skip: str = "") -> dict:
    """One bare loop in its own process: {"rows", "rt"} or {"error"}."""
    if lang == "c" and not isinstance(native, Native):
        return {"error": f"skipped: {native}"}
    out = folder / f"{tag}.npy"
    cmd = _py("tools.timing.spin", "--lang", lang, "--rate", f"{rate_hz:g}", "--seconds", f"{seconds:g}",
              "--spin-us", f"{spin_us:g}", "--phase-us", f"{phase_us:g}", "--rt", rt, "--cpu", str(BENCH_CPU),
              "--out", str(out))
    if lang == "c":
        cmd += ["--lib", native.path]  # type: ignore[union-attr]
    if rt_skip:
        cmd += ["--rt-skip", rt_skip]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=seconds + 60)
    if r.returncode != 0:
        return {"error": f"spin loop exited {r.returncode}: {r.stderr.strip()[-300:]}"}
    return {"rows": np.load(out), "rt": json.loads(r.stdout.strip().splitlines()[-1])["rt"]}


def _variants(granted: list[str], which: str) -> list[tuple[str, str, str]]:
    """(name, --rt, --rt-skip): "auto" (all), "off" (none), "without_X" for each granted X;
    `which`: each, basic (auto and off) or auto."""
    out = [("auto", "auto", "")] if which == "auto" else [("auto", "auto", ""), ("off", "off", "")]
    if which == "each":
        out += [(f"without_{m}", "auto", m) for m in MEASURES if m in granted]
    return out


def _figures(rows_list: list[np.ndarray], loop: str) -> dict:
    rows = np.concatenate(rows_list) if rows_list else np.zeros(0)
    s = timing_summary(rows) if len(rows) else {"ticks": 0}
    fig = {"lateness_us": s.get("lateness_us"), "overrun_pct": s.get("overrun_pct"), "overruns": s.get("overruns"),
           "ticks": s.get("ticks")}
    if loop == "firmware":
        fig["exec_us"] = s.get("exec_us")
        steps = rows["exec_ns"][rows["meas_age_ns"] >= 0] if len(rows) else []
        if len(steps):
            # the cost of a tick with a step when nothing interferes: at 10 kHz 17.7-18.3 us
            # in three sessions, where the p50 moved 20-27; a 20 us busy wait made it 38.3-38.6
            fig["exec_floor_us"] = round(float(np.percentile(steps, 5)) / 1e3, 3)
    return fig


def run(out: Path, calibration: Calibration, native: Native | str, *, rates=RATES_HZ, seconds: float = 2.0,
        rounds: int = 2, variants: str = "each", generous_s: float = 2.0, plant: str = "",
        keep_turns: bool = False) -> dict:
    """The loop suite's figures (schema.py: loop.*). With `keep_turns`, every turn's rows stay
    in `out`/loop/turns/ (KEPT_TURNS), the firmware's with the trace of its sleep."""
    folder = out / "loop"
    folder.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="loop-", dir=folder))
    res: dict = {"config": {"rates_hz": list(rates), "seconds": seconds, "rounds": rounds, "variants": variants,
                            "generous_hz": GENEROUS_HZ, "generous_s": generous_s}}
    seg = seconds / rounds
    for rate in rates:
        gains = gain_file_at(rate, folder)
        lt = loop_timing(NodeConfig(bus="auto", gains=str(gains)), rate)
        spin_us, phase_us = lt.spin_ns / 1e3, lt.phase_ns / 1e3
        probe = run_spin("python", rate, 0.05, spin_us, phase_us, work, f"grant-{rate:g}", native)
        granted = sorted(probe.get("rt", {}).get("granted", {}))
        rows: dict = {}
        errors: dict = {}
        rt_of: dict = {}
        for rnd in range(rounds):
            for vi, (vname, rt, skip) in enumerate(_variants(granted, variants)):
                order = LOOPS[(rnd + vi) % 3:] + LOOPS[: (rnd + vi) % 3]
                for loop in order:
                    calibration.block()
                    tag = f"{rate:g}-{vname}-{loop}-{rnd}"
                    if loop == "firmware":
                        doc = run_firmware(gains, seg, work, tag, rt=rt, rt_skip=skip, plant=plant,
                                           sleep_trace=keep_turns)
                    else:
                        doc = run_spin("python" if loop == "spin_python" else "c", rate, seg, spin_us, phase_us,
                                       work, tag, native, rt=rt, rt_skip=skip)
                    calibration.block()
                    if "error" in doc:
                        errors[(vname, loop)] = doc["error"]
                        continue
                    rows.setdefault((vname, loop), {})[rnd] = doc["rows"]
                    rt_of[(vname, loop)] = (doc.get("rt") or {}).get("granted", {})
        per_loop: dict = {}
        for loop in LOOPS:
            fig = _figures(list(rows.get(("auto", loop), {}).values()), loop)
            if ("auto", loop) in errors:
                fig["error"] = errors[("auto", loop)]
            fig["rt_granted"] = sorted(rt_of.get(("auto", loop), {}))
            fig["without"] = {}
            for vname, _, _ in _variants(granted, variants)[1:]:
                key = "all" if vname == "off" else vname.removeprefix("without_")
                v = _figures(list(rows.get((vname, loop), {}).values()), loop)
                if (vname, loop) in errors:
                    v["error"] = errors[(vname, loop)]
                fig["without"][key] = v
            per_loop[loop] = fig
        lateness = {loop: {r: a["lateness_ns"] for r, a in rows.get(("auto", loop), {}).items()} for loop in LOOPS}
        for ref in LOOPS[1:]:
            if lateness["firmware"] and lateness[ref]:
                per_loop["firmware"][f"lateness_ratio_to_{ref}"] = lateness_ratio(lateness["firmware"], lateness[ref])
        per_loop["spin_us"], per_loop["phase_us"] = spin_us, phase_us
        res[f"{rate:g}"] = per_loop
    res[f"{GENEROUS_HZ:g}"] = {"firmware": generous_counts(folder, work, generous_s, plant=plant)}
    if keep_turns:
        kept = folder / "turns"
        if kept.exists():
            _clean(kept)
        work.rename(kept)
        res["config"]["turns_kept"] = str(kept)
    else:
        _clean(work)
    return res


KEPT_TURNS = """<rate>-<variant>-<loop>-<round>: the firmware's turn as .rows.npy (its /timing rows),
.sleep.npy (probe.SLEEP_TRACE) and .probe.json; a bare loop's as .npy (spin.py's rows); the
200 Hz counting session as generous.*"""


GENEROUS_NODE_ARGS = ("--sync-wait", "block", "--spin-us", "100")
"""the generous session's loop waits for the position asleep and spins only 100 us before a
deadline: busy ~3 % of the period, so that under SCHED_FIFO neither the kernel's RT throttling
(95 % of a second for all RT tasks of a core: several sessions on one shared machine reach
it, seen as 11 overruns in 2 s with the default 2.25 ms spin and window at 200 Hz) nor another
RT loop at the same priority can hold it for a period"""


def generous_counts(folder: Path, work: Path, seconds: float, *, plant: str = "") -> dict:
    """The counts at the generous rate: one session of `seconds`, tracemalloc from tick N to
    2N with N = a third of its ticks."""
    gains = gain_file_at(GENEROUS_HZ, folder)
    n = max(50, int(seconds * GENEROUS_HZ / 3))
    a = run_firmware(gains, seconds, work, "generous", alloc_ticks=n, tick_cpu=True, plant=plant,
                     node_args=GENEROUS_NODE_ARGS)
    if "error" in a:
        return {"error": a["error"]}
    lp = a["loop"]
    return kept_per_tick(lp["alloc"]) | own_overruns(a["rows"], a.get("tick_cpu_ns")) | {
        "gc_collections": lp["gc_collections"], "ticks": lp["ticks"]}


def own_overruns(rows: np.ndarray, cpu_ns: np.ndarray | None) -> dict:
    """Overruns, and those of the loop's own making: in a tick that had the CPU for more than
    half a period. The rest the host made: the thread was off the CPU (preempted, throttled,
    its vCPU stolen) for most of the tick; on this shared VM 5 of 600 ticks at 200 Hz did that
    once while another session's loops ran on the same core."""
    over = rows["overrun"] > 0
    h = int(np.median(np.diff(rows["deadline_ns"]))) if len(rows) > 1 else 0
    out = {"overruns": int(rows["overrun"].sum())}
    if cpu_ns is None or len(cpu_ns) < len(rows):
        return out | {"overruns_own": None}
    own = over & (cpu_ns[: len(rows)] > h // 2)
    return out | {"overruns_own": int(rows["overrun"][own].sum()),
                  "tick_cpu_us": {"p50": round(float(np.median(cpu_ns)) / 1e3, 3),
                                  "max": round(float(cpu_ns.max()) / 1e3, 3)} if len(cpu_ns) else {}}


def kept_per_tick(alloc: dict) -> dict:
    """Memory the loop keeps per tick (probe --alloc-ticks): the count compared exactly is the
    Python objects kept per tick, `kept // (16 n)` (no Python object is smaller than 16 bytes),
    because the window's traced memory also moves by the few hundred bytes of state the loop
    turns over (which frames are alive at the reading, CPython's free lists): measured 200-300
    bytes over 133 ticks with nothing kept, 4416 with one float kept a tick. The raw figures
    beside it."""
    if "error" in alloc:
        return {"alloc_bytes_per_tick": None, "alloc_error": alloc["error"]}
    n = alloc["to_tick"] - alloc["from_tick"]
    kept = alloc["kept_bytes"]
    return {"alloc_objects_per_tick": max(0, kept) // (MIN_OBJECT_BYTES * n),
            "alloc_bytes_per_tick": round(kept / n, 2), "alloc_kept_bytes": kept,
            "alloc_peak_bytes": alloc["peak_bytes"], "alloc_window_ticks": n}


def _clean(work: Path) -> None:
    for f in work.glob("*"):
        f.unlink()
    os.rmdir(work)


if __name__ == "__main__":
    t0 = time.time()
    from tools.timing.native import compile_native

    nat = compile_native()
    doc = run(Path(sys.argv[1]), Calibration(), nat, rates=(1000.0,), seconds=1.0, rounds=1, variants="auto",
              generous_s=1.0)
    print(json.dumps(doc, indent=1, default=str)[:6000], time.time() - t0)
