"""`dsmc bench --table RUN.json...`: the README's Markdown tables from bench runs (the kernel
per case, the loops per rate against the same run's spin loops, one row per run with its
steal and load; or one row per `--check` verdict)."""
from __future__ import annotations

import time

import numpy as np


def _fmt(v, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}g}"


def runs_table(runs: list[dict], names: list[str]) -> str:
    out = ["| run | started (UTC) | steal % | busy % | load 1 min (start -> end) | calibration python / numpy ns |",
           "|---|---|---|---|---|---|"]
    for n, r in zip(names, runs):
        m, c = r.get("machine", {}), r.get("calibration", {})
        t = time.strftime("%H:%M", time.gmtime(r.get("created_unix_s", 0)))
        out.append(f"| {n} | {t} | {m.get('steal_pct')} | {_fmt(m.get('busy_pct'), 3)} | "
                   f"{_fmt(m.get('loadavg_1min_start'))} -> "
                   f"{_fmt(m.get('loadavg_1min'))} | {_fmt(c.get('python_ns', {}).get('p50'), 4)} / "
                   f"{_fmt(c.get('numpy_ns', {}).get('p50'), 4)} |")
    return "\n".join(out)


def kernel_table(runs: list[dict]) -> str:
    """Median over the runs (min - max) of each case's figures."""
    ks = [r["kernel"] for r in runs if "kernel" in r and "reference" in r["kernel"]]
    cases = [c for c in ks[0] if "/" in c]
    out = ["| case | step p50 ns, median of runs (min - max) | step / own calibration | C step ns | ratio to C | allocating numpy / ours | bytes allocated per step |",
           "|---|---|---|---|---|---|---|"]
    for c in cases:
        st = [k[c]["step_ns"]["p50"] for k in ks]
        pc = [k[c]["step_per_calibration"] for k in ks]
        cc = [k[c].get("c_step_ns", {}).get("p50") for k in ks if k[c].get("c_step_ns")]
        rc = [k[c].get("ratio_to_c") for k in ks if k[c].get("ratio_to_c")]
        rn = [k[c]["ratio_to_numpy_allocating"] for k in ks]
        al = sorted({k[c]["alloc_bytes_per_step"] for k in ks})
        out.append(f"| {c} | {np.median(st):.0f} ({min(st):.0f} - {max(st):.0f}) | {np.median(pc):.3f} | "
                   f"{np.median(cc):.0f} | {np.median(rc):.0f} | {np.median(rn):.2f} | {', '.join(map(str, al))} |"
                   if cc else f"| {c} | {np.median(st):.0f} | {np.median(pc):.3f} | - | - | {np.median(rn):.2f} | {al} |")
    ref = [k["reference"]["numpy_allocating"]["step_ns"]["p50"] for k in ks]
    out.append(f"| reference: allocating numpy, aem-dsmc/sign | {np.median(ref):.0f} ({min(ref):.0f} - {max(ref):.0f}) "
               "| | | | | |")
    return "\n".join(out)


def loop_table(runs: list[dict], names: list[str]) -> str:
    """Per run and rate: lateness p50 / p99 / p99.9 and overruns of the three loops, the tick's work."""
    out = ["| run | rate | firmware lateness p50 / p99 / p99.9 us, overruns % | spin_python | spin_c | firmware exec p50 us | p99 / p99.9 firmware over spin_python (95 % interval over the turns) | typical turn p99 / p99.9 | quiet turns p99 / p99.9 (kept of all) |",
           "|---|---|---|---|---|---|---|---|---|"]
    for n, r in zip(names, runs):
        lp = r.get("loop", {})
        for rate in [k for k in lp if k not in ("config", "200")]:
            cells = []
            for loop in ("firmware", "spin_python", "spin_c"):
                f = lp[rate].get(loop, {})
                lat = f.get("lateness_us") or {}
                cells.append(f"{_fmt(lat.get('p50'))} / {_fmt(lat.get('p99'))} / {_fmt(lat.get('p999'))}, "
                             f"{_fmt(f.get('overrun_pct'), 2)}")
            fw = lp[rate].get("firmware", {})
            ratio = fw.get("lateness_ratio_to_spin_python") or {}
            ci = ratio.get("ci95") or {}
            shown = [_fmt(ratio.get(q)) + (f" ({_fmt(ci[q][0])}-{_fmt(ci[q][1])})" if q in ci else "")
                     for q in ("p99", "p999")]
            tm = ratio.get("turn_median") or {}
            qt = ratio.get("quiet") or {}
            quiet = (f"{_fmt(qt.get('p99'))} / {_fmt(qt.get('p999'))} ({qt['rounds']} of {ratio['rounds']})"
                     if qt else "-")
            out.append(f"| {n} | {rate} | {' | '.join(cells)} | {_fmt((fw.get('exec_us') or {}).get('p50'))} | "
                       f"{shown[0]} / {shown[1]} | {_fmt(tm.get('p99'))} / {_fmt(tm.get('p999'))} | {quiet} |")
    return "\n".join(out)


def _named(regressions: list[dict]) -> str:
    """The regressions a check named, shortest first: the count, then each key past its suite's
    rate (`loop.1000.firmware.exec_floor_us` -> `1000 exec_floor_us`), or for the kernel how
    many of its cases' `step_per_calibration` regressed."""
    if not regressions:
        return "none"
    keys = [r["key"] for r in regressions]
    cases = [k for k in keys if k.startswith("kernel.") and k.endswith(".step_per_calibration")]
    if cases:
        return f"{len(keys)} figures, {len(cases)} `step_per_calibration`"
    short = [f"{k.split('.')[1]} {'.'.join(k.split('.')[3:])}" if k.startswith("loop.") else k for k in keys]
    return f"{len(keys)}: {', '.join(short)}"


def checks_table(checks: list[dict], names: list[str]) -> str:
    """One row per `dsmc bench --check` verdict (its check.json): when, what was planted, the
    exit code, the attempts, what it named, the calibration now over the baseline's, and the host
    over the run, so a table of false alarms and detections carries its noise with it; in the order
    they ran."""
    out = ["| UTC | run | planted | verdict | attempts | regressions named | calibration now/baseline python / numpy "
           "| steal % | busy % | load |", "|---|---|---|---|---|---|---|---|---|---|"]
    for n, c in sorted(zip(names, checks), key=lambda nc: nc[1].get("created_unix_s") or 0):
        m, cal = c.get("machine") or {}, c.get("noise", {}).get("calibration_now_over_baseline", {})
        t = time.strftime("%H:%M:%S", time.gmtime(c["created_unix_s"])) if c.get("created_unix_s") else "-"
        planted = ", ".join(f"{k}={v['requested']:g} (measured {v['measured']:.3g})" if isinstance(v, dict) else
                            f"{k}={v:g}" for k, v in (c.get("planted") or {}).items()) or "-"
        out.append(f"| {t} | {n} | {planted} | exit {0 if c['passed'] else 1} | {len(c.get('attempts', []))} | "
                   f"{_named(c['regressions'])} | {_fmt(cal.get('python'), 4)} / {_fmt(cal.get('numpy'), 4)} | "
                   f"{_fmt(m.get('steal_pct'), 2)} | {_fmt(m.get('busy_pct'), 3)} | {_fmt(m.get('loadavg_1min'), 3)} |")
    return "\n".join(out)
