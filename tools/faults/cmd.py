"""`dsmc faults`: run the fault table's cases and print it, expected beside measured.

    dsmc faults                      # every case, short sessions (~3 min on this VM)
    dsmc faults --only junk,forge    # some cases
    dsmc faults --long               # the issue's full figures: 50 s loss sessions, 10^5 junk frames,
                                     # 1000 gain files

Prints a Markdown table (fault | expected | measured | pass | the host's CPU steal and busy share
over the case) and writes `faults.json`
(every figure) and `faults.md` (the table) to `--out`, one folder per session beside them. A
case that cannot run here (no tmpfs without root, a fuzzer not on this branch) says so and
counts as neither pass nor fail. Exit code 0 if every case that ran passed, 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

from firmware_py.rt.params import ParamError, add_params, from_args, param
from firmware_py.rt.usage import cpu_times, host_figures
from tools.faults.cases import CASES, Context, Row

NAMES = tuple(c.name for c in CASES)


def _only_problem(text: str) -> str | None:
    bad = [n for n in (p.strip() for p in text.split(",")) if n and n not in NAMES]
    return f"unknown case {', '.join(bad)}; cases: {', '.join(NAMES)}" if bad else None


@dataclass
class FaultsOptions:
    """`dsmc faults`'s options."""

    out: str = param("out/faults", help="output folder", kind="str", path="outdir")
    only: str | None = param(None, help=f"comma-separated cases: {', '.join(NAMES)}", kind="str",
                             check=_only_problem, default_text="all")
    long: bool = param(False, help="the issue's full figures: 50 s loss sessions, 10^5 junk frames, 1000 gain files")
    duration_s: float = param(6.0, help="seconds of each session (the loss sessions and their clean "
                              "reference: 50 with --long)", unit="s", gt=0, le=3600, flag="--duration")
    fuzz_files: int | None = param(None, help="mutated gain files", ge=1, le=100000,
                                   default_text="200, or 1000 with --long")
    cooldown_s: float = param(2.0, help="idle between sessions (the host's CPU credit)", unit="s", ge=0, le=600)
    cores: str = param("auto", help="dsmc hil --cores of the sessions the cases compare (docs/faults.md: on a "
                       "quiet 2-CPU host split gives the clean 50 s reference its ok)", kind="str",
                       choices=("auto", "split", "shared"))


def table(rows: list[tuple[str, str, Row]]) -> str:
    lines = ["| fault | expected | measured | pass | steal, host busy |", "|---|---|---|---|---|"]
    for fault, expected, r in rows:
        verdict = "not run" if r.passed is None else "yes" if r.passed else "**no**"
        host = f"{r.steal_pct:.1f} %, {r.busy_pct:.0f} %" if r.steal_pct is not None and r.busy_pct is not None else "-"
        lines.append(f"| {fault} | {expected} | {r.measured} | {verdict} | {host} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    try:
        opts = from_args(FaultsOptions, args)
    except ParamError as e:
        print(f"dsmc faults: {e}")
        return 2
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    wanted = {n.strip() for n in opts.only.split(",")} if opts.only else set(NAMES)
    duration = opts.duration_s
    ctx = Context(out, duration, 50.0 if opts.long else duration, opts.long,
                  opts.fuzz_files or (1000 if opts.long else 200), opts.cores)
    rows: list[tuple[str, str, Row]] = []
    record: dict = {"duration_s": duration, "loss_duration_s": ctx.loss_duration_s, "long": opts.long,
                    "cores": opts.cores, "cases": {}}
    a = cpu_times()
    for i, case in enumerate(c for c in CASES if c.name in wanted):
        if i and opts.cooldown_s:
            time.sleep(opts.cooldown_s)
        print(f"== {case.name}", flush=True)
        try:
            row = case.run(ctx)
        except Exception as exc:  # a case that fails to run is a failed row, the others still run
            row = Row(f"the case failed to run: {type(exc).__name__}: {exc}", False)
        fault = case.fault(ctx)
        rows.append((fault, case.expected, row))
        record["cases"][case.name] = {"fault": fault, "expected": case.expected, "measured": row.measured,
                                      "passed": row.passed, "steal_pct": row.steal_pct, "busy_pct": row.busy_pct,
                                      "figures": row.figures}
        print(f"   {row.measured} -> {'not run' if row.passed is None else 'pass' if row.passed else 'FAIL'}",
              flush=True)
    record["host"] = host_figures(a, cpu_times())
    text = table(rows)
    print(text)
    h = record["host"]
    print(f"host over the run: steal {h.get('steal_pct')} %, busy {h.get('busy_pct')} %, load {h.get('loadavg_1min')}")
    (out / "faults.md").write_text(text + "\n")
    (out / "faults.json").write_text(json.dumps(record, indent=1, default=str))
    print(f"wrote {out / 'faults.md'} and {out / 'faults.json'}")
    return 0 if all(r.passed is not False for _, _, r in rows) else 1


def register(ap: argparse.ArgumentParser) -> None:
    add_params(ap, FaultsOptions)
    ap.set_defaults(func=run)
