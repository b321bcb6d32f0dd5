"""`dsmc bench --check BASELINE.json`: the verdict of a run against a baseline, and
`dsmc bench --spread RUN.json...`: tolerances derived from the run-to-run spread.

Every figure the schema compares (`schema.compared`) is judged on its own:
    lower/higher  ratio = (now / cal_now) / (base / cal_base) (inverted for higher), cal the
                  figure's calibration workload of each run (`schema.Figure.norm`, p50) taken
                  while the figure's suite ran (the whole run's where a run lacks that: the
                  other processes a suite starts slow the calibration too), and a regression
                  when ratio > 1 + tolerance
    count         a regression when now > baseline (no tolerance: one more is a regression)
A figure the baseline has and the run lacks (a suite that failed) is a regression. A ratio
figure without a tolerance (none derived, none given) is not judged: check.json lists it in
noise.unjudged with why, as it does a `held` figure (schema.py) of a rate the loop did not hold
in one of the two runs, unless a --tolerance names that key exactly (a baseline taken moments
before, in the same regime, as the timing tests take theirs). A suite with a regression is
measured again (`--retries`, default 2) and a figure counts as regressed only if it regressed
in every attempt (`merge_attempts`): this VM has slow phases of seconds to minutes in which
everything runs up to 2x slower, not alike; a change of the code slows every attempt.

Tolerances: `--spread` divides each figure of each run by its calibration and sets tolerance =
max(FLOOR, MARGIN x (P90 / P10 - 1)) over the runs that have it (a `held` figure: the runs that
held its rate), at least MIN_RUNS of them (`runs_with_figure` lists the figures fewer runs had),
rounded up to the percent (the runs' max / min is recorded beside it: a slow phase is what the
retries are for); a figure whose tolerance would exceed CAP is too noisy to judge on this
machine and is recorded as such. The baseline (`merged_baseline`) is the runs' median of each
figure (a `held` figure's over the runs that held its rate, if at least half did): a single run
may have been taken in a fast or a slow phase. tools/bench_tolerances.json and
tools/bench_baseline.json are the committed result (README says from which runs, and the
command).
"""
from __future__ import annotations

import fnmatch
import json
import math
from pathlib import Path

import numpy as np

from tools.timing.schema import HELD_BY, HOST_FIGURES, SCHEMA, compared, flatten, held_problem, value_at

MARGIN = 1.5
FLOOR = 0.05
CAP = 1.0
MIN_RUNS = 5
"""a figure gets a tolerance from the runs that have it, if at least this many do (a figure
added to the bench later than the older runs is judged from the newer ones)"""
TOLERANCES = Path(__file__).resolve().parent.parent / "bench_tolerances.json"


class BadInput(ValueError):
    """A baseline or option that cannot be checked against (exit code 2)."""


CHECK_SCHEMA = SCHEMA + "/check"
TOLERANCES_SCHEMA = SCHEMA + "/tolerances"


def _read(path: str | Path, schemas: tuple[str, ...]) -> dict:
    """The JSON object in `path` if its `schema` is one of `schemas`.
    :raises BadInput: one line naming the problem (unreadable, not JSON, another schema)."""
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as e:
        raise BadInput(f"{path}: cannot read: {e.strerror}") from None
    except ValueError as e:
        raise BadInput(f"{path}: not JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("schema") not in schemas:
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise BadInput(f"{path}: schema {got!r}, expected {' or '.join(map(repr, schemas))}")
    return doc


def _problem_of(load):
    """The option checks' form of a loader: why `path` is not accepted, or None (the message
    without the path, which the option's error names)."""
    def problem(path: str) -> str | None:
        try:
            load(path)
        except BadInput as e:
            return str(e).removeprefix(f"{path}: ")
        return None
    problem.__doc__ = f"Why `path` is not accepted by `{load.__name__}`, or None (the option checks' form)."
    return problem


def load_bench(path: str | Path) -> dict:
    """A bench.json of this schema. :raises BadInput: one line naming the problem."""
    doc = _read(path, (SCHEMA,))
    if doc.get("planted"):
        raise BadInput(f"{path}: a run with planted regressions ({doc['planted']}) is not a baseline")
    return doc


def load_table_input(path: str | Path) -> dict:
    """A bench.json (planted ones too: a table shows what was measured) or a check.json of this
    schema, for `--table`. :raises BadInput: one line naming the problem."""
    return _read(path, (SCHEMA, CHECK_SCHEMA))


bench_problem = _problem_of(load_bench)
table_problem = _problem_of(load_table_input)


def machine_problem(base: dict, here: dict, names: tuple[str, str] = ("there", "here")) -> str | None:
    """How the baseline's machine differs from this one in what moves the un-normalised figures
    (CPU model, core count), or None. This VM has run on an Intel Xeon host and an AMD EPYC one
    (2026-12-23): the 10 kHz tick's floor 18-25 us on the first, 93 us on the second."""
    diffs = [f"{name} {base[k]!r} {names[0]}, {here.get(k)!r} {names[1]}"
             for k, name in (("cpu_model", "CPU"), ("cores", "cores"))
             if k in base and base[k] != here.get(k)]
    return "measured on another machine: " + "; ".join(diffs) if diffs else None


def calibration_of(doc: dict, norm: str, suite: str = "") -> float:
    """The run's calibration figure for `norm` (ns per unit, p50), taken while `suite` ran if
    given (`calibration.by_suite`), else over the whole run; 1.0 for none."""
    if norm == "none":
        return 1.0
    cal = doc.get("calibration", {})
    if suite:
        cal = cal.get("by_suite", {}).get(suite, {})
    v = cal.get(f"{norm}_ns", {}).get("p50")
    if not v:
        raise BadInput(f"the run has no calibration.{norm}_ns.p50 (run the calibration suite with it)")
    return float(v)


def tolerance_for(key: str, derived: dict[str, float], given: list[tuple[str, float]]) -> float | None:
    """--tolerance PATTERN=T (the last matching wins), else the derived one, else None."""
    for pat, tol in reversed(given):
        if fnmatch.fnmatchcase(key, pat):
            return tol
    return derived.get(key)


def tolerance_problem(item: str) -> str | None:
    """Why one --tolerance value (T, or PATTERN=T) cannot be used, or None."""
    _pat, _, val = item.rpartition("=")
    try:
        t = float(val)
    except ValueError:
        return "not a number (give T or PATTERN=T, e.g. 'kernel.*=0.1')"
    return None if t >= 0 and math.isfinite(t) else "must be a finite number >= 0"


def parse_tolerances(items: list[str] | tuple[str, ...]) -> list[tuple[str, float]]:
    """--tolerance T (every ratio figure) or PATTERN=T, each checked by `tolerance_problem`.
    :raises BadInput:"""
    out = []
    for it in items:
        why = tolerance_problem(it)
        if why:
            raise BadInput(f"--tolerance {it!r}: {why}")
        pat, _, val = it.rpartition("=")
        out.append((pat or "*", float(val)))
    return out


def load_tolerances(path: str | Path = TOLERANCES) -> dict[str, float]:
    """The tolerances of a `--spread --write` file ({} if the default one is absent).
    :raises BadInput: one line naming the problem."""
    path = Path(path)
    if path == TOLERANCES and not path.exists():
        return {}
    tols = _read(path, (TOLERANCES_SCHEMA,)).get("tolerances")
    bad = [k for k, v in tols.items() if not isinstance(v, (int, float)) or isinstance(v, bool) or not
           math.isfinite(v) or v < 0] if isinstance(tols, dict) else ["(not an object)"]
    if bad:
        raise BadInput(f"{path}: tolerances {', '.join(map(str, bad[:3]))}: each must be a finite number >= 0")
    return {str(k): float(v) for k, v in tols.items()}


def tolerances_beside(baseline: str | Path) -> Path:
    """The derived tolerances that go with a baseline: the file of its name with `baseline` made
    `tolerances`, in its folder, where there is one (`bench_baseline-amd-epyc.json` ->
    `bench_tolerances-amd-epyc.json`), else the committed default. A baseline and its tolerances
    are one machine's pair, made by one `--spread` command; naming the pair once keeps a check from
    judging one machine's figures by another's spread."""
    baseline = Path(baseline)
    if "baseline" in baseline.name:
        beside = baseline.with_name(baseline.name.replace("baseline", "tolerances"))
        if beside.exists():
            return beside
    return TOLERANCES


tolerances_problem = _problem_of(load_tolerances)


def compare(base: dict, now: dict, suites: list[str], derived: dict[str, float],
            given: list[tuple[str, float]]) -> dict:
    """check.json's document: {passed, regressions, improvements, noise}.

    An improvement is a figure better than the baseline by more than its tolerance
    (ratio < 1 / (1 + tolerance)): it does not fail the check, but it says the baseline is
    stale for that figure, since a later regression back to the baseline's value would pass."""
    b_figs, n_figs = compared(base, suites), compared(now, suites)
    regressions, improvements, judged, unjudged = [], [], 0, {}
    worst: dict = {}
    for key, (fig, bval) in sorted(b_figs.items()):
        nval = n_figs.get(key, (None, None))[1]
        if fig.compare == "count":
            judged += 1
            if nval is None or nval > bval:
                regressions.append({"key": key, "baseline": bval, "now": nval, "ratio": None, "tolerance": 0})
            continue
        tol = tolerance_for(key, derived, given)
        unheld = _unheld(key, base, now, fig.held) if fig.held and all(pat != key for pat, _ in given) else None
        if unheld:
            unjudged[key] = unheld
            continue
        if tol is None:
            unjudged[key] = "no tolerance derived (too noisy on the machine the tolerances came from, or new)"
            continue
        judged += 1
        if nval is None:
            regressions.append({"key": key, "baseline": bval, "now": None, "ratio": None, "tolerance": tol})
            continue
        if not bval or not nval:
            unjudged[key] = "zero in one run: no ratio"
            continue
        s = _common_suite(key, (base, now))
        r = (nval / calibration_of(now, fig.norm, s)) / (bval / calibration_of(base, fig.norm, s))
        if fig.compare == "higher":
            r = 1.0 / r
        worst[key] = round(r, 4)
        if r > 1.0 + tol:
            regressions.append({"key": key, "baseline": bval, "now": nval, "ratio": round(r, 4), "tolerance": tol})
        elif r * (1.0 + tol) < 1.0:
            improvements.append({"key": key, "baseline": bval, "now": nval, "ratio": round(r, 4), "tolerance": tol})
    noise = {
        "calibration_now_over_baseline": {
            n: round(calibration_of(now, n) / calibration_of(base, n), 4) for n in ("python", "numpy")
            if now.get("calibration") and base.get("calibration")},
        "steal_pct": {"baseline": base.get("machine", {}).get("steal_pct"),
                      "now": now.get("machine", {}).get("steal_pct")},
        "loadavg_1min": {"baseline": base.get("machine", {}).get("loadavg_1min"),
                         "now": now.get("machine", {}).get("loadavg_1min")},
        "judged": judged, "unjudged": unjudged,
        "largest_ratios": dict(sorted(worst.items(), key=lambda kv: -kv[1])[:10]),
    }
    return {"passed": not regressions, "suites": suites, "regressions": regressions, "improvements": improvements,
            "noise": noise}


def _common_suite(key: str, docs) -> str:
    """The key's suite if every run in `docs` has a calibration taken while it ran (then each
    is divided by that one), else "" (each by its whole run's): runs compared or pooled must
    be divided alike."""
    suite = key.split(".")[0]
    return suite if all(suite in d.get("calibration", {}).get("by_suite", {}) for d in docs) else ""


def _unheld(key: str, base: dict, now: dict, held: str) -> str | None:
    """Why a `held` figure is not judged (its rate not held in the baseline, or with
    held="both" in either run), or None."""
    for name, doc in (("baseline", base), ("now", now))[: 2 if held == "both" else 1]:
        why = held_problem(doc, key)
        if why:
            return f"{name}: {why}: a tick's work and lateness at a rate the loop does not hold are the host's"
    return None


SITTING_GAP_S = 3600.0
"""runs further apart than this (by `created_unix_s`) are of different sittings (`sittings`)"""


def sittings(runs: list[dict]) -> list[list[int]]:
    """The runs' indices by sitting, oldest sitting first: runs in time order, a new sitting
    where two runs are more than SITTING_GAP_S apart. Within a sitting the code and the host's
    regime are one; between sittings the code may have changed (a faster step moves the
    kernel's figures by more than the tolerances), so spreads are taken within a sitting."""
    order = sorted(range(len(runs)), key=lambda i: runs[i].get("created_unix_s") or 0.0)
    out: list[list[int]] = []
    last = None
    for i in order:
        t = runs[i].get("created_unix_s") or 0.0
        if last is None or t - last > SITTING_GAP_S:
            out.append([])
        out[-1].append(i)
        last = t
    return out


def newest_sitting(runs: list[dict], names: list[str]) -> tuple[list[dict], list[str]]:
    """The runs (and names) of the newest sitting, in the order given: what a baseline is the
    median of (the code as it is now), while its tolerances take every sitting's spread."""
    keep = set(sittings(runs)[-1])
    return [r for i, r in enumerate(runs) if i in keep], [n for i, n in enumerate(names) if i in keep]


def spread(runs: list[dict], names: list[str]) -> dict:
    """The tolerances document from runs of the same suites (module doc). Runs of several
    sittings (`sittings`, each of at least MIN_RUNS runs; fewer are listed and left out): each
    figure's spread within each sitting, and the largest of them sets its tolerance (too noisy
    in one sitting is too noisy)."""
    suites = sorted(set.intersection(*(set(r.get("config", {}).get("suites", [])) for r in runs)))
    groups = sittings(runs)
    used = [g for g in groups if len(g) >= MIN_RUNS] if len(groups) > 1 else groups
    if not used:
        raise BadInput(f"--spread: no sitting has {MIN_RUNS} runs (sittings of {[len(g) for g in groups]} runs, "
                       f"a sitting ends where runs are more than {SITTING_GAP_S:g} s apart)")
    parts = [_spread_within([runs[i] for i in g], suites) for g in used]
    tolerances, too_noisy, spreads, extremes, fewer = {}, {}, {}, {}, {}
    for key in sorted({k for p in parts for k in p["spread"]}):
        have = [p for p in parts if key in p["spread"]]
        widest = max(have, key=lambda p: p["spread"][key])
        spreads[key], extremes[key] = widest["spread"][key], widest["max_over_min"][key]
        if any(key in p["too_noisy"] for p in have):
            too_noisy[key] = max(p["too_noisy"].get(key, 0.0) for p in have)
        else:
            tolerances[key] = max(p["tolerances"][key] for p in have)
    n_used = sum(len(g) for g in used)
    for key in sorted({k for p in parts for k in p["counts"]}):
        n = sum(p["counts"].get(key, 0) for p in parts)
        if n < n_used:
            fewer[key] = n
    doc = {"schema": TOLERANCES_SCHEMA, "margin": MARGIN, "floor": FLOOR, "cap": CAP, "suites": suites,
           "runs": [{"file": n, "created_unix_s": r.get("created_unix_s"),
                     **{k: r.get("machine", {}).get(k) for k in HOST_FIGURES}}
                    for n, r in zip(names, runs)],
           "tolerances": tolerances, "spread": spreads, "max_over_min": extremes, "too_noisy": too_noisy,
           "runs_with_figure": fewer}
    if len(groups) > 1:
        doc["sittings"] = [{"runs": [names[i] for i in sorted(g)], "used": g in used} for g in groups]
    return doc


def _spread_within(runs: list[dict], suites: list[str]) -> dict:
    """One sitting's spread of each figure (value / calibration), and the tolerance it makes."""
    values: dict[str, list[float]] = {}
    for r in runs:
        for key, (fig, v) in compared(r, suites).items():
            if fig.compare in ("lower", "higher") and v and not (fig.held and held_problem(r, key)):
                values.setdefault(key, []).append(v / calibration_of(r, fig.norm, _common_suite(key, runs)))
    tolerances, too_noisy, spreads, extremes = {}, {}, {}, {}
    for key, vs in sorted(values.items()):
        if len(vs) < min(MIN_RUNS, len(runs)):
            continue
        p10, p90 = np.percentile(vs, [10, 90])
        sp = float(p90 / p10 - 1.0)
        spreads[key] = round(sp, 4)
        extremes[key] = round(max(vs) / min(vs) - 1.0, 4)
        tol = max(FLOOR, math.ceil(round(MARGIN * sp * 100, 6)) / 100)
        if tol > CAP:
            too_noisy[key] = round(sp, 4)
        else:
            tolerances[key] = tol
    return {"tolerances": tolerances, "spread": spreads, "max_over_min": extremes, "too_noisy": too_noisy,
            "counts": {k: len(vs) for k, vs in values.items()}}


def merged_baseline(runs: list[dict], names: list[str]) -> dict:
    """One baseline from several runs: every compared figure the median of the runs' own
    (value / calibration), times the runs' median calibration (each the one compare divides
    it by: the calibration taken while its suite ran, where every run has one); a count the
    smallest of the runs' (the host can only add overruns; `counts_varied` names any that
    differed); the rest from the first run."""
    suites = sorted(set.intersection(*(set(r.get("config", {}).get("suites", [])) for r in runs)))
    doc = json.loads(json.dumps(runs[0]))
    norms = ("python", "numpy")
    cal = {n: float(np.median([calibration_of(r, n) for r in runs])) for n in norms}
    for n in norms:
        doc["calibration"][f"{n}_ns"]["p50"] = round(cal[n], 3)
    for suite in list(doc["calibration"].get("by_suite", {})):
        if _common_suite(suite, runs):
            for n in norms:
                doc["calibration"]["by_suite"][suite][f"{n}_ns"]["p50"] = round(
                    float(np.median([calibration_of(r, n, suite) for r in runs])), 3)
        else:  # not every run has it: the baseline is divided by its whole run's, as compare then does
            del doc["calibration"]["by_suite"][suite]
    figs = [compared(r, suites) for r in runs]
    varied: dict = {}
    for key, (fig, v0) in figs[0].items():
        vals = [f[key][1] for f in figs if key in f]
        if len(vals) < len(runs):
            continue
        if fig.compare == "count":
            if any(v != v0 for v in vals):
                varied[key] = vals
            _set(doc, key, min(vals))
            continue
        suite = _common_suite(key, runs)
        pool = _held_pool(runs, key) if fig.held else range(len(runs))
        norm = [figs[i][key][1] / calibration_of(runs[i], fig.norm, suite) for i in pool]
        _set(doc, key, round(float(np.median(norm)) * calibration_of(doc, fig.norm, suite), 6))
    for key in (k for k in flatten(runs[0]) if fnmatch.fnmatchcase(k, HELD_BY)):
        # what `held` is judged by (info, so not merged above): the same runs' median as the held figures'
        with_it = [r for r in runs if isinstance(value_at(r, key), (int, float))]
        pool = _held_pool(with_it, key)
        if pool:
            _set(doc, key, round(float(np.median([value_at(with_it[i], key) for i in pool])), 6))
    doc["counts_varied"] = varied
    doc["merged_from"] = [{"file": n, "created_unix_s": r.get("created_unix_s"),
                           **{k: r.get("machine", {}).get(k) for k in ("steal_pct", "loadavg_1min")}}
                          for n, r in zip(names, runs)]
    doc["config"]["suites"] = suites
    return doc


def _held_pool(runs: list[dict], key: str) -> list[int]:
    """The indices of the runs a `held` figure's baseline is the median of: those whose loop
    held its rate, if at least half did, else all (the baseline then does not hold it either)."""
    held = [i for i, r in enumerate(runs) if not held_problem(r, key)]
    return held if 2 * len(held) >= len(runs) else list(range(len(runs)))


def _set(doc: dict, key: str, value: float) -> None:
    """Set a flattened key's value in a nested doc (no bench.json name holds a dot)."""
    *path, last = key.split(".")
    node = doc
    for p in path:
        node = node[p]
    node[last] = value


def merge_attempts(attempts: list[dict]) -> list[dict]:
    """The regressions of `compare` over repeated attempts: a key regressed only if it did in
    every attempt; reported with its best attempt (the smallest ratio; counts: the first)."""
    keys = set.intersection(*({r["key"] for r in a["regressions"]} for a in attempts))
    out = []
    for key in sorted(keys):
        rs = [r for a in attempts for r in a["regressions"] if r["key"] == key]
        out.append(min(rs, key=lambda r: r["ratio"] if r["ratio"] is not None else math.inf))
    return out
