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

Why the quiet turns, and why they are fair: with the rows kept (AMD EPYC, 2026-12-24, 06:25-06:28 UTC,
70 firmware turns of 1 s with the node's sleep and spin timed), the bad turns were spells of the
host: for 1-4 s, 30-100 % of the ticks lost 5-30 us each *inside the spin*, in the
`while t < deadline` loop of clock reads that the firmware and the bare Python loop share, with
200 us of margin still left when it began. One spell ran from tick 720 of one firmware turn on
through the whole of the next one, a process later, and faded in the third: a state of the
machine, not of a process. The same spells hit the C loop's and the Python loop's turns. A spell
of seconds falls on one loop's turn of 1 s and not on the others', and that decides the pooled
ratio. So a turn is *disturbed* when its p99 is more than DISTURBED_FACTOR times its own loop's
typical turn p99 and more than DISTURBED_FLOOR_US; the quiet ratio pools the rounds where neither
loop's turn is disturbed. It is symmetric (either loop's spells are set aside, with their
rounds), and it cannot hide a loop that is later in every tick: that loop's typical turn moves
with it and none of its turns stands out. What it would hide is a fault of the firmware's own
that strikes in a few turns only; `set_aside` names the turns of each loop so that a firmware
set aside more often than the bare loop across runs shows. With fewer than half the rounds
quiet (a noisy host: 8-10 of 20 turns of every loop at 04:57 UTC), there is no quiet ratio:
the run cannot tell, and says so.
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
DISTURBED_FACTOR = 10.0
"""a turn's p99 over its loop's typical turn p99 above which the turn is a spell of the host: on
a quiet host a turn's p99 is within 1.2-4x of its loop's typical one (0.09-0.55 us against
0.12-0.19, six runs of 20 turns), a spell's 6-1300 us"""
DISTURBED_FLOOR_US = 1.0
"""and a p99 above which it must also be (us): where the typical turn is a clock read, 10x of
it is still below any delay the host or the code makes"""
TARGETS = {1000.0: ("spin_python", {"p99": 1.5, "p999": 2.0})}
"""rate (Hz) -> (the bare loop, {percentile: the most the firmware's lateness may be over it}):
the issue's figure to reach for the 1 kHz loop; `target_verdict` judges a run by it"""


def _pooled_percentiles(rounds: list[np.ndarray], pick: np.ndarray) -> np.ndarray:
    return np.percentile(np.concatenate([rounds[i] for i in pick]), [q for _, q in PERCENTILES])


def _pooled_ratio(fw: list[np.ndarray], ref: list[np.ndarray], pick: np.ndarray) -> dict:
    """{p50, p99, p999}: the firmware's pooled percentile over the reference's, over the rounds
    `pick` (None where the reference's is 0)."""
    num, den = _pooled_percentiles(fw, pick), _pooled_percentiles(ref, pick)
    return {k: round(float(a / b), 3) if b > 0 else None for (k, _), a, b in zip(PERCENTILES, num, den)}


def lateness_ratio(firmware: dict[int, np.ndarray], reference: dict[int, np.ndarray]) -> dict:
    """{p50, p99, p999}: the firmware's pooled lateness percentile over the reference loop's,
    `ci95` {p50: [lo, hi], ...} over the rounds both ran, `turn_median` {p50, ...} and `quiet`
    (`_quiet`; all three None below MIN_ROUNDS), with `rounds`. `firmware` and `reference` map a
    round's index to its lateness values (ns)."""
    common = sorted(set(firmware) & set(reference))
    out: dict = {k: None for k, _ in PERCENTILES} | {"ci95": None, "turn_median": None, "quiet": None,
                                                     "rounds": len(common)}
    if not common:
        return out
    fw = [np.asarray(firmware[r], np.float64) for r in common]
    ref = [np.asarray(reference[r], np.float64) for r in common]
    if not all(len(a) for a in fw) or not all(len(a) for a in ref):
        return out
    out.update(_pooled_ratio(fw, ref, np.arange(len(common))))
    if len(common) < MIN_ROUNDS:
        return out
    out["turn_median"] = _turn_median(fw, ref)
    out["quiet"] = _quiet(fw, ref, common)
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


def _disturbed(turns: list[np.ndarray]) -> np.ndarray:
    """Which of one loop's turns are spells of the host (module doc): bool per turn."""
    p99 = np.array([np.percentile(a, 99) for a in turns]) / 1e3
    return (p99 > DISTURBED_FACTOR * np.median(p99)) & (p99 > DISTURBED_FLOOR_US)


def _quiet(fw: list[np.ndarray], ref: list[np.ndarray], rounds: list[int]) -> dict:
    """The pooled ratio over the rounds where neither loop's turn is disturbed: {p50, p99, p999,
    rounds (kept), set_aside {firmware, reference: [round, ...]}}; the percentiles None where
    fewer than half the rounds (or than MIN_ROUNDS) are quiet."""
    d_fw, d_ref = _disturbed(fw), _disturbed(ref)
    keep = np.flatnonzero(~(d_fw | d_ref))
    out: dict = {k: None for k, _ in PERCENTILES} | {
        "rounds": int(len(keep)),
        "set_aside": {"firmware": [rounds[i] for i in np.flatnonzero(d_fw)],
                      "reference": [rounds[i] for i in np.flatnonzero(d_ref)]}}
    if len(keep) < max(MIN_ROUNDS, (len(rounds) + 1) // 2):
        return out
    return out | _pooled_ratio(fw, ref, keep)


def target_verdict(rate_hz: float, reference: str, ratio: dict) -> str | None:
    """The run judged by TARGETS over its quiet turns: "target met" or "target missed" with the
    figures; "target cannot tell" with why where the run has fewer than MIN_ROUNDS turns (two turns
    cannot tell a spell of the host from the code: one spell on either decides the pooled ratio)
    or fewer than half of them quiet; None where no target is set for this rate and loop."""
    ref, limits = TARGETS.get(float(rate_hz), (None, {}))
    if ref != reference or not ratio or ratio.get("p99") is None:
        return None
    quiet = ratio.get("quiet")
    if quiet is None:
        return (f"target cannot tell: {ratio['rounds']} turns, {MIN_ROUNDS} or more needed "
                f"(--loop-rounds 20 --loop-seconds 20)")
    if any(quiet.get(q) is None for q in limits):
        return (f"target cannot tell: {quiet['rounds']} quiet turns of {ratio['rounds']} "
                f"(a noisy host; measure again)")
    shown = ", ".join(f"{q.replace('p999', 'p99.9')} {quiet[q]:.3g} (at most {lim:g})" for q, lim in limits.items())
    ok = all(quiet[q] <= lim for q, lim in limits.items())
    return f"target {'met' if ok else 'missed'} over the {quiet['rounds']} quiet turns of {ratio['rounds']}: {shown}"
