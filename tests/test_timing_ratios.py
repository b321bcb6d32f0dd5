"""The firmware-over-bare-loop lateness ratio and its interval over the interleaved turns
(tools/timing/ratios.py): it must tell a loop really later than the bare one from a host that
made one run's tail long, and say nothing where there are too few turns to resample."""
import numpy as np

from tools.timing.ratios import MIN_ROUNDS, lateness_ratio, target_verdict


def _turns(rng, n, scale_us, rounds, stall_round=None, spells=()):
    """`rounds` turns of `n` ticks: exponential lateness, one turn with host stalls in it, and
    in the turns `spells` a spell of the host (module doc of ratios.py): 60 % of the ticks ~20 us
    late."""
    out = {}
    for r in range(rounds):
        a = rng.exponential(scale_us * 1e3, n)
        if r == stall_round:
            a[: n // 20] += 900e3  # 5 % of the turn's ticks ~1 ms late: a slow phase of the host
        if r in spells:
            hit = rng.random(n) < 0.6
            a[hit] += rng.uniform(5e3, 30e3, hit.sum())
        out[r] = a
    return out


def test_same_loop_ratio_near_one_and_interval_contains_it():
    rng = np.random.default_rng(1)
    fw, ref = _turns(rng, 1000, 10, 20), _turns(rng, 1000, 10, 20)
    r = lateness_ratio(fw, ref)
    assert r["rounds"] == 20
    for q in ("p50", "p99", "p999"):
        lo, hi = r["ci95"][q]
        assert lo <= 1.0 <= hi, (q, r)
        assert 0.7 < r[q] < 1.4


def test_a_loop_twice_as_late_is_told_apart():
    rng = np.random.default_rng(2)
    r = lateness_ratio(_turns(rng, 1000, 20, 20), _turns(rng, 1000, 10, 20))
    assert r["ci95"]["p99"][0] > 1.5, r
    assert 1.7 < r["p99"] < 2.3


def test_one_stalled_turn_widens_the_interval_instead_of_deciding():
    """The host stalls one turn of the bare loop: the point p99.9 ratio swings far below 1, and the
    interval, over the turns, reaches from there to the no-stall value (the run cannot tell)."""
    rng = np.random.default_rng(3)
    fw, ref = _turns(rng, 1000, 10, 20), _turns(rng, 1000, 10, 20, stall_round=7)
    r = lateness_ratio(fw, ref)
    assert r["p999"] < 0.2
    lo, hi = r["ci95"]["p999"]
    assert lo < 0.2 and hi > 0.8, r


def test_too_few_turns_no_interval_and_rounds_paired_by_index():
    rng = np.random.default_rng(4)
    fw, ref = _turns(rng, 500, 10, MIN_ROUNDS - 1), _turns(rng, 500, 10, MIN_ROUNDS - 1)
    r = lateness_ratio(fw, ref)
    assert r["ci95"] is None and r["p99"] is not None
    del ref[3]  # that turn of the bare loop failed: only the turns both ran are compared
    assert lateness_ratio(fw, ref)["rounds"] == MIN_ROUNDS - 2
    assert lateness_ratio(fw, {})["p99"] is None


def test_the_bench_prints_and_tables_the_interval():
    from tools.bench import ratio_lines
    from tools.timing.tables import loop_table

    rng = np.random.default_rng(5)
    r = lateness_ratio(_turns(rng, 500, 10, 12), _turns(rng, 500, 10, 12))
    fw = {"lateness_us": {"p50": 0.03, "p99": 40.0, "p999": 300.0}, "overrun_pct": 0.1,
          "exec_us": {"p50": 90.0}, "lateness_ratio_to_spin_python": r}
    doc = {"loop": {"1000": {"firmware": fw, "spin_python": {}, "spin_c": {}}, "200": {"firmware": {}}}}
    line, verdict = ratio_lines(doc)
    assert verdict == "loop.1000 firmware lateness over spin_python: " + target_verdict(1000.0, "spin_python", r)
    lo, hi = r["ci95"]["p99"]
    assert line.startswith("loop.1000 firmware lateness over spin_python, 12 turns: p99 ")
    assert f"(95 % {lo:.3g}-{hi:.3g})" in line
    tm = r["turn_median"]
    qt = r["quiet"]
    assert f"typical turn p99 {tm['p99']:.3g}, p99.9 {tm['p999']:.3g}" in line
    assert line.endswith(f"12 quiet turns p99 {qt['p99']:.3g}, p99.9 {qt['p999']:.3g} "
                         "(set aside: firmware 0, spin_python 0)")
    table = loop_table([doc], ["run"])
    assert f"({lo:.3g}-{hi:.3g})" in table
    assert table.splitlines()[-1].endswith(f"| {tm['p99']:.3g} / {tm['p999']:.3g} | "
                                           f"{qt['p99']:.3g} / {qt['p999']:.3g} (12 of 12) |")


def test_the_typical_turn_ignores_a_stalled_turn_and_sees_a_later_loop():
    """A slow phase on one turn of either loop swings the pooled p99.9 ratio; the median
    over the turns of the per-turn ratio stays near 1. A loop later in every tick is later in
    every turn, and the typical turn shows it as the pooled ratio does."""
    rng = np.random.default_rng(6)
    for fw_stall, ref_stall in ((None, 7), (3, None)):
        fw, ref = _turns(rng, 1000, 10, 20, stall_round=fw_stall), _turns(rng, 1000, 10, 20, stall_round=ref_stall)
        r = lateness_ratio(fw, ref)
        assert r["p999"] > 5 or r["p999"] < 0.2, r                 # the pooled p99.9 is the phase's
        for q in ("p50", "p99", "p999"):
            assert 0.7 < r["turn_median"][q] < 1.4, (q, r)
    r = lateness_ratio(_turns(rng, 1000, 20, 20), _turns(rng, 1000, 10, 20))
    assert 1.7 < r["turn_median"]["p99"] < 2.3, r
    few = MIN_ROUNDS - 1
    assert lateness_ratio(_turns(rng, 500, 10, few), _turns(rng, 500, 10, few))["turn_median"] is None


def test_quiet_turns_set_spells_of_the_host_aside_on_either_side_and_not_a_later_loop():
    """Spells of the host (60 % of a turn's ticks 5-30 us late, seen on this VM for 1-4 s at a
    time) on two turns of the bare loop, or of the firmware: the pooled p99 is the spells', the
    quiet ratio near 1, and the turns set aside are named. A firmware later in every tick, or
    late by the same spell in every turn (a regression of its own), sets nothing aside: the
    quiet ratio shows it."""
    rng = np.random.default_rng(7)
    for fw_sp, ref_sp in (((), (4, 11)), ((2, 15), ())):
        fw = _turns(rng, 1000, 0.1, 20, spells=fw_sp)
        ref = _turns(rng, 1000, 0.1, 20, spells=ref_sp)
        r = lateness_ratio(fw, ref)
        assert r["p99"] > 5 or r["p99"] < 0.2, r                    # the pooled p99 is the spells'
        q = r["quiet"]
        assert q["rounds"] == 18 and q["set_aside"] == {"firmware": list(fw_sp), "reference": list(ref_sp)}, q
        for k in ("p50", "p99", "p999"):
            assert 0.7 < q[k] < 1.4, (k, q)
    r = lateness_ratio(_turns(rng, 1000, 0.2, 20), _turns(rng, 1000, 0.1, 20))
    assert r["quiet"]["rounds"] == 20 and 1.7 < r["quiet"]["p99"] < 2.3, r
    every = tuple(range(20))
    r = lateness_ratio(_turns(rng, 1000, 0.1, 20, spells=every), _turns(rng, 1000, 0.1, 20))
    assert r["quiet"]["rounds"] == 20 and r["quiet"]["p99"] > 50, r


def test_a_noisy_host_gives_no_quiet_ratio_and_no_verdict():
    """More than half the turns of a loop in spells: the run cannot tell, and says so."""
    rng = np.random.default_rng(8)
    r = lateness_ratio(_turns(rng, 1000, 0.1, 20, spells=(1, 3, 5, 7, 9, 11)),
                       _turns(rng, 1000, 0.1, 20, spells=(0, 2, 4, 6, 8)))
    assert r["quiet"]["rounds"] == 9 and r["quiet"]["p99"] is None, r
    assert target_verdict(1000.0, "spin_python", r).startswith("target cannot tell: 9 quiet turns of 20")


def test_the_target_verdict():
    """The issue's 1 kHz figure: the firmware within 1.5x at p99 and 2x at p99.9 of the Python
    loop, over the quiet turns; none from two turns (one spell of the host on either decides
    them); no verdict for another rate or loop."""
    rng = np.random.default_rng(9)
    same = lateness_ratio(_turns(rng, 1000, 0.1, 20, spells=(3,)), _turns(rng, 1000, 0.1, 20))
    assert target_verdict(1000.0, "spin_python", same).startswith("target met over the 19 quiet turns of 20: p99 ")
    later = lateness_ratio(_turns(rng, 1000, 0.3, 20), _turns(rng, 1000, 0.1, 20))
    v = target_verdict(1000.0, "spin_python", later)
    assert v.startswith("target missed over the 20 quiet turns of 20: p99 ") and "(at most 1.5)" in v, v
    two = lateness_ratio(_turns(rng, 1000, 0.1, 2), _turns(rng, 1000, 0.1, 2))
    assert target_verdict(1000.0, "spin_python", two).startswith("target cannot tell: 2 turns, 10 or more needed")
    assert target_verdict(1000.0, "spin_c", same) is None
    assert target_verdict(2000.0, "spin_python", same) is None
