"""``python -m firmware_py``: the controller node (see firmware_py/node.py and docs/hil.md).

Exit codes: 0 session finished (duration reached, or SIGINT/SIGTERM: the drive was asked to
stop and the log finished); 2 bad option, gain file or scenario (one line naming it);
3 the session ended in a fault (SAFE, drive not found or never RUNNING).
"""
from __future__ import annotations

import argparse
import sys

from firmware_py.gainfile import GainFileError
from firmware_py.kernels import KernelConfigError
from firmware_py.node import EXIT_USAGE, ConfigError, Node, NodeConfig
from firmware_py.scenario import ScenarioError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's usage block is noise here)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="python -m firmware_py", description="controller node: observer + DSMC kernel at a fixed rate over CAN")
    ap.add_argument("--bus", required=True, help="socketcan:CHANNEL | udp_multicast[:GROUP[:PORT]] | auto")
    ap.add_argument("--gains", required=True, help="gain file (gains/*.json)")
    ap.add_argument("--rate", type=float, default=None, help="loop rate, Hz (must match the gain file; default: its rate)")
    ap.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime")
    ap.add_argument("--duration", type=float, default=None, help="seconds of RUNNING (default: the scenario's, else until a signal)")
    ap.add_argument("--switching", choices=["sign", "projected"], default="sign")
    ap.add_argument("--phase-us", type=float, default=None, help="sync window: the longest wait for this SYNC's position, us (default 0.4 h, but 0 when less than 150 us of the period would be left, with --late predict; at most 0.8 h)")
    ap.add_argument("--sync-wait", choices=["spin", "block"], default="spin",
                    help="the sync window: poll for the position (spin, default) or sleep in select until "
                         "it comes (block: lets a drive on the same core run)")
    ap.add_argument("--late", choices=["predict", "hold"], default="predict", dest="late_policy",
                    help="no position for this SYNC in the window: step on the observer's prediction and "
                         "correct the state exactly when it comes a tick late (predict, default), or "
                         "step on the newest old one (hold)")
    ap.add_argument("--spin-us", type=float, default=None, help="spin margin before each deadline, us (default max(300, h/4))")
    ap.add_argument("--log", default=None, help="MCAP output file")
    ap.add_argument("--summary", default=None, help="JSON summary written at exit")
    ap.add_argument("--scenario", default=None, help="scenario JSON file (set-point profile, duration)")
    ap.add_argument("--setpoint", default=None, help='set-point profile, e.g. "0.5=0.01; 2..3=0.02" (m, s)')
    ap.add_argument("--rt", choices=["auto", "off"], default="auto", help="real-time measures (default auto)")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin the loop to (default: the last one)")
    ap.add_argument("--baseline-s", type=float, default=1.0, help="bare spin-loop baseline, s: half before RUNNING, half after the session, the drive idle (0: none)")
    ap.add_argument("--position-timeout-ms", type=float, default=None,
                    help="no new position for this long while RUNNING -> SAFE (default 50; lockstep 1000)")
    ap.add_argument("--heartbeat-timeout-ms", type=float, default=500.0,
                    help="drive heartbeat lost for this long -> SAFE (default 500)")
    ap.add_argument("--wait-drive-s", type=float, default=10.0, help="how long to wait for the drive's heartbeat, s")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    cfg = NodeConfig(bus=a.bus, gains=a.gains, rate_hz=a.rate, mode=a.mode, duration_s=a.duration,
                     switching=a.switching, phase_us=a.phase_us, sync_wait=a.sync_wait, late_policy=a.late_policy,
                     spin_us=a.spin_us, log=a.log,
                     summary=a.summary, scenario=a.scenario, setpoint=a.setpoint, rt=a.rt, cpu=a.cpu,
                     baseline_s=a.baseline_s, wait_drive_s=a.wait_drive_s,
                     position_timeout_ms=a.position_timeout_ms, heartbeat_timeout_ms=a.heartbeat_timeout_ms)
    try:
        node = Node(cfg)
    except (GainFileError, ConfigError, ScenarioError, KernelConfigError) as e:
        sys.stderr.write(f"python -m firmware_py: error: {e}\n")
        return EXIT_USAGE
    code = node.run()
    s = node.summary_doc
    lat, ex = s.get("lateness_us", {}), s.get("exec_us", {})
    sys.stderr.write(
        f"firmware_py: {s['exit_reason']}; ticks {s['ticks']}, steps {s['steps']}, overruns {s.get('overruns', 0)}, "
        f"stale {s['stale_measurements']} (predicted {s.get('predicted_steps', 0)}, corrected late "
        f"{s.get('late_corrected', 0)}), lateness p50/p99/p999 {lat.get('p50')}/{lat.get('p99')}/{lat.get('p999')} us, "
        f"exec p50 {ex.get('p50')} us, log lost {s['log']['lost']}\n")
    return code


if __name__ == "__main__":
    sys.exit(main())
