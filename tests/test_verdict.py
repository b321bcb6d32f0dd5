"""The verdict of a session (tools/verdict.py): never a broken run reported as a good one."""
from __future__ import annotations

import copy

import pytest

from tools.verdict import EXIT_CODES, judge, one_line

CLEAN = {
    "timing": {"ticks": 10001, "overruns": 2, "overrun_pct": 0.02},
    "truncated": {"controller": False, "drive": False},
    "records_dropped": 0,
    "nodes": {
        "controller": {"state_history": [{"to": "WAITING_FOR_DRIVE"}, {"to": "ARMED"}, {"to": "RUNNING"},
                                         {"to": "STOPPED", "reason": "duration reached"}],
                       "steps": 10001, "predicted_steps": 20, "late_corrected": 18,
                       "link": {"crc_errors": 0, "counter_jumps": 0}, "log": {"lost": 0}},
        "drive": {"watchdog_trips": 0, "faults": 0, "refused_requests": 0, "link": {"counter_jumps": 0}},
    },
    "session_run": {"exit_codes": {"drive": 0, "controller": 0}},
}


def changed(path: str, value):
    rep = copy.deepcopy(CLEAN)
    node = rep
    *parents, last = path.split(".")
    for p in parents:
        node = node[p]
    node[last] = value
    return rep


def test_a_clean_run_is_ok_with_no_reason():
    v = judge(CLEAN)
    assert v == {"outcome": "ok", "reasons": [], "counts": {}}
    assert one_line(v) == "outcome ok" and EXIT_CODES["ok"] == 0


@pytest.mark.parametrize("path, value, words", [
    ("nodes.drive.link", {"counter_jumps": 7}, "drive missed 7 frame(s)"),
    ("nodes.controller.link", {"crc_errors": 3}, "controller rejected 3 frame(s): crc errors"),
    ("nodes.controller.link", {"counter_repeats": 2}, "counter repeats"),
    ("records_dropped", 5, "5 log record(s) lost"),
    ("nodes.controller.link", {"stale_samples": 101}, "refused 101 position(s) as more than a period late"),
    ("nodes.controller.link", {"stale_samples": 1, "counter_reused": 1}, "a second sender"),
    ("nodes.drive.link", {"counter_reused": 2}, "the drive took 2 frame(s) with the counter of a frame it had"),
    ("timing.overrun_pct", 2.5, "2.50 % of the deadlines skipped"),
    ("nodes.controller.predicted_steps", 500, "482 step(s) on an uncorrected prediction"),
    ("nodes.drive.refused_requests", 1, "state request(s) the drive refused"),
    ("session_run.injected", {"drop": 12}, "faults injected: drop 12"),
    ("truncated.drive", True, "the drive log has no footer"),
])
def test_every_departure_from_a_clean_run_degrades_it_and_is_named(path, value, words):
    v = judge(changed(path, value))
    assert v["outcome"] == "degraded"
    assert any(words in r for r in v["reasons"]), v["reasons"]


def test_a_few_positions_more_than_a_period_late_are_the_hosts_not_a_departure():
    """1 of 10001 positions two periods late (seen in every 10 s session on this 2-core VM)
    is within the share a starved link is allowed; with a frame that reused its counter it is not."""
    assert judge(changed("nodes.controller.link", {"stale_samples": 100}))["outcome"] == "ok"
    assert judge(changed("nodes.controller.link", {"stale_samples": 1, "counter_reused": 1}))["outcome"] == "degraded"


def test_a_supervisor_that_went_safe_makes_the_run_safe_whatever_else():
    rep = changed("nodes.controller.state_history",
                  [{"to": "RUNNING"}, {"to": "SAFE", "reason": "drive heartbeat lost for more than 500 ms"},
                   {"to": "STOPPED"}])
    rep["nodes"]["drive"]["link"] = {"counter_jumps": 4}
    v = judge(rep)
    assert v["outcome"] == "safe" and v["reasons"][0] == ("the controller went SAFE: drive heartbeat lost for "
                                                         "more than 500 ms")
    assert judge(changed("nodes.drive.watchdog_trips", 1))["outcome"] == "safe"
    assert judge(changed("nodes.drive.faults", 2))["outcome"] == "safe"


@pytest.mark.parametrize("path, value", [
    ("session_run.exit_codes", {"drive": -9, "controller": 3}),
    ("session_run.interrupted", True),
    ("timing.ticks", 0),
    ("nodes.controller.state_history", [{"to": "WAITING_FOR_DRIVE"}, {"to": "STOPPED"}]),
])
def test_a_run_that_did_not_run_to_its_end_is_aborted(path, value):
    assert judge(changed(path, value))["outcome"] == "aborted"


def test_the_one_line_names_the_first_reasons_and_how_many_more():
    rep = changed("nodes.drive.link", {"counter_jumps": 1, "crc_errors": 1, "bad_length": 1, "unknown_id": 1})
    line = one_line(judge(rep), limit=2)
    assert line.startswith("outcome degraded: ") and "+2 more in report.json" in line
