"""The firmware loop's lateness over a bare loop's, and how sure the run is of it.

Why an interval: at 1 kHz on this VM the lateness tails are the host's. In the same 20 000
ticks the C loop's p99 ranged from 28 to 85 us between runs minutes apart, and which of the
three loops has the longest tail changes from run to run. A ratio of two such percentiles is
one draw of a wide distribution: 1.59 in one run and 0.55 in the next says nothing about the
code. The loops run in turns, interleaved (loop_suite: round r runs the firmware, the Python
loop and the C loop back to back), so round r of each saw the same phase of the host. That
makes the rounds the unit to resample. Drawing rounds with replacement, the same draw for
both loops, and taking the ratio of the pooled percentiles each time gives a 95 % interval.
If it contains 1, the run cannot tell the firmware from the bare loop. If its lower end is
above a target, the firmware really is later than the target allows, whatever the host did.

With fewer than MIN_ROUNDS rounds no interval is given: two turns of each loop (the
default) do not make one.
"""
from __future__ import annotations

import numpy as np

from firmware_py.logs.stats import PERCENTILES

MIN_ROUNDS = 10
"""turns of each loop below which a bootstrap over the turns has too few distinct draws"""
DRAWS = 1000
"""bootstrap draws: the interval's ends move by ~1 % between seeds at 20 rounds"""
SEED = 20261215
"""a fixed seed: the same rows give the same interval (a report is reproducible)"""


def _pooled_percentiles(rounds: list[np.ndarray], pick: np.ndarray) -> np.ndarray:
    return np.percentile(np.concatenate([rounds[i] for i in pick]), [q for _, q in PERCENTILES])


def lateness_ratio(firmware: dict[int, np.ndarray], reference: dict[int, np.ndarray]) -> dict:
    """{p50, p99, p999}: the firmware's pooled lateness percentile over the reference loop's,
    and `ci95` {p50: [lo, hi], ...} over the rounds both ran (None below MIN_ROUNDS), with
    `rounds`. `firmware` and `reference` map a round's index to its lateness values (ns)."""
    common = sorted(set(firmware) & set(reference))
    out: dict = {k: None for k, _ in PERCENTILES} | {"ci95": None, "rounds": len(common)}
    if not common:
        return out
    fw = [np.asarray(firmware[r], np.float64) for r in common]
    ref = [np.asarray(reference[r], np.float64) for r in common]
    if not all(len(a) for a in fw) or not all(len(a) for a in ref):
        return out
    every = np.arange(len(common))
    num, den = _pooled_percentiles(fw, every), _pooled_percentiles(ref, every)
    for (k, _), a, b in zip(PERCENTILES, num, den):
        out[k] = round(float(a / b), 3) if b > 0 else None
    if len(common) < MIN_ROUNDS:
        return out
    rng = np.random.default_rng(SEED)
    draws = np.empty((DRAWS, len(PERCENTILES)))
    for i in range(DRAWS):
        pick = rng.integers(0, len(common), len(common))
        b = _pooled_percentiles(ref, pick)
        draws[i] = _pooled_percentiles(fw, pick) / np.where(b > 0, b, np.nan)
    lo, hi = np.nanpercentile(draws, [2.5, 97.5], axis=0)
    out["ci95"] = {k: [round(float(a), 3), round(float(b), 3)] for (k, _), a, b in zip(PERCENTILES, lo, hi)}
    return out
