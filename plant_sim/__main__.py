"""`python -m plant_sim`: the drive node of a HIL session (see plant_sim/drive_node.py and
docs/hil.md). Exit 0 on STOPPED, SIGINT/SIGTERM or --max-seconds (log and summary
finished); 2 for a bad argument (one line naming the flag); 1 if the bus cannot be opened."""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys

PROG = "python -m plant_sim"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage block
        sys.stderr.write(f"{PROG}: error: {message}\n")
        sys.exit(2)


def _fail(flag: str, why: str) -> None:
    sys.stderr.write(f"{PROG}: error: {flag}: {why}\n")
    sys.exit(2)


def _positive_float(flag: str, text: str, *, allow_zero: bool = False) -> float:
    try:
        v = float(text)
    except ValueError:
        _fail(flag, f"{text!r} is not a number")
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        _fail(flag, f"{text!r} must be a finite number {'>= 0' if allow_zero else '> 0'}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog=PROG, description="The drive node: the true plant behind a motor drive on CAN.")
    ap.add_argument("--bus", required=True, help="socketcan:CHANNEL | udp_multicast[:GROUP[:PORT]] | virtual:NAME | auto")
    ap.add_argument("--mode", default="realtime", help="lockstep | realtime (default realtime)")
    ap.add_argument("--rate", default="1000", help="control rate, Hz (default 1000)")
    ap.add_argument("--trigger", default="sync", help="sync | free: sample on SYNC or on the drive's own timer (realtime)")
    ap.add_argument("--substeps", default="10", help="RK4 steps per control period (default 10)")
    ap.add_argument("--integrator", choices=("auto", "numpy", "compiled"), default="auto",
                    help="numpy | compiled | auto: the RK4 of the offline study (bit-equal to it) or its "
                         "numba-compiled twin (~50x cheaper); auto = numpy in lockstep, compiled in real time")
    ap.add_argument("--x0", default=None, help="initial state a,b,c,d,e (m, m/s, m, m/s, A); default Section 5.6")
    ap.add_argument("--u-limit", default="24", help="drive voltage limit, V (default 24)")
    ap.add_argument("--bitrate", default="1000000", help="CAN bit rate for the bus-load figures, bit/s (default 1000000)")
    ap.add_argument("--watchdog-ms", default=None,
                    help="no voltage_cmd for this long while RUNNING -> SAFE; 0 disables (default 50 in real time, "
                         "1000 in lockstep: a wall-clock watchdog on simulated time must ride out host stalls)")
    ap.add_argument("--no-xi-x", action="store_true", help="turn off the unmodelled dynamics (27)")
    ap.add_argument("--no-xi-y", action="store_true", help="turn off the output disturbance (28)")
    ap.add_argument("--log", default=None, help="MCAP file of /plant/truth, /drive/link, /events")
    ap.add_argument("--summary", default=None, help="JSON summary written at exit")
    ap.add_argument("--max-seconds", default=None, help="stop after this many wall-clock seconds")
    ap.add_argument("--cpu", default=None,
                    help="CPU list to pin the drive to, e.g. 0 or 0,1 (keep it off the controller's core)")
    ap.add_argument("--logger-cpu", default=None,
                    help="CPU list for the drive's log writer process (default: the drive's CPUs)")
    ap.add_argument("--rt", choices=("auto", "off"), default="auto",
                    help="auto: SCHED_FIFO in real time where the OS grants it (the drive never spins); off")
    return ap


def parse_config(argv: list[str] | None = None):
    """argv -> DriveConfig; exits 2 with one line naming the flag on a bad argument."""
    a = build_parser().parse_args(argv)
    from firmware_py.link import parse_bus_spec
    from plant_sim.drive_node import X0_DEFAULT, DriveConfig

    try:
        parse_bus_spec(a.bus)
    except ValueError as e:
        _fail("--bus", str(e))
    if a.mode not in ("lockstep", "realtime"):
        _fail("--mode", f"{a.mode!r}: must be lockstep or realtime")
    if a.trigger not in ("sync", "free"):
        _fail("--trigger", f"{a.trigger!r}: must be sync or free")
    if a.trigger == "free" and a.mode != "realtime":
        _fail("--trigger", "free needs --mode realtime (lockstep advances on commands)")
    rate = _positive_float("--rate", a.rate)
    if rate > 20000:
        _fail("--rate", f"{a.rate!r}: at most 20000 Hz")
    try:
        substeps = int(a.substeps)
    except ValueError:
        _fail("--substeps", f"{a.substeps!r} is not an integer")
    if not 1 <= substeps <= 1000:
        _fail("--substeps", f"{a.substeps!r}: must be 1..1000")
    x0 = X0_DEFAULT
    if a.x0 is not None:
        parts = a.x0.split(",")
        try:
            x0 = tuple(float(p) for p in parts)
        except ValueError:
            _fail("--x0", f"{a.x0!r}: expected 5 comma-separated numbers a,b,c,d,e")
        if len(x0) != 5 or not all(math.isfinite(v) for v in x0):
            _fail("--x0", f"{a.x0!r}: expected 5 finite comma-separated numbers (m, m/s, m, m/s, A)")
    u_limit = _positive_float("--u-limit", a.u_limit)
    if u_limit > 32.767:
        _fail("--u-limit", f"{a.u_limit!r}: at most 32.767 V (the voltage frame's range)")
    try:
        bitrate = int(a.bitrate)
    except ValueError:
        _fail("--bitrate", f"{a.bitrate!r} is not an integer")
    if not 10_000 <= bitrate <= 1_000_000:
        _fail("--bitrate", f"{a.bitrate!r}: classic CAN runs 10000..1000000 bit/s")
    wd_default = "1000" if a.mode == "lockstep" else "50"
    wd = _positive_float("--watchdog-ms", a.watchdog_ms if a.watchdog_ms is not None else wd_default, allow_zero=True)
    max_s = _positive_float("--max-seconds", a.max_seconds) if a.max_seconds is not None else None
    cpus = _cpu_list("--cpu", a.cpu)
    logger_cpus = _cpu_list("--logger-cpu", a.logger_cpu)
    return DriveConfig(bus=a.bus, mode=a.mode, rate_hz=rate, trigger=a.trigger, substeps=substeps, x0=x0,
                       u_limit_v=u_limit, bitrate=bitrate, watchdog_ms=wd, xi_x=not a.no_xi_x,
                       xi_y=not a.no_xi_y, log_path=a.log, summary_path=a.summary, max_seconds=max_s,
                       cpus=cpus, logger_cpus=logger_cpus, rt=a.rt, integrator=a.integrator)


def _cpu_list(flag: str, text: str | None) -> tuple | None:
    """'0' or '0,1' -> (0,) or (0, 1), checked against this process's allowed CPUs."""
    if text is None:
        return None
    try:
        cpus = tuple(sorted({int(c) for c in text.split(",")}))
    except ValueError:
        _fail(flag, f"{text!r}: expected CPU numbers like 0 or 0,1")
    avail = os.sched_getaffinity(0)
    if not set(cpus) <= avail:
        _fail(flag, f"{text!r}: this process may run on CPUs {sorted(avail)} only")
    return cpus


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(argv)
    from plant_sim.drive_node import DriveNode

    node = DriveNode(cfg)

    def _on_signal(signum, _frame):
        node.request_stop(f"signal {signal.Signals(signum).name}")

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _on_signal)
    try:
        return node.run()
    except OSError as e:  # the bus (or the log file) could not be opened
        sys.stderr.write(f"{PROG}: error: --bus {cfg.bus}: {e}\n")
        return 1
    except Exception as e:
        import can
        if isinstance(e, can.CanError):
            sys.stderr.write(f"{PROG}: error: --bus {cfg.bus}: {e}\n")
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
