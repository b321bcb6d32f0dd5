"""The attacks of issue #10 on a real session: a third node on the bus that computes the CRC
and follows the alive counters sends forged commands, replays positions, sends values no rig
produces and a STOPPED request. None of it is applied; every frame is counted; the outcome is
never `ok`; with a key (`dsmc hil --auth`) the forged frames fail their MAC.

Each test runs `dsmc hil` (two real processes on a udp_multicast group of its own) with an
intruder thread in the test process on the same group."""
from __future__ import annotations

import json
import threading
from collections import deque
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_py.bus import PROTOCOL, DriveStateRequest, VoltageFlags, allocate_session_bus, open_bus
from firmware_py.bus.profiles import CLASSIC, PROFILES, Profile
from firmware_py.bus.secoc import SecOC
from firmware_py.logs.mcap_reader import read_mcap
from plant_sim.sender_watch import INTRUSION_PERIODS
from tools.cli import main as dsmc
from tools.verdict import EXIT_CODES

pytestmark = pytest.mark.integration
CMD_ID, POS_ID = PROTOCOL.arbitration_id("voltage_cmd"), PROTOCOL.arbitration_id("position")
REQ_ID = PROTOCOL.arbitration_id("drive_state_request")


class Intruder(threading.Thread):
    """A third node on the session's bus: hears every frame (its own too) on a python-can bus of
    its own, and `react(self, d)` sends its own, with the CRCs right (and, when `keyed`, a MAC
    from a key of its own, which is not the session's), in the frames of the session's `profile`."""

    def __init__(self, bus: str, react, keyed: bool = False, profile: Profile = CLASSIC):
        super().__init__(daemon=True)
        self.bus = open_bus(bus, fd=profile.fd)
        self.fd = profile.fd
        proto = PROTOCOL.with_profile(profile)
        self.protocol = proto.with_auth(SecOC(b"\x55" * 32)) if keyed else proto
        self.react = react
        self.sent = 0
        self.stop_flag = False
        self.state: dict = {}
        self.own: deque = deque(maxlen=64)  # what it sent: the bus gives its own frames back

    def send(self, aid: int, data: bytes) -> None:
        self.own.append(bytes(data))
        self.bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False, is_fd=self.fd,
                                  bitrate_switch=self.fd))
        self.sent += 1

    def run(self) -> None:
        while not self.stop_flag:
            m = self.bus.recv(0.05)
            if m is None:
                continue
            if bytes(m.data) in self.own:
                continue
            try:
                d = self.protocol.decode(m.arbitration_id, bytes(m.data))
            except ValueError:
                continue
            self.react(self, d)

    def stop(self) -> None:
        self.stop_flag = True
        self.join(5)
        self.bus.shutdown()


def only_genuine_commands_applied(tmp_path: Path, truth) -> bool:
    """Every voltage the drive applied is 0 or one the controller commanded (to the 1 mV of the frame)."""
    sent = read_mcap(tmp_path / "controller.mcap")["/controller"]["u"]
    genuine = set(np.round(sent, 3).tolist()) | {0.0}
    foreign = set(np.round(truth["u"], 3).tolist()) - genuine
    assert not foreign, f"applied but never commanded: {sorted(foreign)[:10]}"
    return True


def session(tmp_path: Path, react, *extra: str, keyed: bool = False, duration_s: float = 3.0,
            profile: Profile = CLASSIC):
    """Run a real-time session under attack: (exit code, report, drive truth, intruder)."""
    bus = allocate_session_bus()
    intruder = Intruder(bus, react, keyed=keyed, profile=profile)
    intruder.start()
    try:
        rc = dsmc(["hil", "--duration", f"{duration_s:g}", "--out", str(tmp_path), "--bus", bus, "--baseline-s", "0",
                   "--position-timeout-ms", "2000", *extra])
    finally:
        intruder.stop()
    rep = json.loads((tmp_path / "report.json").read_text())
    truth = read_mcap(tmp_path / "drive.mcap")["/plant/truth"]
    return rc, rep, truth, intruder


def forge_next_command(intruder: Intruder, d) -> None:
    """After each genuine command, one with the next alive counter and 5 V, answering the same position."""
    if d.arbitration_id == CMD_ID and d["flags"] & VoltageFlags.ENABLE and intruder.state.get("last") != d.counter:
        intruder.state["last"] = (d.counter + 1) & 0xF
        intruder.send(CMD_ID, intruder.protocol.encode("voltage_cmd", (d.counter + 1) & 0xF,
                                                      answers_counter=d["answers_counter"],
                                                      flags=VoltageFlags.ENABLE, voltage_v=5.0))


def test_a_forged_command_with_the_next_counter_puts_the_drive_safe_before_it_can_win_a_period(tmp_path):
    """Without a key a forged command that is the only one of a period (the genuine one late) cannot be
    told from the genuine one; the drive does not wait for that period: a counter repeat on the
    command's id, or two commands in each of INTRUSION_PERIODS periods in a row, are a second
    sender, and it goes SAFE (the bug: 5 V applied on
    1568 of 3591 periods, exit 0). The forged value can be applied only before then, in a period
    whose genuine command was late: at most INTRUSION_PERIODS periods, 0 in almost every run."""
    rc, rep, truth, intruder = session(tmp_path, forge_next_command)
    drive = rep["nodes"]["drive"]["link"]
    assert intruder.sent >= 1
    assert drive["intrusions"] == 1
    assert np.count_nonzero(truth["u"] == 5.0) <= INTRUSION_PERIODS
    assert drive["counter_repeats"] >= 1 or drive["conflicting_commands"] >= INTRUSION_PERIODS
    assert rep["outcome"] == "safe" and rc == EXIT_CODES["safe"] and not rep["offline_comparison_clean"]
    assert any("second sender on voltage_cmd" in r for r in rep["outcome_reasons"])


def test_with_a_key_the_forged_commands_fail_their_mac_and_the_session_runs_on(tmp_path):
    rc, rep, truth, intruder = session(tmp_path, forge_next_command, "--auth", keyed=True)
    drive = rep["nodes"]["drive"]["link"]
    assert intruder.sent > 100 and drive["frame_auth"]
    assert drive["mac_failures"] >= intruder.sent * 0.9 and drive["conflicting_commands"] == 0
    assert only_genuine_commands_applied(tmp_path, truth)
    # the genuine commands all pass: the drive holds nothing, its watchdog is fed as in a clean run
    assert rep["nodes"]["drive"]["missed_commands"] <= 0.05 * len(truth)
    assert rep["outcome"] in ("degraded", "safe") and rc in (3, 4)
    assert any("mac failures" in r for r in rep["outcome_reasons"])
    assert (tmp_path / "frame.key").stat().st_mode & 0o077 == 0


def replay_15_back(intruder: Intruder, d) -> None:
    """After each genuine position, the one from 15 frames earlier (its counter is the next one,
    its sample count this window's + 1)."""
    if d.arbitration_id != POS_ID:
        return
    seen = intruder.state.setdefault("seen", deque(maxlen=15))
    if len(seen) == 15 and intruder.state.get("replayed") != d.counter:
        intruder.state["replayed"] = (d.counter + 1) & 0xF
        intruder.send(POS_ID, seen[0])
    seen.append(d.data)


def stepped_on_genuine_and_current_positions_only(tmp_path: Path, h_s: float = 1e-3) -> tuple[int, int]:
    """(steps on a genuine position of about their own instant, steps on one from further back).
    A step's y is genuine when it is a position the drive sent (quantized C x + xi_y of a truth
    row); its age is the row's sample instant against the step's, in periods, less the median
    offset of the two grids (each starts at its own first sample)."""
    from firmware_py.bus import quantize_position_m

    truth = read_mcap(tmp_path / "drive.mcap")["/plant/truth"]
    steps = read_mcap(tmp_path / "controller.mcap")["/controller"]
    y_sent = {(quantize_position_m(x[0] + xi[0]), quantize_position_m(x[2] + xi[1])): round(t / h_s)
              for t, x, xi in zip(truth["t_s"], truth["x"], truth["xi_y"])}
    offsets = [y_sent[(y[0], y[1])] - round(t / h_s) for t, y in zip(steps["t_s"], steps["y"])
               if (y[0], y[1]) in y_sent]
    if not offsets:
        return 0, 0
    med = int(np.median(offsets))
    old = sum(1 for o in offsets if o - med < -2)
    return len(offsets) - old, old


def test_a_position_replayed_from_15_frames_back_is_rejected_and_counted(tmp_path):
    rc, rep, truth, intruder = session(tmp_path, replay_15_back)
    ctrl = rep["nodes"]["controller"]["link"]
    assert intruder.sent >= 10  # the replays start after 15 positions; SAFE may follow soon after
    # each replay is rejected: as a stale sample, or at the Link when it came after the genuine frame
    assert ctrl["stale_samples"] + ctrl["counter_repeats"] + ctrl["wrong_sequence"] >= intruder.sent * 0.9
    current, old = stepped_on_genuine_and_current_positions_only(tmp_path)
    # The limit of 4-bit freshness on an 8-byte frame: when the intruder's replay lands just
    # after the controller's next SYNC and before the drive's answer, it is the frame from 16
    # periods back, with the next counter and this window's sample count: it is used, and the
    # genuine frame after it is a counter repeat, certain sign of a second sender: the controller
    # goes SAFE at the next tick (before that rule: 35 of 1842 steps on replays). Only a MAC on
    # the position (CAN FD) stops the first one.
    assert old <= 2 * max(1, ctrl["counter_repeats"]) and old <= 2
    if ctrl["counter_repeats"]:
        assert rep["outcome"] == "safe" and rc == EXIT_CODES["safe"]
        assert any("second sender on position" in r for r in rep["outcome_reasons"])
    # the controller goes SAFE at the tick after the first repeat, which can come a few steps
    # after the replays start (fresh-ci saw 5 genuine steps, then SAFE): the genuine positions
    # are the ones stepped on, however few
    assert current >= 3 and current > old
    assert rep["outcome"] in ("degraded", "safe") and rc in (3, 4)


def test_on_can_fd_with_a_key_every_replayed_position_fails_its_mac_and_none_is_used(tmp_path):
    """The same replays on --profile fd --auth: the position carries a MAC over its full frame count
    (there is room in FD's payload), which a frame from 15 or 16 periods back cannot have."""
    rc, rep, truth, intruder = session(tmp_path, replay_15_back, "--auth", "--profile", "fd", keyed=True,
                                       profile=PROFILES["fd"])
    ctrl = rep["nodes"]["controller"]["link"]
    assert intruder.sent > 100 and ctrl["frame_auth"] != "none"
    assert ctrl["mac_failures"] >= intruder.sent * 0.9
    current, old = stepped_on_genuine_and_current_positions_only(tmp_path)
    assert current > 1000 and old == 0          # not one replay used, the 16-periods-back one included
    assert ctrl["counter_repeats"] == 0          # no genuine position lost to a replay that came first
    assert rep["outcome"] in ("degraded", "safe") and rc in (3, 4)
    assert any("mac failures" in r for r in rep["outcome_reasons"])


def extreme_values(intruder: Intruder, d) -> None:
    """Every 10th SYNC, before the drive's answer: a position of 8.388607 m with the next counter
    and this SYNC's sample count; every 10th position, before the controller's answer: a command
    of 32.767 V with the next counter."""
    st = intruder.state
    if d.arbitration_id == POS_ID:
        st["pos"] = d.counter
        st["np"] = st.get("np", 0) + 1
        if st["np"] % 10 == 0 and "cmd" in st:
            intruder.send(CMD_ID, intruder.protocol.encode("voltage_cmd", (st["cmd"] + 1) & 0xF,
                                                          answers_counter=d.counter,
                                                          flags=VoltageFlags.ENABLE, voltage_v=32.767))
    elif d.arbitration_id == CMD_ID:
        st["cmd"] = d.counter
    elif d.frame.name == "sync" and "pos" in st:
        st["ns"] = st.get("ns", 0) + 1
        if st["ns"] % 10 == 5:
            intruder.send(POS_ID, intruder.protocol.encode("position", (st["pos"] + 1) & 0xF,
                                                          sample_count=d["sync_count"] & 0xF,
                                                          y1_m=8.388607, y2_m=-8.388607))


def rejected(link: dict) -> int:
    return sum(link.get(k, 0) for k in ("implausible", "stale_samples", "counter_repeats", "wrong_sequence"))


def test_values_no_rig_produces_are_refused_on_both_sides(tmp_path):
    """Refused as implausible where they land before the genuine frame of their counter; one
    landing after it is a counter repeat, certain sign of a second sender: that node goes SAFE.
    Which comes first is a race of the intruder against the genuine sender, and on a slower host
    the intruder can lose every one (2026-12-23, AMD host: the first forged position landed after
    the genuine one and the controller went SAFE at tick 108, none seen as implausible); the
    implausibility checks themselves are test_measurement's and test_drive_guard's."""
    rc, rep, truth, intruder = session(tmp_path, extreme_values)
    ctrl, drive = rep["nodes"]["controller"]["link"], rep["nodes"]["drive"]["link"]
    assert intruder.sent >= 2
    repeats = ctrl["counter_repeats"] + drive["counter_repeats"]
    assert ctrl["implausible"] + drive["implausible"] >= 1 or repeats >= 1
    assert rejected(ctrl) + rejected(drive) >= intruder.sent * 0.9
    assert only_genuine_commands_applied(tmp_path, truth)
    current, old = stepped_on_genuine_and_current_positions_only(tmp_path)
    assert old == 0  # no +-8.39 m step, and no other foreign one
    if ctrl["counter_repeats"] + drive["counter_repeats"]:
        assert rep["outcome"] == "safe" and any("second sender" in r for r in rep["outcome_reasons"])
    assert rep["outcome"] in ("degraded", "safe") and rc in (3, 4)


def forged_stop(intruder: Intruder, d) -> None:
    """One STOPPED request with the next counter, a second into the run."""
    st = intruder.state
    if d.arbitration_id == REQ_ID:
        st["req"] = d.counter
    st["n"] = st.get("n", 0) + 1
    if st["n"] == 3000 and "req" in st:
        intruder.send(REQ_ID, intruder.protocol.encode("drive_state_request", (st["req"] + 1) & 0xF,
                                                      requested_state=DriveStateRequest.STOPPED))


def test_a_forged_stop_is_refused_and_reported_and_the_run_completes(tmp_path):
    rc, rep, truth, intruder = session(tmp_path, forged_stop)
    drive = rep["nodes"]["drive"]
    assert intruder.sent == 1
    assert drive["refused_requests"] >= 1
    assert rep["outcome"] in ("degraded", "safe") and rc in (3, 4)  # safe: a starved host, not the attack
    events = read_mcap(tmp_path / "drive.mcap").events
    assert any(e["kind"] == "request_refused" and "STOPPED requested in RUNNING" in e["text"] for e in events)
    stops = [e for e in events if e["kind"] == "state" and e["to"] == "STOPPED"]
    assert len(stops) == 1 and stops[0]["from"] == "IDLE"  # stopped by the controller's end of run only
