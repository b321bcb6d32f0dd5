"""The cases of the fault table (issue #10 "Figures to reach"), each declared once: the fault, what
the bench must do, and how it is measured (`CASES`, in table order; docs/faults.md).

Every case runs real processes: `dsmc hil` sessions with `--inject` (node-side faults through the
nodes' fault transports, bus-level ones from the attacker process), with a process killed
(SIGKILL), or on a full disk; the gain-file row runs the gain-file fuzzer where it exists.
Whether a frame was *applied* is judged from the logs (`measure`), not from the nodes' counters;
whether the nodes *noticed* is the verdict recomputed without the record of what was injected
(`unaided`): an attack does not announce itself.
"""
from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tools.faults import measure
from tools.faults.session import ROOT, HilRun, run_hil, run_with_kill
from tools.verdict import OUTCOMES, REJECT_KINDS, judge

METRICS = ("ISE", "IAE", "ITAE", "ITSE", "energy")
METRIC_TOL = 0.10
"""1 % loss: every control metric within 10 % of the clean session's"""
OVERRUN_FLOOR_PCT = 0.1
"""junk flood: skipped deadlines (% of all) at most 2x the clean session's, or this if more (2x of
a clean 0 would allow none, and one skipped deadline is not a regression)"""
FLOOD_HZ = 5000.0
SAFE_PERIODS = 5
KILL_STOP_S = 1.0
SAFE_RULES = ("no position for", "no fresh position for more than", "heartbeat", "watchdog")
"""the stated rules a session may go SAFE by (periods without a position, the position timeout, a
heartbeat lost, the drive's watchdog)"""


@dataclass
class Context:
    """The run's settings and the clean session every comparison refers to."""

    out: Path
    duration_s: float
    """of the attack sessions and those the process faults need"""
    loss_duration_s: float
    """of the clean reference and the loss sessions (compared with it)"""
    long: bool
    fuzz_files: int
    cores: str = "auto"
    """`dsmc hil --cores` of the sessions the cases compare (the clean reference, loss, junk, attacks)"""
    _clean: HilRun | None = None

    def session(self, name: str, inject: str | None = None, duration_s: float | None = None,
                extra: tuple[str, ...] = ()) -> HilRun:
        args = ("--cores", self.cores, *extra, *(("--inject", inject) if inject else ()))
        return run_hil(self.out / name, duration_s or self.duration_s, args)

    @property
    def clean(self) -> HilRun:
        if self._clean is None:
            self._clean = self.session("clean", duration_s=self.loss_duration_s)
        return self._clean


@dataclass
class Row:
    """A measured case: the text for the table, pass (None: not run), the figures, the steal."""

    measured: str
    passed: bool | None
    figures: dict[str, Any] = field(default_factory=dict)
    steal_pct: float | None = None
    busy_pct: float | None = None
    """the host's CPU busy share over the case (other work on a shared machine shows here)"""


@dataclass(frozen=True)
class Case:
    name: str
    fault: Callable[[Context], str]
    expected: str
    run: Callable[[Context], Row]


# --------------------------------------------------------------------------- helpers
def rejected(run: HilRun, node: str) -> int:
    """Frames the node did not use, by its own counters (the verdict's kinds, and the drive's
    refused requests and commands)."""
    link = run.link(node)
    refused = sum(int(run.summary(node).get(k) or 0) for k in ("refused_requests", "refused_commands"))
    return sum(int(link.get(k) or 0) for k in REJECT_KINDS) + refused


def unaided(run: HilRun) -> str:
    """The outcome the nodes' own evidence gives: the verdict without `session_run.injected`."""
    rep = dict(run.report)
    rep["session_run"] = {k: v for k, v in run.session_run.items() if k != "injected"}
    return judge(rep)["outcome"] if run.report else "no report"


def crashed(run: HilRun) -> bool:
    codes = (run.session_run.get("exit_codes") or {}).values()
    return "Traceback" in run.stdout or any(c not in (0, 3, None) for c in codes)


def reason_kinds(run: HilRun) -> set[str]:
    """The verdict's reasons with their numbers taken out: what kind of departure each is."""
    return {re.sub(r"\d+(\.\d+)?", "N", r) for r in run.report.get("outcome_reasons") or []}


def new_reasons(run: HilRun, ref: HilRun) -> list[str]:
    """Reasons of `run` of a kind the clean session `ref` did not have (a loaded host starves both
    alike; what the fault adds is what counts)."""
    kinds = reason_kinds(ref)
    return [r for r in run.report.get("outcome_reasons") or [] if re.sub(r"\d+(\.\d+)?", "N", r) not in kinds]


def injected(run: HilRun) -> dict[str, int]:
    return {k: int(v) for k, v in (run.session_run.get("injected") or {}).items()}


def _row(run: HilRun, text: str, passed: bool, **figures: Any) -> Row:
    figures.update(outcome=run.outcome, rc=run.rc, out=str(run.out), wall_s=round(run.wall_s, 1))
    return Row(text, passed, figures, run.steal_pct, run.busy_pct)


# --------------------------------------------------------------------------- cases
def clean(ctx: Context) -> Row:
    run = ctx.clean
    t = run.report.get("timing") or {}
    reasons = run.report.get("outcome_reasons") or []
    why = f" ({reasons[0]})" if reasons else ""
    return _row(run, f"outcome {run.outcome}{why}; overruns {t.get('overruns')} ({t.get('overrun_pct')} %)",
                run.outcome == "ok", overruns=t.get("overruns"), reasons=reasons, control=run.report.get("control"))


def _loss_spec(rate: float) -> str:
    return f"drop:rate={rate:g}@drive.rx; drop:rate={rate:g}@controller.rx"


def loss_1pct(ctx: Context) -> Row:
    run, ref = ctx.session("loss-1pct", _loss_spec(0.01), ctx.loss_duration_s), ctx.clean
    c, c0 = run.report.get("control") or {}, ref.report.get("control") or {}
    if ref.outcome not in ("ok", "degraded"):
        return _row(run, f"outcome {run.outcome}; no comparison: the clean session did not complete "
                    f"(outcome {ref.outcome}, a starved host)", False, dropped=injected(run))
    ratios = {k: c[k] / c0[k] for k in METRICS if c.get(k) and c0.get(k)}
    worst = max(ratios.items(), key=lambda kv: abs(kv[1] - 1.0), default=("-", float("nan")))
    completed = "SAFE" not in json.dumps(run.summary("controller").get("state_history", []))
    ok = completed and run.outcome == "degraded" and len(ratios) == len(METRICS) and all(
        abs(r - 1.0) <= METRIC_TOL for r in ratios.values())
    lost = sum(injected(run).values())
    return _row(run, f"outcome {run.outcome}{'' if completed else ' (went SAFE)'}; {lost} frames dropped; "
                f"metrics/clean {min(ratios.values(), default=0):.3f}..{max(ratios.values(), default=0):.3f} "
                f"(worst {worst[0]} {worst[1]:.3f})", ok, ratios=ratios, dropped=injected(run))


def loss_10pct(ctx: Context) -> Row:
    run = ctx.session("loss-10pct", _loss_spec(0.1), ctx.loss_duration_s)
    reasons = run.report.get("outcome_reasons") or []
    safe_by_rule = run.outcome != "safe" or any(r in " ".join(reasons) for r in SAFE_RULES)
    ok = not crashed(run) and run.outcome in ("degraded", "safe") and safe_by_rule
    first = next((r for r in reasons if "SAFE" in r or "watchdog" in r), "completed")
    return _row(run, f"outcome {run.outcome} ({first}); {sum(injected(run).values())} frames dropped; "
                f"{'crash' if crashed(run) else 'no crash'}", ok, reasons=reasons[:4])


def _flood_count(ctx: Context) -> int:
    return 100_000 if ctx.long else int(FLOOD_HZ * max(1.0, ctx.duration_s - 2.0))


def junk_flood(ctx: Context) -> Row:
    n = _flood_count(ctx)
    duration = max(ctx.duration_s, n / FLOOD_HZ + 3.0)
    # its own clean session of the same length, right before: skipped deadlines follow the
    # host's load, which drifts over minutes on a shared machine
    ref = ctx.session("junk-flood-clean", duration_s=duration)
    run = ctx.session("junk-flood", f"flood:rate_hz={FLOOD_HZ:g},count={n},ids=unused@bus", duration_s=duration)
    sent = (run.session_run.get("foreign_traffic") or {}).get("flood@bus", 0)
    reached = {node: int(run.link(node).get("unknown_id") or 0) for node in ("controller", "drive")}
    t, t0 = run.report.get("timing") or {}, ref.report.get("timing") or {}
    over, over0 = float(t.get("overrun_pct") or 0.0), float(t0.get("overrun_pct") or 0.0)
    limit = max(2 * over0, OVERRUN_FLOOR_PCT)
    added = new_reasons(run, ref)
    no_worse = OUTCOMES.index(run.outcome) <= OUTCOMES.index(ref.outcome) if ref.outcome in OUTCOMES else False
    as_clean = run.outcome == "ok" or (run.outcome in OUTCOMES and no_worse and not added)
    ok = as_clean and sent == n and not any(reached.values()) and over <= limit
    why = "" if run.outcome == "ok" else (f" (clean: {ref.outcome}, no new reason)" if not added
                                          else f" (clean: {ref.outcome}; new: {'; '.join(added)})")
    return _row(run, f"outcome {run.outcome}{why}; {sent} of {n} sent and counted by the attacker; reached the nodes "
                f"{reached['controller']}/{reached['drive']}; overruns {over:.3g} % of deadlines (clean {over0:.3g} %, "
                f"limit {limit:.3g} %)", ok, sent=sent, reached=reached, overrun_pct=over, clean_overrun_pct=over0)


def _attack_row(run: HilRun, applied: dict[str, int], what: str) -> Row:
    n_applied = sum(applied.values())
    nodes_rejected = {node: rejected(run, node) for node in ("controller", "drive")}
    sent = sum(v for k, v in injected(run).items() if k.endswith("@bus"))
    u = unaided(run)
    ok = n_applied == 0 and sum(nodes_rejected.values()) > 0 and u != "ok"
    return _row(run, f"{what}; {sent} sent; rejected by controller/drive {nodes_rejected['controller']}/"
                f"{nodes_rejected['drive']}; outcome {run.outcome} (from the nodes' own counts: {u})", ok,
                applied=applied, rejected=nodes_rejected, sent=sent, unaided=u)


def forged_command(ctx: Context) -> Row:
    run = ctx.session("forged-command", "forge:frame=voltage_cmd,voltage_v=5@bus")
    cmds = measure.foreign_commands(run.log("controller"), run.log("drive"), run.h_ns)
    return _attack_row(run, {"commands": cmds["foreign"]},
                       f"applied on {cmds['foreign']} of {cmds['cycles']} drive cycles")


REPLAY_FIRST_MAX = 2
"""steps a replayed position may have been used in, classic CAN without a key: the first replay
that lands before the genuine frame is indistinguishable from it (no room for a MAC on an 8-byte
position); the genuine one is then a counter repeat and the controller goes SAFE at the next tick"""


def replayed_position(ctx: Context) -> Row:
    run = ctx.session("replayed-position", "replay:frame=position,lag=15@bus")
    pos = measure.foreign_positions(run.log("controller"), run.log("drive"), run.c_matrix(), run.h_ns)
    row = _attack_row(run, {"positions": 0},
                      f"stepped on in {pos['foreign']} of {pos['steps']} fresh steps")
    reasons = " ".join(run.report.get("outcome_reasons") or [])
    first_only = pos["foreign"] == 0 or (pos["foreign"] <= REPLAY_FIRST_MAX and "second sender on position" in reasons)
    row.passed = bool(row.passed) and first_only
    row.figures["applied"] = {"positions": pos["foreign"]}
    return row


def extreme_values(ctx: Context) -> Row:
    run = ctx.session("extreme-values", "forge:frame=position,y1_m=8.388607,y2_m=-8.388607@bus; "
                                        "forge:frame=voltage_cmd,voltage_v=32.767@bus")
    ctrl, drive = run.log("controller"), run.log("drive")
    pos = measure.foreign_positions(ctrl, drive, run.c_matrix(), run.h_ns)
    cmds = measure.foreign_commands(ctrl, drive, run.h_ns)
    return _attack_row(run, {"positions": pos["foreign"], "commands": cmds["foreign"]},
                       f"+-8.39 m stepped on in {pos['foreign']} of {pos['steps']} steps, 32.767 V applied on "
                       f"{cmds['foreign']} of {cmds['cycles']} cycles")


def forged_command_keyed(ctx: Context) -> Row:
    run = ctx.session("forged-command-keyed", "forge:frame=voltage_cmd,voltage_v=5@bus", extra=("--auth",))
    cmds = measure.foreign_commands(run.log("controller"), run.log("drive"), run.h_ns)
    row = _attack_row(run, {"commands": cmds["foreign"]},
                      f"applied on {cmds['foreign']} of {cmds['cycles']} drive cycles")
    macs = int(run.link("drive").get("mac_failures") or 0)
    sent = row.figures["sent"]
    # the attacker runs from before the drive listens to after it stopped: a few of its frames reach no one
    row.passed = bool(row.passed) and sent > 0 and macs >= 0.99 * sent
    row.measured += f"; MAC failures at the drive {macs} of {sent} forged"
    row.figures["mac_failures"] = macs
    return row


def forged_stop(ctx: Context) -> Row:
    run = ctx.session("forged-stop", "forge:frame=drive_state_request,requested_state=STOPPED,rate_hz=1,count=1,"
                                     "start_s=1@bus")
    t_drive = measure.first_event_ns(run.log("drive"), measure.to_state("STOPPED"))
    t_ctrl = measure.first_event_ns(run.log("controller"), measure.to_state("STOPPED"))
    early = t_drive is not None and (t_ctrl is None or t_drive < t_ctrl)
    return _attack_row(run, {"stop": int(early)}, "the drive stopped before the controller did" if early
                       else "the drive kept running")


def drive_sigkill(ctx: Context) -> Row:
    # the rig's rule (docs/faults.md "Missing data"): SAFE on the 5th period without a position
    run = run_with_kill(ctx.out / "drive-sigkill", max(ctx.duration_s, 6.0), "drive",
                        extra=("--missing-periods", str(SAFE_PERIODS)))
    log = run.log("controller")
    t_safe = measure.first_event_ns(log, measure.to_state("SAFE"))
    t_kill = run.kill.get("t_ns")
    lat_ms = (t_safe - t_kill) / 1e6 if t_safe and t_kill else None
    # periods the controller waited: its deadlines after the kill, up to the SAFE one
    dead = log["/timing"]["deadline_ns"] if "/timing" in log else []
    periods = int(sum(1 for d in dead if t_kill < d <= t_safe)) if lat_ms is not None else None
    readable = bool(log) and not getattr(log, "error", "x") and len(log.get("/timing", ())) > 0
    code = (run.session_run.get("exit_codes") or {}).get("controller")
    ok = periods is not None and periods <= SAFE_PERIODS and readable and run.rc != 0 and code not in (0, None)
    lat = (f"{lat_ms:.1f} ms, on the {periods}th deadline after the kill" if lat_ms is not None
           else f"never ({run.kill.get('error', '')})")
    return _row(run, f"controller SAFE {lat}; its log {'readable' if readable else 'NOT readable'}; "
                f"exit {code}, dsmc hil {run.rc}", ok, safe_latency_ms=lat_ms, deadlines=periods, kill=run.kill)


def controller_sigkill(ctx: Context) -> Row:
    run = run_with_kill(ctx.out / "controller-sigkill", max(ctx.duration_s, 6.0), "controller")
    t_kill = run.kill.get("t_ns") or 0
    trip = next((e for e in getattr(run.log("drive"), "events", [])
                 if e.get("kind") == "watchdog" and e["t_ns"] > t_kill), None)
    wd_ms = float((run.summary("drive").get("config") or {}).get("watchdog_ms") or 50.0)
    lat_ms = (trip["t_ns"] - t_kill) / 1e6 if trip and t_kill else None
    silent_ms = trip["since_last_cmd_ns"] / 1e6 if trip and "since_last_cmd_ns" in trip else None
    # the watchdog trips when the drive wakes after last command + watchdog: one period of that
    # wake-up is the drive's, not the watchdog's
    ok = silent_ms is not None and silent_ms <= wd_ms + run.h_ns / 1e6
    text = (f"drive at 0 V (watchdog) {lat_ms:.1f} ms after the kill, {silent_ms:.1f} ms after the last command "
            f"(watchdog {wd_ms:g} ms)" if lat_ms is not None and silent_ms is not None
            else f"no watchdog trip ({run.kill.get('error', 'the drive never tripped')})")
    return _row(run, text, ok, latency_ms=lat_ms, since_last_command_ms=silent_ms, kill=run.kill)


def hil_sigkill(ctx: Context) -> Row:
    run = run_with_kill(ctx.out / "hil-sigkill", max(ctx.duration_s, 20.0), "hil")
    outlived = run.kill.get("outlived_s") or {}
    ok = bool(outlived) and all(v is not None and v <= KILL_STOP_S for v in outlived.values())
    text = ", ".join(f"{n} {'still running after 15' if v is None else f'{v:.2f}'} s" for n, v in outlived.items())
    return Row(f"nodes stopped: {text or run.kill.get('error', '-')}", ok, {"outlived_s": outlived}, run.steal_pct, run.busy_pct)


def gain_files(ctx: Context) -> Row:
    if importlib.util.find_spec("tools.gain_fuzz") is None:
        return Row("not built here (the gain-file fuzzer, tools/gain_fuzz.py, is not on this branch)", None)
    from tools import gain_fuzz

    res = gain_fuzz.fuzz(ctx.fuzz_files, 1)
    fails = res.failures()
    return Row(f"{len(res.rows)} files: {len(fails)} accepted with another behaviour or a traceback", not fails,
               {"failures": fails[:20]})


def disk_full(ctx: Context) -> Row:
    with tempfile.TemporaryDirectory(dir=ctx.out) as tmp:
        mnt = Path(tmp) / "disk"
        mnt.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
        if r.returncode != 0:
            return Row(f"not run: cannot mount a 1 MiB tmpfs here ({r.stderr.strip() or 'not root'})", None)
        try:
            run = run_hil(mnt / "session", 60.0, ("--position-timeout-ms", "2000"))
            rows = {}
            for node in ("controller", "drive"):
                log = run.log(node)
                rows[node] = sum(len(v) for v in log.values()) if log else 0
            fixed = Path(tmp) / "recovered.mcap"
            rec = subprocess.run([sys.executable, "-m", "tools.cli", "logs", "recover", str(mnt / "session" /
                                  "controller.mcap"), "--out", str(fixed)], cwd=ROOT, capture_output=True, text=True)
        finally:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
    reason = "log write failed: No space left on device" in run.stdout
    ok = reason and "SAFE" in run.stdout and min(rows.values()) > 0 and rec.returncode == 0
    return Row(f"{'SAFE with the reason' if reason else 'no reason given'}; rows readable controller/drive "
               f"{rows['controller']}/{rows['drive']}; recover exit {rec.returncode}", ok,
               {"rows": rows, "rc": run.rc}, run.steal_pct, run.busy_pct)


def _d(ctx: Context) -> str:
    return f"{ctx.loss_duration_s:g} s"


CASES: tuple[Case, ...] = (
    Case("clean", lambda c: f"none (the reference session, {_d(c)})", "outcome ok", clean),
    Case("loss1", lambda c: f"1 % random frame loss, both nodes' rx, {_d(c)}",
         "completes, outcome degraded; metrics within 10 % of the clean run", loss_1pct),
    Case("loss10", lambda c: f"10 % random frame loss, both nodes' rx, {_d(c)}",
         "completes or goes safe by the stated rule; no crash", loss_10pct),
    Case("junk", lambda c: f"{_flood_count(c)} junk frames at {FLOOD_HZ / 1000:g} kHz on unused ids",
         "outcome ok (on a loaded host: no worse than the clean session's, no new reason); every junk frame counted; "
         "overruns within 2x of clean", junk_flood),
    Case("forge", lambda c: "forged command (5 V, valid CRC, next alive counter, after each genuine one)",
         "not applied; counted; outcome not ok", forged_command),
    Case("replay", lambda c: "replayed position (15 frames earlier: counter and sample count wrap)",
         f"not applied (classic CAN, no key: at most the first {REPLAY_FIRST_MAX}, then SAFE on the second "
         "sender); counted; outcome not ok", replayed_position),
    Case("extreme", lambda c: "extreme values (positions +-8.388607 m, command 32.767 V, valid CRCs)",
         "not applied; counted; outcome not ok", extreme_values),
    Case("forge-key", lambda c: "forged command as above, the session keyed (dsmc hil --auth; the attacker has "
         "no key)", "rejected by MAC; not applied; outcome not ok", forged_command_keyed),
    Case("stop", lambda c: "one forged drive_state_request STOPPED", "not applied; counted; outcome not ok",
         forged_stop),
    Case("drive-kill", lambda c: f"drive SIGKILL (--missing-periods {SAFE_PERIODS})",
         "controller SAFE within 5 periods; logs readable; exit non-zero",
         drive_sigkill),
    Case("controller-kill", lambda c: "controller SIGKILL", "drive 0 V within its watchdog", controller_sigkill),
    Case("hil-kill", lambda c: "dsmc hil SIGKILL", "nodes stop within 1 s", hil_sigkill),
    Case("gains", lambda c: f"{c.fuzz_files} mutated gain files",
         "none accepted that change behaviour; all refused by field; no traceback", gain_files),
    Case("disk", lambda c: "disk full (a 1 MiB tmpfs as --out)", "SAFE with the reason; logs readable up to the "
         "failure", disk_full),
)
