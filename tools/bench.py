"""`dsmc bench`: the project's speed and timing figures, measured; and the check users gate
their merges on.

    dsmc bench [--only SUITES] [--out DIR]            DIR/bench.json ("dsmc-bench/1", tools/timing/schema.py)
    dsmc bench --check BASELINE.json [--tolerance T|PATTERN=T ...] [--out DIR]
                                                      reruns the baseline's suites with its settings,
                                                      DIR/check.json; exit 0 none regressed, 1 some did
                                                      (each named), 2 bad input
    dsmc bench --spread RUN.json... [--write FILE] [--write-baseline FILE]
                                                      tolerances from the run-to-run spread, the median baseline
    dsmc bench --table RUN.json...                    the README's tables of these runs

Every option is declared once in `BenchOptions` (firmware_py.rt.params) and every value, the
baseline and the runs read included, is checked before anything starts (one line, exit 2).

Benchmarks, not tests: absolute numbers depend on the machine and its load, so they are printed
and recorded, every run with the machine (CPU, Python, numpy, kernel) and the host's CPU steal
and load during it, and judged only against a baseline of the same machine kind, normalised by
the calibration workload of each run (README "Benchmarks and the timing check").
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from firmware_py.bus.rig import MAX_RATE_HZ
from firmware_py.rt import usage
from firmware_py.rt.params import ParamError, add_params, check, from_args, param
from tools.progress import bar
from tools.timing import check as chk
from tools.timing import plants, schema, suites
from tools.timing.calibration import Calibration
from tools.timing.ratios import target_verdict

SUITES = ("calibration", "kernel", "loop", "plant", "study", "codec", "link", "log", "mavlink", "gains", "rt",
          "hil", "lockstep", "campaign", "gainfuzz")
NATIVE = ("kernel", "loop")
"""the suites that compile the C references"""
INPUT_ERRORS = (chk.BadInput,)


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _suites_problem(text: str) -> str | None:
    bad = [x for x in _names(text) if x not in SUITES + ("all",)]
    if not _names(text):
        return f"no suite named; valid: {', '.join(SUITES)} or all"
    return f"unknown suite {', '.join(bad)}; valid: {', '.join(SUITES)} or all" if bad else None


@dataclass
class BenchOptions:
    """`dsmc bench`'s options, each declared once (firmware_py.rt.params). A measuring run takes
    the suite settings below; `--check` takes them from the baseline (its `config`)."""

    only: str = param("all", help=f"comma-separated suites: {', '.join(SUITES)}", kind="str", check=_suites_problem)
    out: str = param("out/bench", help="output folder", kind="str", path="outdir")
    check: str | None = param(None, help="rerun this baseline's suites with its settings and compare (exit 1 "
                              "naming each regression)", kind="str", path="in", check=chk.bench_problem)
    tolerance: tuple = param((), help="with --check: relative tolerance T of every ratio figure, or PATTERN=T of "
                             f"those matching (repeatable, the last matching wins; default: {chk.TOLERANCES.name}, "
                             "derived from the measured spread)", kind="str", many=True, check=chk.tolerance_problem)
    tolerances: str | None = param(None, help="with --check: the derived tolerances, a `--spread --write` file of "
                                   "the baseline's machine (default: the baseline's name with `baseline` made "
                                   f"`tolerances`, beside it, where there is one, else {chk.TOLERANCES.name})",
                                   kind="str", path="in", check=chk.tolerances_problem)
    any_machine: bool = param(False, help="with --check: judge against a baseline measured on another CPU model or "
                              "core count (its un-normalised figures, the tick's floor and lateness, then mean nothing)")
    retries: int = param(2, help="with --check: measure a suite with a regression again up to this many times; a "
                         "figure regresses only if it does in every attempt", ge=0, le=10)
    spread: tuple = param((), help="derive tolerances from the spread of these bench.json runs (at least two)",
                          kind="str", many=True, spaced=True, path="in", check=chk.bench_problem)
    write: str | None = param(None, help="with --spread: write the tolerances here", kind="str", path="out")
    write_baseline: str | None = param(None, help="with --spread: write the runs' median here as a baseline",
                                       kind="str", path="out")
    table: tuple = param((), help="print the README's Markdown tables of these bench.json runs, or of these "
                         "check.json verdicts (one row each, with the host's steal, busy share and load)", kind="str",
                         many=True, spaced=True, path="in", check=chk.table_problem)
    kernel_rounds: int = param(80, help="kernel suite: blocks of each case", ge=1, le=10_000)
    loop_rates: tuple = param((1000.0, 2000.0, 5000.0, 10000.0), help="loop suite: rates", kind="floats",
                              unit="Hz", gt=0, le=MAX_RATE_HZ)
    loop_seconds: float = param(2.0, help="loop suite: seconds of each loop per rate and variant", unit="s",
                                gt=0, le=600)
    loop_rounds: int = param(2, help="loop suite: the loops of a rate take turns this many times", ge=1, le=100)
    loop_variants: str = param("each", help="loop suite: each (with all RT measures, none, and without each "
                               "granted one), basic (all and none) or auto (all)", choices=("each", "basic", "auto"))
    generous_s: float = param(3.0, help="loop suite: seconds of the 200 Hz counting session", unit="s", gt=0, le=600)
    loop_keep_turns: bool = param(False, help="loop suite: keep every turn's rows in OUT/loop/turns/ (the firmware's "
                                  "with a trace of its sleep: where a late tick lost its time)")
    hil_rates: tuple = param((1000.0, 2000.0, 5000.0), help="rates of the HIL timing sessions", kind="floats",
                             unit="Hz", gt=0, le=MAX_RATE_HZ)
    hil_duration: float = param(10.0, help="seconds per HIL timing session", unit="s", gt=0, le=600)
    hil_cooldown: float = param(20.0, help="idle seconds before each HIL session after the first (the host's "
                                "CPU credit)", unit="s", ge=0, le=600)
    fuzz_files: int = param(1000, help="gainfuzz: mutated gain files", ge=1, le=100_000)
    fuzz_seed: int = param(1, help="gainfuzz: seed of the mutations", ge=0, le=2**32 - 1)

    def validate(self) -> None:
        """Every value (`check`), then how they combine. :raises ParamError: one line."""
        check(self)
        modes = [f for f, v in (("--check", self.check), ("--spread", self.spread), ("--table", self.table)) if v]
        if len(modes) > 1:
            raise ParamError(f"{' and '.join(modes)}: give one of them")
        for flag, v in (("--write", self.write), ("--write-baseline", self.write_baseline)):
            if v and not self.spread:
                raise ParamError(f"{flag} {v}: only with --spread")
        if self.any_machine and not self.check:
            raise ParamError("--any-machine: only with --check")
        if self.tolerance and not self.check:
            raise ParamError(f"--tolerance {self.tolerance[0]!r}: only with --check")
        if self.loop_keep_turns and modes:
            raise ParamError(f"--loop-keep-turns: not with {modes[0]} (a check measures with the baseline's settings, "
                             "and the sleep's trace adds to the tick it judges)")
        if len(self.spread) == 1:
            raise ParamError(f"--spread {self.spread[0]}: needs at least two runs")
        if self.spread:
            first = chk.load_bench(self.spread[0]).get("machine", {})
            for other in self.spread[1:]:
                why = chk.machine_problem(first, chk.load_bench(other).get("machine", {}),
                                          (f"in {self.spread[0]}", "in this one"))
                if why:
                    raise ParamError(f"--spread {other}: {why}: one machine's runs make its tolerances")
        if self.check:
            self.check_suites()

    def check_suites(self) -> list[str]:
        """With --check: the suites to rerun (--only, within the baseline's). :raises ParamError:"""
        assert self.check is not None
        base = chk.load_bench(self.check)
        listed = base.get("config", {}).get("suites", [])
        unknown = [s for s in listed if s not in SUITES]
        if unknown:
            raise ParamError(f"--check {self.check}: unknown suite {', '.join(unknown)}; valid: {', '.join(SUITES)}")
        other = chk.machine_problem(base.get("machine", {}), schema.machine())
        if other and not self.any_machine:
            raise ParamError(f"--check {self.check}: {other}: a baseline belongs to the machine it was measured on "
                             "(make one here: README \"Benchmarks and the timing check\"; or --any-machine)")
        only = listed if self.only == "all" else _names(self.only)
        missing = [s for s in only if s not in listed or s not in base]
        if missing:
            raise ParamError(f"--check {self.check} has no suite {', '.join(missing)} (it has: {', '.join(listed)})")
        return sorted(set(only) | {"calibration"}, key=SUITES.index)

    def config(self) -> dict:
        """bench.json's `config` of a measuring run: the suites and every setting."""
        only = list(SUITES) if "all" in _names(self.only) else _names(self.only)
        return {"suites": sorted(set(only) | {"calibration"}, key=SUITES.index), "kernel_rounds": self.kernel_rounds,
                "loop_rates_hz": list(self.loop_rates), "loop_seconds": self.loop_seconds,
                "loop_rounds": self.loop_rounds, "loop_variants": self.loop_variants, "generous_s": self.generous_s,
                "loop_keep_turns": self.loop_keep_turns, "hil_rates_hz": list(self.hil_rates),
                "hil_duration_s": self.hil_duration, "hil_cooldown_s": self.hil_cooldown,
                "fuzz_files": self.fuzz_files, "fuzz_seed": self.fuzz_seed}


def measure(cfg: dict, out: Path) -> dict:
    """Run `cfg["suites"]` (calibration always, interleaved through the run); bench.json's document."""
    from tools.timing import kernel_suite, loop_suite
    from tools.timing.native import Native, compile_native

    out.mkdir(parents=True, exist_ok=True)
    cpu0, load0 = usage.cpu_times(), usage.host_figures(None, None).get("loadavg_1min")
    cal = Calibration()
    native = compile_native() if any(s in NATIVE for s in cfg["suites"]) else "not needed"
    plant_text = plants.spec_text({k: v if not isinstance(v, dict) else v["requested"]
                                   for k, v in plants.ACTIVE.items()})
    fns = {
        "kernel": lambda: kernel_suite.run(cal, native, rounds=cfg.get("kernel_rounds", 80)),
        "loop": lambda: loop_suite.run(out, cal, native, rates=tuple(cfg["loop_rates_hz"]),
                                       seconds=cfg["loop_seconds"], rounds=cfg["loop_rounds"],
                                       variants=cfg["loop_variants"],
                                       generous_s=cfg["generous_s"], plant=plant_text,
                                       keep_turns=cfg.get("loop_keep_turns", False)),
        "plant": suites.plant, "study": lambda: suites.study(out), "codec": suites.codec, "link": suites.link,
        "log": lambda: suites.log(out), "gains": lambda: suites.gains(out), "rt": suites.rt,
        "hil": lambda: suites.hil(out, cfg["hil_duration_s"], tuple(cfg["hil_rates_hz"]), cfg["hil_cooldown_s"]),
        "lockstep": lambda: suites.lockstep(out), "campaign": lambda: suites.campaign(out),
        "mavlink": suites.mavlink,
        "gainfuzz": lambda: suites.gainfuzz(cfg.get("fuzz_files", 1000), cfg.get("fuzz_seed", 1)),
    }
    doc: dict = {"schema": schema.SCHEMA, "created_unix_s": time.time(), "config": cfg}
    if plants.ACTIVE:
        doc["planted"] = plants.ACTIVE
    wall: dict = {}
    progress = bar(len(cfg["suites"]) - 1, "bench", "suite")
    try:
        cal.block(5)
        for s in cfg["suites"]:
            if s == "calibration":
                continue
            print(f"== {s}", flush=True)
            cal.suite = s
            cal.cpu = loop_suite.BENCH_CPU if s == "loop" else None  # where its loops run (calibration.cpu)
            cal.block(2)
            t0 = time.perf_counter()
            try:
                doc[s] = fns[s]()
            except Exception as exc:  # a failed suite is recorded, the others still run
                doc[s] = {"error": f"{type(exc).__name__}: {exc}"}
            wall[s] = round(time.perf_counter() - t0, 2)
            cal.block(2)
            cal.suite, cal.cpu = "", None
            progress.update(1)
    finally:
        progress.close()
        if isinstance(native, Native):
            native.close()
    doc["calibration"] = cal.figures()
    host = usage.host_figures(cpu0, usage.cpu_times())
    doc["machine"] = schema.machine(host) | {"loadavg_1min_start": load0}
    doc["wall_s"] = wall
    return doc


def ratio_lines(doc: dict) -> list[str]:
    """The firmware loop's lateness over each bare loop's, per rate, with the interval over the
    turns, the typical turn's and the quiet turns' where there were enough of them, and the verdict on
    the figure to reach where one is set (tools/timing/ratios.py)."""
    out = []
    loop = doc.get("loop") if isinstance(doc.get("loop"), dict) else {}
    for rate, per in loop.items():
        fw = per.get("firmware") if isinstance(per, dict) else None
        for name, r in (fw or {}).items():
            if not name.startswith("lateness_ratio_to_"):
                continue
            ref = name.removeprefix("lateness_ratio_to_")
            if not isinstance(r, dict) or r.get("p99") is None:
                continue
            ci = r.get("ci95") or {}
            parts = [f"{name} {r[q]:.3g}" + (f" (95 % {ci[q][0]:.3g}-{ci[q][1]:.3g})" if q in ci else "")
                     for q, name in (("p99", "p99"), ("p999", "p99.9")) if r.get(q) is not None]
            tm = r.get("turn_median") or {}
            if tm.get("p99") is not None and tm.get("p999") is not None:
                parts.append(f"typical turn p99 {tm['p99']:.3g}, p99.9 {tm['p999']:.3g}")
            qt = r.get("quiet") or {}
            if qt.get("p99") is not None and qt.get("p999") is not None:
                aside = qt.get("set_aside") or {}
                parts.append(f"{qt['rounds']} quiet turns p99 {qt['p99']:.3g}, p99.9 {qt['p999']:.3g} (set aside: "
                             f"firmware {len(aside.get('firmware', []))}, {ref} {len(aside.get('reference', []))})")
            out.append(f"loop.{rate} firmware lateness over {ref}, {r['rounds']} turns: {', '.join(parts)}")
            verdict = target_verdict(float(rate), ref, r)
            if verdict:
                out.append(f"loop.{rate} firmware lateness over {ref}: {verdict}")
    return out


def _print_figures(doc: dict) -> None:
    for key, (fig, v) in schema.compared(doc, doc["config"]["suites"]).items():
        print(f"  {key:60s} {v:>14.4g} {fig.unit}")
    for line in ratio_lines(doc):
        print("  " + line)
    m = doc["machine"]
    print(f"  machine: {m['cpu_model']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, "
          f"kernel {m['kernel']}; steal {m.get('steal_pct')} %, load {m.get('loadavg_1min_start')} -> "
          f"{m.get('loadavg_1min')}; calibration python {doc['calibration']['python_ns']['p50']} ns, "
          f"numpy {doc['calibration']['numpy_ns']['p50']} ns")


def run(args: argparse.Namespace) -> int:
    opts = from_args(BenchOptions, args)  # every value checked before anything starts (ParamError: exit 2)
    if opts.spread:
        return _spread(opts)
    if opts.table:
        return _table(opts)
    out = Path(opts.out)
    given = chk.parse_tolerances(opts.tolerance)
    if opts.check:
        base = chk.load_bench(opts.check)
        cfg = dict(base["config"], suites=opts.check_suites())
        tolerances = opts.tolerances or chk.tolerances_beside(opts.check)
        try:  # the pair's tolerances are read before anything is measured: a broken file costs no run
            derived = chk.load_tolerances(tolerances)
        except chk.BadInput as e:
            print(f"dsmc bench: error: {e}", file=sys.stderr)
            return 2
    else:
        cfg = opts.config()
    doc = measure(cfg, out)
    (out / "bench.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")
    _print_figures(doc)
    print(f"wrote {out / 'bench.json'}")
    if not opts.check:
        return 0
    judged = [s for s in cfg["suites"] if s != "calibration"] + ["calibration"]
    try:
        res = chk.compare(base, doc, judged, derived, given)
        attempts = [res]
        for i in range(opts.retries):
            again = sorted({r["key"].split(".")[0] for r in res["regressions"]} - {"calibration"}, key=SUITES.index)
            if not again:
                break
            print(f"dsmc bench --check: {len(res['regressions'])} regressions in {', '.join(again)}: measuring again "
                  f"({i + 1} of {opts.retries})", flush=True)
            redo = measure(dict(cfg, suites=["calibration", *again]), out / f"retry{i + 1}")
            (out / f"retry{i + 1}" / "bench.json").write_text(json.dumps(redo, indent=1, default=str) + "\n")
            attempts.append(chk.compare(base, redo, [*again, "calibration"], derived, given))
            res = dict(res, regressions=chk.merge_attempts(attempts))
    except chk.BadInput as e:
        print(f"dsmc bench: error: {e}", file=sys.stderr)
        return 2
    res = {"schema": chk.CHECK_SCHEMA, **res, "passed": not res["regressions"]}
    res["attempts"] = [{"regressions": [r["key"] for r in a["regressions"]], "steal_pct": a["noise"]["steal_pct"]["now"],
                        "calibration_now_over_baseline": a["noise"]["calibration_now_over_baseline"]} for a in attempts]
    res["baseline"] = str(opts.check)
    res["tolerances"] = str(tolerances)
    res["machine"] = {k: doc.get("machine", {}).get(k) for k in schema.HOST_FIGURES}
    res["created_unix_s"], res["planted"] = doc.get("created_unix_s"), doc.get("planted")
    (out / "check.json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    for r in res["regressions"]:
        ratio = f"ratio {r['ratio']} > 1 + {r['tolerance']}" if r["ratio"] is not None else "counts differ"
        print(f"REGRESSION {r['key']}: baseline {r['baseline']}, now {r['now']} ({ratio})")
    if res["improvements"]:
        best = sorted(res["improvements"], key=lambda r: r["ratio"])
        print(f"NOTE: {len(best)} figures better than the baseline beyond their tolerance, a stale baseline for them "
              f"(a regression back to it would pass): " + ", ".join(f"{r['key']} {r['ratio']}" for r in best[:5])
              + "; regenerate the baseline (README: Tolerances, and the committed baseline)")
    n = res["noise"]
    print(f"dsmc bench --check: {'passed' if res['passed'] else 'FAILED'}: {len(res['regressions'])} regressions of "
          f"{n['judged']} figures judged ({len(n['unjudged'])} not judged), {len(attempts)} attempts; calibration "
          f"now/baseline {n['calibration_now_over_baseline']}; steal {n['steal_pct']}; wrote {out / 'check.json'}")
    return 0 if res["passed"] else 1


def _table(opts: BenchOptions) -> int:
    from tools.timing import tables

    docs = [chk.load_table_input(p) for p in opts.table]
    names = [Path(p).parent.name if Path(p).name in ("bench.json", "check.json") else Path(p).stem for p in opts.table]
    if any(d["schema"] == chk.CHECK_SCHEMA for d in docs):
        if not all(d["schema"] == chk.CHECK_SCHEMA for d in docs):
            print("dsmc bench: error: --table: check.json and bench.json files mixed: one table at a time",
                  file=sys.stderr)
            return 2
        print(tables.checks_table(docs, names))
        return 0
    runs = docs
    print(tables.runs_table(runs, names), end="\n\n")
    if all("kernel" in r for r in runs):
        print(tables.kernel_table(runs), end="\n\n")
    if all("loop" in r for r in runs):
        print(tables.loop_table(runs, names))
    return 0


def _spread(opts: BenchOptions) -> int:
    runs = [chk.load_bench(p) for p in opts.spread]
    names = [str(p) for p in opts.spread]
    try:
        doc = chk.spread(runs, names)
    except chk.BadInput as e:
        print(f"dsmc bench: error: {e}", file=sys.stderr)
        return 2
    for i, st in enumerate(doc.get("sittings", [])):
        print(f"  sitting {i + 1}: {len(st['runs'])} runs{'' if st['used'] else f' (fewer than {chk.MIN_RUNS}: left out)'}")
    for key, sp in doc["spread"].items():
        tol = doc["tolerances"].get(key)
        print(f"  {key:60s} P90/P10 {100 * sp:6.1f} %  max/min {100 * doc['max_over_min'][key]:6.1f} %  "
              f"tolerance {'too noisy' if tol is None else f'{100 * tol:.0f} %'}")
    if opts.write:
        Path(opts.write).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {opts.write}")
    if opts.write_baseline:
        b_runs, b_names = chk.newest_sitting(runs, names)
        Path(opts.write_baseline).write_text(json.dumps(chk.merged_baseline(b_runs, b_names), indent=1) + "\n")
        of = f"the median of {len(b_runs)} runs" + (f", the newest of {len(doc['sittings'])} sittings"
                                                     if "sittings" in doc else "")
        print(f"wrote {opts.write_baseline} ({of})")
    return 0


def register(ap: argparse.ArgumentParser) -> None:
    add_params(ap, BenchOptions)
    ap.set_defaults(func=run)
