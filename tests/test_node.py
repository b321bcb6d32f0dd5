"""Specification of the controller node (firmware_py.node, python -m firmware_py).

The drive's part is played by the scripted drive of tests/peers.py, a real OS process whose
measurements are a scripted sequence, so the test can step a kernel directly with the same
numbers and compare the commands bit for bit.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from peers import quantized, ys  # noqa: E402

from firmware_py.bus import (DRIVE_HEARTBEAT, POSITION, SYNC, VOLTAGE_CMD, DriveFlags,  # noqa: E402
                             DriveState, allocate_session_bus, open_link)



GAINS = os.path.join(ROOT, "gains", "paper-aem-dsmc-1000hz.json")
PY = sys.executable


def run_node(args, timeout=60, **kw):
    return subprocess.run([PY, "-m", "firmware_py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kw)


# --------------------------------------------------------------------------- lockstep
def test_lockstep_commands_equal_a_kernel_stepped_directly_bit_for_bit(tmp_path, bus, scripted_drive):
    from firmware_py.gainfile import load_gain_file
    from firmware_py.kernels import make_kernel
    drive, out = scripted_drive(bus, "lockstep")
    try:
        r = run_node(["--bus", bus, "--gains", GAINS, "--mode", "lockstep", "--duration", "0.4",
                      "--summary", str(tmp_path / "s.json"), "--rt", "off"])
    finally:
        drive.wait(20)
    assert r.returncode == 0, r.stderr
    cmds = json.load(open(out))["cmds"]
    got = [c for c in cmds if c[2] & 1]
    # the samples of [0, 0.4]: 401 steps, the command of the last (t = T) never sent, and no
    # 0 V command at the stop either (in lockstep it would advance the plant past T)
    assert len(got) == len(cmds) == 400
    kern = make_kernel(load_gain_file(GAINS), switching="sign")
    kern.reset()
    want = []
    for k in range(400):
        y1, y2 = ys(k)
        want.append(kern.step(np.array([quantized(y1), quantized(y2)])).item(0))
    assert [c[1] for c in got] == want  # bit for bit: floats compared with ==
    s = json.load(open(tmp_path / "s.json"))
    assert s["steps"] == 401 and s["mode"] == "lockstep"  # 0.4 s: the samples of [0, 0.4], the last not sent


# --------------------------------------------------------------------------- real time
def realtime_session_200hz(tmp_path, bus, scripted_drive, gain_file_at, baseline_s: str = "0.5", **drive_kw):
    """A 2 s real-time session at 200 Hz against the scripted drive. 200 Hz and a 2 s
    position timeout (an unpinned peer was seen starved for 200 ms at load 6 on 2 cores): the
    tests must survive a loaded shared VM (the 1 kHz / 5 kHz figures
    are the benchmark's business). Returns (controller summary, drive record, log, gains)."""
    drive, out = scripted_drive(bus, "realtime", **drive_kw)
    log, summ = str(tmp_path / "c.mcap"), str(tmp_path / "s.json")
    gains = gain_file_at(200.0)
    try:
        r = run_node(["--bus", bus, "--gains", gains, "--duration", "2", "--log", log, "--summary", summ,
                      "--baseline-s", baseline_s, "--position-timeout-ms", "2000"])
    finally:
        drive.wait(20)
    assert r.returncode == 0, r.stderr
    return json.load(open(summ)), json.load(open(out)), log, gains


def test_realtime_session_counts_ticks_drops_nothing_and_logs_timing(tmp_path, bus, scripted_drive, gain_file_at):
    from firmware_py.logs.mcap_reader import read_mcap
    from firmware_py.logs.stats import timing_summary
    s, d, log, _ = realtime_session_200hz(tmp_path, bus, scripted_drive, gain_file_at)
    for key in ("ticks", "overruns", "stale_measurements", "lateness_us", "exec_us", "io_us", "rt_granted",
                "link", "exit_reason", "state_history", "spin_baseline_us", "lateness_ratio_to_spin"):
        assert key in s, key
    for key in ("p50", "p99", "p999", "max"):
        assert key in s["lateness_us"]
    assert 401 - s["overruns"] <= s["steps"] <= 401 and s["rate_hz"] == 200.0  # the samples of [0, 2 s]
    assert s["exit_reason"] == "duration reached"
    assert [h["to"] for h in s["state_history"]] == ["WAITING_FOR_DRIVE", "ARMED", "RUNNING", "STOPPED"]
    # overruns: under 5 %, plus twice what host stalls did to a bare spin loop in the same run
    # (this shared VM has phases of 25-50 % CPU steal with multi-ms stalls)
    stalled = s["spin_baseline_us"]["stalled_pct"]
    assert s["overrun_ticks"] < (0.05 + 2 * stalled / 100) * s["ticks"]
    assert s["log"]["dropped"] == 0 and s["log"]["lost"] == 0
    m = read_mcap(log)
    assert not m.truncated
    assert len(m["/timing"]) == s["ticks"]
    assert len(m["/controller"]) == s["steps"]
    # every deadline half a grid step from the kernel's tick (rt/clock.py grid_start): at 200 Hz
    # 500 us past a whole ms of the monotonic clock
    assert set((m["/timing"]["deadline_ns"] % 1_000_000).tolist()) == {500_000}
    # the summary's timing figures are those of the log's rows: recomputed from the file alone
    again = timing_summary(m["/timing"], m["/timing/baseline"])
    assert again == {k: s[k] for k in again}
    assert any(e.get("kind") == "state" and e.get("to") == "RUNNING" for e in m.events)
    assert "gains_sha256" in m.metadata["session"] and "rt" in m.metadata["session"]
    # the drive saw one SYNC per tick and a command for nearly every one
    assert d["syncs"] >= s["steps"]
    assert len(d["cmds"]) >= 0.95 * s["steps"]
    # lateness judged against the same run's bare spin loop, with a generous factor (this is a
    # test on a shared 2-core VM; the benchmark judges the 1.5x / 2x targets)
    assert s["lateness_us"]["p50"] <= 10 * max(s["spin_baseline_us"]["p50"], 1.0) + 50, s["lateness_us"]


def test_a_position_one_tick_late_is_predicted_then_corrected_exactly(tmp_path, bus, scripted_drive, gain_file_at):
    """The drive holds every 10th position back one tick. The controller steps those ticks on
    the observer's prediction and corrects the state when the position comes; replaying the
    log's pattern (/timing meas) on a kernel stepped directly gives the same commands."""
    from firmware_py.gainfile import load_gain_file
    from firmware_py.kernels import make_kernel
    from firmware_py.logs.mcap_reader import read_mcap
    s, d, log, gains = realtime_session_200hz(tmp_path, bus, scripted_drive, gain_file_at, baseline_s="0.2",
                                              late_every=10)
    assert s["late_policy"] == "predict"
    assert d["delayed"] >= 30
    # every held-back position made a predicted step; nearly all came in time to be corrected
    assert s["predicted_steps"] >= d["delayed"] - 2
    assert s["late_corrected"] >= 0.8 * d["delayed"]
    m = read_mcap(log)
    tim, ctl = m["/timing"], m["/controller"]
    steps = tim[tim["meas_age_ns"] >= 0]
    assert len(steps) == len(ctl) == s["steps"]
    h_ns = int(round(1e9 / 200.0))
    ks = (steps["deadline_ns"] - tim["deadline_ns"][0]) // h_ns
    assert ((steps["meas"] & 1) > 0).sum() == s["predicted_steps"]
    assert ((steps["meas"] & 4) > 0).sum() == s["late_corrected"]
    kern = make_kernel(load_gain_file(gains))
    kern.reset()
    y_prev = None
    for i, (k, flags) in enumerate(zip(ks, steps["meas"])):
        y_true = np.array([quantized(v) for v in ys(int(k) & 0xFF)])
        if flags & 4:
            assert kern.correct_previous(y_prev)
        if flags & 1:
            kern.step_predicted()
        else:
            assert np.array_equal(ctl["y"][i], y_true), (i, k)
            kern.step(y_true)
        assert kern.u[0] == ctl["u"][i], (i, k, flags)
        y_prev = y_true


# --------------------------------------------------------------------------- bad input, signals
def test_a_gain_file_missing_a_field_exits_2_naming_the_field(tmp_path):
    doc = json.load(open(GAINS))
    del doc["limits"]["u_max_v"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    r = run_node(["--bus", allocate_session_bus(), "--gains", str(bad)])
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "limits.u_max_v" in lines[0] and "missing" in lines[0]


def test_a_gain_file_for_another_rate_exits_2_naming_the_rate(tmp_path):
    r = run_node(["--bus", allocate_session_bus(), "--gains", GAINS, "--rate", "500"])
    assert r.returncode == 2
    assert "discrete.rate_hz" in r.stderr and "500" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_bad_option_exits_2_with_one_line(tmp_path):
    r = run_node(["--bus", "nonsense:x", "--gains", GAINS])
    assert r.returncode == 2 and "--bus" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_node(["--bus", allocate_session_bus(), "--gains", GAINS, "--phase-us", "900"])
    assert r.returncode == 2 and "--phase-us" in r.stderr


def test_the_default_sync_window_is_dropped_where_it_and_a_tick_do_not_fit(bus, gain_file_at):
    """0.4 h by default; at 5 kHz (80 us of 200, leaving less than 150 us for the tick) no
    window with --late predict (positions are corrected a tick later); an explicit
    --phase-us and --late hold keep the window."""
    from firmware_py.config import NodeConfig
    from firmware_py.node import Node
    g5k = gain_file_at(5000.0)
    assert Node(NodeConfig(bus=bus, gains=GAINS)).timing.phase_ns == 400_000
    assert Node(NodeConfig(bus=bus, gains=g5k)).timing.phase_ns == 0
    assert Node(NodeConfig(bus=bus, gains=g5k, late_policy="hold")).timing.phase_ns == 80_000
    assert Node(NodeConfig(bus=bus, gains=g5k, phase_us=50.0)).timing.phase_ns == 50_000
    r = run_node(["--bus", bus, "--gains", GAINS, "--late", "sometimes"])
    assert r.returncode == 2 and "--late" in r.stderr


def test_sigterm_stops_the_drive_exits_0_and_finishes_the_log(tmp_path, bus, scripted_drive):
    from firmware_py.logs.mcap_reader import read_mcap
    drive, out = scripted_drive(bus, "realtime")
    log, summ = str(tmp_path / "c.mcap"), str(tmp_path / "s.json")
    node = subprocess.Popen([PY, "-m", "firmware_py", "--bus", bus, "--gains", GAINS, "--log", log,
                             "--summary", summ, "--baseline-s", "0", "--position-timeout-ms", "2000"], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # wait until RUNNING: the drive has received commands
            time.sleep(0.2)
            if os.path.exists(log) and os.path.getsize(log) > 2000:
                break
        time.sleep(1.0)
        node.send_signal(signal.SIGTERM)
        _, err = node.communicate(timeout=30)
    finally:
        drive.wait(20)
    assert node.returncode == 0, err
    assert drive.returncode == 0  # the drive got its STOPPED request
    m = read_mcap(log)
    assert not m.truncated and m.error == ""
    s = json.load(open(summ))
    assert s["exit_reason"] == "signal SIGTERM"
    assert s["state_history"][-1]["to"] == "STOPPED"
    assert len(m["/timing"]) == s["ticks"] > 0
    assert s["log"]["lost"] == 0


# --------------------------------------------------------------------------- kernel filter
def test_the_kernel_filter_passes_only_what_the_node_consumes_and_malformed_traffic():
    """An accept-list (issue #10): own echoes, DRIVE_STATUS and ids nobody uses never reach the
    controller's Link; a bad frame on an id it consumes, and a datagram that is no CAN frame,
    still do, to be counted."""
    from firmware_py.bus.echo_filter import install_echo_filter
    from firmware_py.bus import DRIVE_STATUS, PROTOCOL, VoltageFlags
    bus = allocate_session_bus()
    ctrl, drive = open_link(bus, 2), open_link(bus, 1)
    try:
        assert "BPF" in install_echo_filter(ctrl, also_drop=(PROTOCOL.arbitration_id(DRIVE_STATUS),))
        ctrl.send_frame(SYNC, sync_count=1)
        ctrl.send_frame(VOLTAGE_CMD, answers_counter=0, flags=VoltageFlags(0), voltage_v=0.0)
        drive.send_frame(POSITION, y1_m=1e-3, y2_m=0.0)
        drive.send_frame(DRIVE_STATUS, answers_counter=0, flags=DriveFlags(0), rtt_us=5)
        drive.send_frame(DRIVE_HEARTBEAT, state=DriveState.IDLE, flags=DriveFlags(0))
        for junk_id in (0x7FF, 0x000, 0x3A5, 0x100):  # ids no frame uses: dropped in the kernel
            drive.send(junk_id, b"\x00\x01")
        drive.send(PROTOCOL.arbitration_id(POSITION), b"\x00" * 8)  # a consumed id, bad CRC
        drive.transport.sock.sendto(b"not a CAN frame", drive.transport.destination)
        time.sleep(0.05)
        assert [d.name for d in ctrl.drain()] == ["position", "drive_heartbeat"]
        assert ctrl.stats.dropped_own == 0 and ctrl.stats.unknown_id == 0
        assert ctrl.stats.crc_errors == 1 and ctrl.stats.bus_errors == 1
        assert [d.name for d in drive.drain()] == ["sync", "voltage_cmd"]  # others still hear us
    finally:
        ctrl.close()
        drive.close()


# The real loop's allocations, gc collections and overruns per tick are measured on the node
# itself, against a scripted drive, in tests/test_timing.py (pytest -m timing), and with the
# MAVLink endpoint on in tests/test_mavlink_loop.py.
