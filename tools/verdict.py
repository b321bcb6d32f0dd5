"""The verdict of a HIL session: `ok`, `degraded`, `safe` or `aborted`, with every reason.

A bench exists to find failures; it must never report a broken run as a good one. So a
session is `ok` only when nothing on the bus, in the nodes or in the logs departed from a clean
run, and each departure is named with its count. The rules, strictest first:

* `aborted`: the session did not run to its end: no controller log or no tick in it, the
  controller never reached RUNNING, a node crashed or was killed (an exit code other than 0 or
  3), `dsmc hil` was interrupted or timed out.
* `safe`: a supervisor went SAFE (the controller's history, or the drive's: watchdog trips,
  faults of its own).
* `degraded`: it ran to its end, but not cleanly: frames rejected by either node (by kind),
  a second sender's frame refused (`counter_reused`), frames lost (alive-counter gaps), more
  than `LATE_SAMPLES_PCT_MAX` % of the positions refused as more than a period late, log
  records lost, more than `OVERRUN_PCT_MAX` % of the
  deadlines skipped, more than `UNCORRECTED_PCT_MAX` % of the steps on a prediction that no late
  position corrected (a starved link), lockstep commands that answered no current position (a
  second sender), state requests the drive refused, faults injected on purpose.
* `ok`: none of the above.

`dsmc hil` exits with `EXIT_CODES[outcome]` and prints the outcome and its first reasons in one
line; report.json carries `outcome`, `outcome_reasons` and `outcome_counts`.
"""
from __future__ import annotations

from typing import Any

OUTCOMES = ("ok", "degraded", "safe", "aborted")
EXIT_CODES = {"ok": 0, "degraded": 4, "safe": 3, "aborted": 1}
"""dsmc hil's exit code per outcome (2 stays for bad input, before anything started)"""
OVERRUN_PCT_MAX = 1.0
"""more deadlines skipped than this share is a starved loop, not a clean run"""
UNCORRECTED_PCT_MAX = 1.0
"""more steps than this share on an uncorrected prediction is a starved link"""
REJECT_KINDS = ("crc_errors", "bad_length", "unknown_id", "out_of_range", "counter_repeats", "wrong_sequence",
                "mac_failures", "bus_errors", "implausible", "conflicting_commands", "stale_syncs")
"""the counters of frames not used: the Link's (firmware_py.bus.link.LinkStats), the controller's
(firmware_py.measurement: implausible) and the drive's (plant_sim.drive_guard: implausible,
conflicting_commands, stale_syncs); a node's summary has those it keeps under `link`"""
LATE_SAMPLES_PCT_MAX = UNCORRECTED_PCT_MAX
"""more positions than this share of the steps refused as too late (`stale_samples`: a sample
count of neither this window nor the last, i.e. more than a period late) is a starved drive. A
forgery is not hidden in that share: a forged position with the next counter and a wrong sample
count is refused as stale too, but then the genuine frame with the same counter comes and is
counted as `counter_reused` (firmware_py.bus.link), which has no tolerance, while a late frame
is the only one with its counter"""


def _link(summary: dict | None) -> dict:
    link = (summary or {}).get("link")
    return link if isinstance(link, dict) else {}


def judge(rep: dict[str, Any]) -> dict[str, Any]:
    """The verdict of a report (`tools.report.build_report`'s dict, with `nodes` and, from
    `dsmc hil`, `session_run`): {outcome, reasons, counts}."""
    nodes = rep.get("nodes") or {}
    ctrl, drive = nodes.get("controller") or {}, nodes.get("drive") or {}
    run = rep.get("session_run") or {}
    timing = rep.get("timing") or {}
    aborted: list[str] = []
    safe: list[str] = []
    degraded: list[str] = []
    counts: dict[str, int] = {}

    def count(key: str, n: Any) -> int:
        n = int(n or 0)
        if n:
            counts[key] = counts.get(key, 0) + n
        return n

    if not timing.get("ticks"):
        aborted.append("the controller logged no tick")
    history = [h.get("to") for h in ctrl.get("state_history", [])]
    if ctrl and "RUNNING" not in history:
        aborted.append(f"the controller never ran ({ctrl.get('exit_reason') or 'no reason given'})")
    for name, code in (run.get("exit_codes") or {}).items():
        if code not in (0, 3, None):
            aborted.append(f"the {name} node exited with code {code}")
    if run.get("interrupted"):
        aborted.append("the session was interrupted")
    if run.get("timed_out"):
        aborted.append("the controller did not finish in time")
    for name, truncated in (rep.get("truncated") or {}).items():
        if truncated:
            degraded.append(f"the {name} log has no footer (its node or logger died, or the disk filled)")

    if "SAFE" in history:
        safe_reason = next((h.get("reason") for h in ctrl["state_history"] if h.get("to") == "SAFE"), "")
        safe.append(f"the controller went SAFE: {safe_reason}")
    if count("drive_watchdog_trips", drive.get("watchdog_trips")):
        safe.append(f"the drive's watchdog tripped {drive['watchdog_trips']} time(s)")
    if count("drive_intrusions", _link(drive).get("intrusions")):
        safe.append("the drive went SAFE on a second sender on voltage_cmd (two commands a period, "
                    f"{drive['link']['intrusions']} time(s))")
    if count("drive_faults", drive.get("faults")):
        safe.append(f"the drive had {drive['faults']} fault(s)")

    for node, summary in (("controller", ctrl), ("drive", drive)):
        link = _link(summary)
        for kind in REJECT_KINDS:
            n = count(f"{node}.{kind}", link.get(kind))
            if n:
                degraded.append(f"the {node} rejected {n} frame(s): {kind.replace('_', ' ')}")
        n = count(f"{node}.second_sender", link.get("counter_reused"))
        if n:
            degraded.append(f"the {node} took {n} frame(s) with the counter of a frame it had refused: a second "
                            "sender (the refused frame a forgery or replay)")
        n = count(f"{node}.frames_lost", link.get("counter_jumps"))
        if n:
            degraded.append(f"the {node} missed {n} frame(s) (alive-counter gaps)")
    lost = count("records_lost", rep.get("records_dropped")) + count(
        "records_lost", (ctrl.get("log") or {}).get("lost"))
    if lost:
        degraded.append(f"{lost} log record(s) lost")
    pct = float(timing.get("overrun_pct") or 0.0)
    if pct > OVERRUN_PCT_MAX:
        count("deadlines_skipped", timing.get("overruns"))
        degraded.append(f"{pct:.2f} % of the deadlines skipped (a starved loop: > {OVERRUN_PCT_MAX:g} %)")
    steps = int(ctrl.get("steps") or 0)
    late = int(_link(ctrl).get("stale_samples") or 0)
    if late and (not steps or 100.0 * late / steps > LATE_SAMPLES_PCT_MAX):
        count("controller.stale_samples", late)
        degraded.append(f"the controller refused {late} position(s) as more than a period late "
                        f"({100.0 * late / max(steps, 1):.2f} % of {steps} steps: a starved drive)")
    uncorrected = int(ctrl.get("predicted_steps") or 0) - int(ctrl.get("late_corrected") or 0)
    if steps and 100.0 * uncorrected / steps > UNCORRECTED_PCT_MAX:
        count("uncorrected_predictions", uncorrected)
        degraded.append(f"{uncorrected} step(s) on an uncorrected prediction ({100.0 * uncorrected / steps:.2f} % "
                        f"of {steps}: a starved link)")
    for key, what in (("refused_requests", "state request(s) the drive refused"),
                      ("stale_commands", "lockstep command(s) that answered no current position")):
        n = count(f"drive.{key}", drive.get(key))
        if n:
            degraded.append(f"{n} {what}")
    injected = {k: int(v) for k, v in (run.get("injected") or {}).items() if v}
    if injected:
        counts.update({f"injected.{k}": v for k, v in injected.items()})
        degraded.append("faults injected: " + ", ".join(f"{k} {v}" for k, v in sorted(injected.items())))

    outcome = "aborted" if aborted else "safe" if safe else "degraded" if degraded else "ok"
    return {"outcome": outcome, "reasons": aborted + safe + degraded, "counts": counts}


def one_line(verdict: dict[str, Any], limit: int = 3) -> str:
    """The verdict in one line: the outcome and its first reasons."""
    reasons = verdict["reasons"]
    if not reasons:
        return "outcome ok"
    more = f"; +{len(reasons) - limit} more in report.json" if len(reasons) > limit else ""
    return f"outcome {verdict['outcome']}: " + "; ".join(reasons[:limit]) + more
