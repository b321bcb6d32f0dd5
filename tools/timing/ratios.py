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

Why a typical turn beside the pooled ratio: on a quiet host the bare loops' own lateness is a
clock read (AMD EPYC, 2026-12-24: p99 0.10-0.19 us in a turn of 1000 ticks, the firmware's
0.09-0.16), and a slow phase of the host that makes 1 % of one turn's ticks a few us late sets
that loop's pooled p99 of 20 turns by itself. In 10 runs of 20 turns the pooled ratio met the
target in 6 and swung from 0.006 to 103; which loop the phase fell on decided it. `turn_median`
is the median over the turns of the firmware's percentile in a turn over the bare loop's in
the same round: a loop that is later in every tick (a regression) is later in every turn and
moves it, a phase on a few turns does not. It does not replace the pooled ratio: a delay
rarer than once a turn hides from it and shows in the pooled p99.9.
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
    `ci95` {p50: [lo, hi], ...} over the rounds both ran and `turn_median` {p50, ...} (both None
    below MIN_ROUNDS), with `rounds`. `firmware` and `reference` map a round's index to its
    lateness values (ns)."""
    common = sorted(set(firmware) & set(reference))
    out: dict = {k: None for k, _ in PERCENTILES} | {"ci95": None, "turn_median": None, "rounds": len(common)}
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
    out["turn_median"] = _turn_median(fw, ref)
    rng = np.random.default_rng(SEED)
    draws = np.empty((DRAWS, len(PERCENTILES)))
    for i in range(DRAWS):
        pick = rng.integers(0, len(common), len(common))
        b = _pooled_percentiles(ref, pick)
        draws[i] = _pooled_percentiles(fw, pick) / np.where(b > 0, b, np.nan)
    lo, hi = np.nanpercentile(draws, [2.5, 97.5], axis=0)
    out["ci95"] = {k: [round(float(a), 3), round(float(b), 3)] for (k, _), a, b in zip(PERCENTILES, lo, hi)}
    return out


def _turn_median(fw: list[np.ndarray], ref: list[np.ndarray]) -> dict:
    """{p50, p99, p999}: the median over the rounds of the firmware's percentile in its turn over
    the reference's in the same round (module doc: why), over the rounds where the reference's
    is above 0; None where none is."""
    qs = [q for _, q in PERCENTILES]
    num = np.array([np.percentile(a, qs) for a in fw])
    den = np.array([np.percentile(b, qs) for b in ref])
    out: dict = {}
    for j, (k, _) in enumerate(PERCENTILES):
        held = den[:, j] > 0
        out[k] = round(float(np.median(num[held, j] / den[held, j])), 3) if held.any() else None
    return out
