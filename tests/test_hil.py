"""HIL sessions end to end: `dsmc hil` starts two real OS processes on a real python-can bus
(udp_multicast, a group and port of each test's own), and the report is built from their logs."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_py.gainfile import load_gain_file
from firmware_py.bus import allocate_session_bus
from firmware_py.logs.mcap_reader import read_mcap
from tools.cli import main as dsmc
from tools.offline import simulate_sampled

ROOT = Path(__file__).resolve().parent.parent
GAINS = ROOT / "gains" / "paper-aem-dsmc-1000hz.json"
PY = sys.executable


@pytest.mark.parametrize("profile", ["classic", "fd", "combined", "fd-combined"])
def test_lockstep_session_equals_the_offline_study_to_1e9(tmp_path, profile):
    """On every bus profile (docs/hil.md "Bus profiles"): classic is the default (no flag)."""
    rc = dsmc(["hil", "--mode", "lockstep", "--duration", "2", "--out", str(tmp_path),
               "--bus", allocate_session_bus()] + (["--profile", profile] if profile != "classic" else []))
    assert rc == 0
    drive = json.loads((tmp_path / "drive.json").read_text())
    command = "sync_cmd" if "combined" in profile else "voltage_cmd"  # lockstep: the command advances the plant
    assert drive["frames_rx"][command] == 2000 and drive["link"]["unknown_id"] == 0
    assert drive["config"]["profile"] == profile
    truth = read_mcap(tmp_path / "drive.mcap")["/plant/truth"]
    ref = simulate_sampled([load_gain_file(GAINS)], duration_s=2.0)[0]
    assert len(truth) == len(ref.t_s) == 2001
    assert np.max(np.abs(truth["x"] - ref.x)) < 1e-9
    assert np.max(np.abs(truth["u"] - ref.u_v)) < 1e-9
    ctrl = read_mcap(tmp_path / "controller.mcap")["/controller"]
    assert len(ctrl) == len(ref.t_s)   # the sample at t = T is stepped too (its command is not sent)
    assert np.max(np.abs(ctrl["xhat"] - ref.xhat)) < 1e-9
    assert np.max(np.abs(ctrl["sigma"] - ref.sigma[:, 0])) < 1e-9
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["schema"] == "dsmc-report/2" and rep["records_dropped"] == 0
    assert rep["outcome"] == "ok" and rep["outcome_reasons"] == [] and rep["offline_comparison_clean"]
    assert rep["plant"]["name"] == "paper-table1"                      # no --plant: the paper's rig
    # the session report's figures equal the offline run's (dsmc hil computes that one itself)
    assert rep["control"]["samples"] == 2001
    for k, v in rep["offline"].items():
        if isinstance(v, float):
            assert rep["control"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_realtime_session_writes_every_report_field_and_drops_no_record(tmp_path):
    # a generous position timeout: this test is about the report, and a host stall of 50 ms
    # (seen on this VM) would rightly send the supervisor to SAFE
    rc = dsmc(["hil", "--duration", "2", "--out", str(tmp_path), "--bus", allocate_session_bus(),
               "--baseline-s", "0.5", "--position-timeout-ms", "2000"])
    rep = json.loads((tmp_path / "report.json").read_text())
    # ok, or degraded with its reasons on a loaded host (skipped deadlines, late positions): the
    # exit code is the verdict's, the verdict is in the report
    assert (rc, rep["outcome"]) in ((0, "ok"), (4, "degraded")), rep["outcome_reasons"]
    assert rep["offline_comparison_clean"] == (rep["outcome"] == "ok")
    t, lk = rep["timing"], rep["link"]
    assert t["rate_hz"] == 1000.0
    assert t["ticks"] + t["overruns"] >= 1990                  # 2 s at 1 kHz, skipped deadlines counted
    assert 0 <= t["overruns"] < 0.5 * t["ticks"]              # a count, generous: a loaded 2-core VM
    assert set(t["lateness_us"]) == {"p50", "p99", "p999", "max", "mean", "n"}
    assert set(t["exec_us"]) >= {"p50", "p99", "max"}
    assert set(lk["rtt_us"]) >= {"p50", "p99", "max"} and lk["rtt_us"]["p50"] > 0
    assert lk["frames_lost"] >= 0 and 0 < lk["bus_load_pct"] < 100
    assert rep["rt_granted"]["controller"] is not None and rep["rt_granted"]["drive"] is not None
    assert rep["records_dropped"] == 0
    for k in ("ISE", "IAE", "ITAE", "ITSE", "energy", "chattering"):
        assert np.isfinite(rep["control"][k])
    assert t["spin_baseline_us"]["n"] > 0
    assert 0 <= t["overrun_pct"] < 50
    # positions without this SYNC's count in the window are predicted, late ones folded in
    lm = t["late_measurements"]
    assert lm["policy"] == "predict"
    assert 0 <= lm["corrected_next_tick"] <= lm["predicted_steps"]
    assert t["cpu_per_cycle_us"]["controller"] > 0 and t["cpu_per_cycle_us"]["drive"] > 0
    # the supervising process kept off the loop's core while the session ran, and got its
    # cores back after it
    ncpu = len(os.sched_getaffinity(0))
    if ncpu > 1:
        assert max(os.sched_getaffinity(0)) not in rep["session_run"]["supervisor_cpus"]
    for name in ("lateness_hist.png", "exec_time.png", "signals.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert "Timing" in (tmp_path / "report.md").read_text()
    # the logs alone give the node's own timing summary (two computations: the node's rows in
    # memory, the report's rows read back from the MCAP file) and its late-measurement counters
    assert dsmc(["report", str(tmp_path / "controller.mcap"), str(tmp_path / "drive.mcap"),
                 "--out", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / "report.json").read_text())["timing"]
    node = json.loads((tmp_path / "controller.json").read_text())
    for key in ("ticks", "overruns", "overrun_ticks", "overrun_pct", "lateness_us", "exec_us", "io_us",
                "meas_age_us", "span_s", "spin_baseline_us", "spin_baseline_parts_us", "lateness_ratio_to_spin"):
        assert again[key] == node[key], key
    assert again["late_measurements"]["predicted_steps"] == node["predicted_steps"]
    assert again["late_measurements"]["corrected_next_tick"] == node["late_corrected"]


def test_report_rebuilt_from_the_logs_equals_the_nodes_summary_and_the_offline_metrics(tmp_path):
    assert dsmc(["hil", "--mode", "lockstep", "--duration", "0.5", "--out", str(tmp_path / "s"),
                 "--bus", allocate_session_bus()]) == 0
    first = json.loads((tmp_path / "s" / "report.json").read_text())
    rc = dsmc(["report", str(tmp_path / "s" / "controller.mcap"), str(tmp_path / "s" / "drive.mcap"),
               "--out", str(tmp_path / "r")])
    assert rc == 0
    again = json.loads((tmp_path / "r" / "report.json").read_text())
    node = json.loads((tmp_path / "s" / "controller.json").read_text())
    for key in ("ticks", "overruns", "lateness_us", "exec_us", "io_us", "meas_age_us"):
        assert again["timing"][key] == node[key], key
    for k, v in first["offline"].items():
        if isinstance(v, float):
            assert again["control"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_a_bad_gain_file_stops_the_session_before_any_process_starts(tmp_path, capsys):
    doc = json.loads(GAINS.read_text())
    doc["discrete"]["Phi"][0][0] += 1e-3
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    assert dsmc(["hil", "--gains", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "field discrete.Phi" in capsys.readouterr().out
    assert not (tmp_path / "o").exists()  # refused before the session's folder is made


def test_a_bad_bus_spec_is_refused_naming_the_flag(tmp_path, capsys):
    assert dsmc(["hil", "--bus", "carrier-pigeon:1", "--out", str(tmp_path)]) == 2
    assert "--bus" in capsys.readouterr().out


def _start_pair(tmp_path: Path, duration_s: float):
    bus = allocate_session_bus()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    drive = subprocess.Popen([PY, "-m", "plant_sim", "--bus", bus, "--mode", "realtime", "--log",
                              str(tmp_path / "drive.mcap"), "--summary", str(tmp_path / "drive.json"),
                              "--watchdog-ms", "50", "--cpu", "0"],
                             stdout=open(tmp_path / "drive.log", "w"), stderr=subprocess.STDOUT, env=env)
    ctrl = subprocess.Popen([PY, "-m", "firmware_py", "--bus", bus, "--gains", str(GAINS), "--duration",
                             f"{duration_s:g}", "--log", str(tmp_path / "controller.mcap"), "--summary",
                             str(tmp_path / "controller.json"), "--baseline-s", "0"],
                            stdout=open(tmp_path / "controller.log", "w"), stderr=subprocess.STDOUT, env=env)
    return drive, ctrl


def _wait_running(path: Path, timeout_s: float = 20.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if path.exists() and path.stat().st_size > 20000:
            return
        time.sleep(0.1)
    raise AssertionError(f"{path} did not grow: the session did not start")


def test_sigkill_of_the_drive_leaves_a_readable_log_and_the_controller_goes_safe(tmp_path):
    drive, ctrl = _start_pair(tmp_path, duration_s=30)
    try:
        _wait_running(tmp_path / "drive.mcap")
        time.sleep(1.0)
        t_kill = time.monotonic()
        drive.send_signal(signal.SIGKILL)
        drive.wait(5)
        rc = ctrl.wait(15)            # SAFE (no position, no heartbeat) -> STOPPED, long before 30 s
        assert time.monotonic() - t_kill < 10
    finally:
        for p in (drive, ctrl):
            if p.poll() is None:
                p.kill()
    assert rc == 3, (tmp_path / "controller.log").read_text()
    summary = json.loads((tmp_path / "controller.json").read_text())
    assert "SAFE" in json.dumps(summary["state_history"])
    log = read_mcap(tmp_path / "drive.mcap")       # the drive's logger outlived it and closed the file
    truth = log["/plant/truth"]
    assert len(truth) > 500
    clog = read_mcap(tmp_path / "controller.mcap")
    assert not clog.truncated and any("SAFE" in json.dumps(e) for e in clog.events)


def test_sigkill_of_the_controller_trips_the_drive_watchdog_and_logs_stay_readable(tmp_path):
    drive, ctrl = _start_pair(tmp_path, duration_s=30)
    try:
        _wait_running(tmp_path / "controller.mcap")
        time.sleep(1.0)
        ctrl.send_signal(signal.SIGKILL)
        ctrl.wait(5)
        time.sleep(1.0)                # > the 50 ms watchdog
        drive.send_signal(signal.SIGTERM)
        rc = drive.wait(10)
    finally:
        for p in (drive, ctrl):
            if p.poll() is None:
                p.kill()
    assert rc == 0
    summary = json.loads((tmp_path / "drive.json").read_text())
    assert summary["watchdog_trips"] >= 1 and summary["final_state"] in ("SAFE", "STOPPED")
    clog = read_mcap(tmp_path / "controller.mcap")  # its logger finished the file after the kill
    assert len(clog["/timing"]) > 500
    # at most about 1 s of log lost: the drive cycles only on SYNC, so its last /drive/link row
    # marks the controller's last tick; the controller's last logged tick is within 1 s of it
    # (both stamps are CLOCK_MONOTONIC, one clock for every process of this machine)
    dlink = read_mcap(tmp_path / "drive.mcap")["/drive/link"]
    assert len(dlink) > 500
    lost_ns = int(dlink["t_ns"].max()) - int(clog["/timing"]["t_ns"].max())
    assert lost_ns < 1_000_000_000, lost_ns


@pytest.mark.socketcan
def test_lockstep_session_on_socketcan_vcan0_equals_the_offline_study_to_1e9(tmp_path):
    """The udp_multicast test above, on SocketCAN (vcan0): the bus changes nothing in the
    numbers. 1 s, not 2: the socketcan group runs in an emulated guest here (~20x slower)."""
    assert dsmc(["hil", "--mode", "lockstep", "--duration", "1", "--bus", "socketcan:vcan0", "--out",
                 str(tmp_path), "--no-offline", "--no-figures", "--start-timeout-s", "240",
                 # a rig's liveness timeouts, widened for an emulated guest (tests/test_socketcan.py)
                 "--heartbeat-timeout-ms", "5000", "--watchdog-ms", "5000"]) == 0
    truth = read_mcap(tmp_path / "drive.mcap")["/plant/truth"]
    ref = simulate_sampled([load_gain_file(GAINS)], duration_s=1.0)[0]
    assert len(truth) == len(ref.t_s) == 1001
    assert np.max(np.abs(truth["x"] - ref.x)) < 1e-9
    assert np.max(np.abs(truth["u"] - ref.u_v)) < 1e-9
    ctrl = read_mcap(tmp_path / "controller.mcap")["/controller"]
    assert len(ctrl) == len(ref.t_s)
    assert np.max(np.abs(ctrl["xhat"] - ref.xhat)) < 1e-9
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["outcome"] == "ok" and rep["records_dropped"] == 0 and rep["link"]["frames_lost"] == 0
    assert rep["session"]["bus"] == "socketcan:vcan0"


def test_lockstep_set_point_session_equals_the_offline_run_with_the_same_profile(tmp_path):
    """Section 5.1's goal over the bus: a step and a ramp of y2's set-point, no disturbances,
    the linear method (it settles); the session equals the offline run with that r(t)."""
    from firmware_py.scenario import parse_setpoint
    from plant_sim.disturbances import DisturbanceConfig

    gains = ROOT / "gains" / "paper-pole-placement-1000hz.json"
    spec = "0.5=0.05; 2..3=0.1"
    assert dsmc(["hil", "--mode", "lockstep", "--duration", "6", "--gains", str(gains), "--setpoint", spec,
                 "--no-xi-x", "--no-xi-y", "--x0", "0,0,0,0,0", "--out", str(tmp_path),
                 "--bus", allocate_session_bus()]) == 0
    profile = parse_setpoint(spec)
    ref = simulate_sampled([load_gain_file(gains)], duration_s=6.0, disturbances=DisturbanceConfig.none(),
                           x0=np.zeros(5), reference=profile.value)[0]
    truth = read_mcap(tmp_path / "drive.mcap")["/plant/truth"]
    assert len(truth) == len(ref.t_s)
    assert np.max(np.abs(truth["x"] - ref.x)) < 1e-9
    # and the second mass is on its way to the last set-point (slowest closed-loop pole -0.5 1/s)
    assert 0.05 < truth["x"][-1, 2] < 0.11
    # the report's offline reference ran the same set-point profile: its metrics are the session's
    rep = json.loads((tmp_path / "report.json").read_text())
    for k, v in rep["offline"].items():
        if isinstance(v, float):
            assert rep["control"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_the_core_layout_is_split_wherever_there_is_a_second_core():
    from tools.hil import resolve_cores
    assert resolve_cores("auto", 2) == "split"                    # shared went SAFE 4 of 4 (docs/hil.md)
    assert resolve_cores("auto", 1) == "shared"                   # no other core to split onto
    assert resolve_cores("auto", 8) == "split"
    assert resolve_cores("split", 1) == "split" and resolve_cores("shared", 8) == "shared"


def test_shared_layout_session_runs_and_records_its_layout(tmp_path, gain_file_at):
    """The default is the split layout (the real-time test above); the shared one, both nodes
    on one core with the controller's sync window blocking, must work where it fits: at 100 Hz
    (a gain file made for that rate) it fits on any host this has run on."""
    rc = dsmc(["hil", "--duration", "1", "--out", str(tmp_path), "--bus", allocate_session_bus(), "--cores", "shared",
               "--gains", gain_file_at(100.0), "--baseline-s", "0.2", "--position-timeout-ms", "2000",
               "--no-offline"])
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rc in (0, 4) and rep["outcome"] in ("ok", "degraded"), rep["outcome_reasons"]
    assert rep["session_run"]["cores"] == "shared" and rep["session_run"]["sync_wait"] == "block"
    assert rep["records_dropped"] == 0 and rep["timing"]["ticks"] + rep["timing"]["overruns"] >= 99
    drive = json.loads((tmp_path / "drive.json").read_text())
    assert drive["config"]["cpus"] == rep["rt_granted"]["controller"]["affinity"]
    assert "rt off" in str(drive["rt_granted"]["sched_fifo"])


def test_the_spin_baseline_brackets_the_session_with_the_drive_up_and_idle(tmp_path):
    """Half the baseline after ARMED and before RUNNING, half after the loop with the drive
    sent back to IDLE (not stopped): the same machine state at both ends of the run."""
    rc = dsmc(["hil", "--duration", "0.5", "--out", str(tmp_path), "--bus", allocate_session_bus(),
               "--baseline-s", "0.4", "--position-timeout-ms", "2000", "--no-offline"])
    assert rc in (0, 4)  # ok, or degraded on a loaded host
    ev = read_mcap(tmp_path / "controller.mcap").events
    order = [e.get("to") if e["kind"] == "state" else e.get("when", e["kind"])
             for e in ev if e["kind"] in ("state", "baseline")]
    assert order.index("ARMED") < order.index("before") < order.index("RUNNING") < order.index("after"), order
    drive_states = [e.get("to") for e in read_mcap(tmp_path / "drive.mcap").events if e["kind"] == "state"]
    assert drive_states[-2:] == ["IDLE", "STOPPED"], drive_states
    rep = json.loads((tmp_path / "report.json").read_text())
    parts = rep["timing"]["spin_baseline_parts_us"]
    assert parts["before"]["n"] == parts["after"]["n"] == 200
    assert rep["timing"]["spin_baseline_us"]["n"] == 400
    if len(os.sched_getaffinity(0)) >= 2:  # the default layout, split, with the controller's spinning window
        assert rep["session_run"]["cores"] == "split" and rep["session_run"]["sync_wait"] == "spin"
        drive = json.loads((tmp_path / "drive.json").read_text())
        assert drive["config"]["integrator"] == "compiled"
        assert set(drive["config"]["cpus"]).isdisjoint(rep["rt_granted"]["controller"].get("affinity", [-1]))


def test_the_summary_warns_when_the_modelled_can_bus_would_be_overloaded(capsys):
    from tools.hil import _print_summary
    _print_summary({"timing": {"ticks": 10}, "link": {"bus_load_pct": 162.3, "rtt_us": {}}})
    assert "warning: a 162 % bus load" in capsys.readouterr().out
    _print_summary({"timing": {"ticks": 10}, "link": {"bus_load_pct": 30.0, "rtt_us": {}}})
    assert "warning" not in capsys.readouterr().out
