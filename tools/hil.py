"""`dsmc hil`: one hardware-in-the-loop session, two OS processes on one CAN bus.

Starts the drive node (`python -m plant_sim`) and the controller node (`python -m firmware_py`)
as separate processes on a bus of their own, waits for both heartbeats, lets the controller run
its scenario, stops both cleanly (SIGTERM, then SIGKILL only if a node does not answer),
collects their MCAP logs and summaries and writes report.json, report.md and the figures.
The contract between the nodes is docs/hil.md.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from firmware_py.bus.fault_spec import spec_problem
from firmware_py.bus.profiles import PROFILES, Profile, key_problem
from firmware_py.bus.secoc import write_new_key
from firmware_py.rt.lifetime import PARENT_ENV
from firmware_py.bus.spec import open_problem
from firmware_py.config import NodeConfig, loop_timing
from firmware_py.mavlink.options import open_problem as mavlink_open_problem
from firmware_py.rt.params import ParamError, add_params, argv_for, from_args, param, values_from_args
from plant_sim.drive_config import DriveConfig
from plant_sim.plant_file import PlantFileError, PlantMismatchError, check_gain_plant, load_plant_file
from tools import hil_inject
from tools.progress import bar

HEARTBEAT_TIMEOUT_S = 20.0
"""how long the nodes may take to start (imports, numba, bus) before their first heartbeat,
by default; --start-timeout-s raises it (a qemu guest under emulation needs minutes)"""

SHARED_SPIN_FRACTION = 0.5
"""--cores shared: the controller sleeps to d - h/2, then spins: the drive does the rest of
its cycle in the sleep, and the wake-up has half a period to come (the vCPU of an idle core
can take several hundred us), while the busy share stays under the SCHED_FIFO limit"""


def resolve_cores(choice: str, ncpu: int) -> str:
    """The node layout: "shared" (drive and controller on one core) or "split".

    auto: split wherever there is a second core. Shared puts the controller's tick, its spin
    (half a period) and the drive's whole cycle on one core: on the host of 2026-12-15 that
    fitted at 1 kHz (the drive 220-270 us of CPU a cycle), and was the default on 2 CPUs; on the
    host of 2026-12-23 (AMD EPYC, the interpreter 1.7-3x slower) the drive needs 450-770 us and
    controller 700 us, more than the period, and 4 of 4 10 s sessions went SAFE (no position
    for 50 periods) where split completed 4 of 4 (docs/hil.md "Layout"); above 1 kHz one core
    never held both."""
    if choice != "auto":
        return choice
    # one CPU: there is nothing to split onto
    return "shared" if ncpu < 2 else "split"


def default_gain_file() -> Path:
    return Path(__file__).resolve().parent.parent / "gains" / "paper-aem-dsmc-1000hz.json"


def resolve_bus(spec: str) -> str:
    """`auto`: SocketCAN vcan0 where it exists, else a udp_multicast group/port of this session's own."""
    from firmware_py.bus import allocate_session_bus, parse_bus_spec

    if spec == "auto":
        bs = parse_bus_spec("auto")
        return "socketcan:vcan0" if bs.interface == "socketcan" else allocate_session_bus()
    parse_bus_spec(spec)          # raises ValueError naming what is wrong
    return spec


def _tee(proc: subprocess.Popen, log: Path, tail: collections.deque[str]) -> None:
    """Copy a node's output to `log` while keeping its last lines; a write that fails (a full
    disk) stops the copy, not the reading."""
    fh = None
    try:
        fh = open(log, "w")
    except OSError:
        pass
    assert proc.stdout is not None
    for line in proc.stdout:
        tail.append(line)
        if fh is not None:
            try:
                fh.write(line)
                fh.flush()
            except OSError:
                fh = None
    if fh is not None:
        try:
            fh.close()
        except OSError:
            pass


class Session:
    """The two node processes of one session and how to stop them.

    Each node's output is read through a pipe by a thread that keeps its last lines in memory
    and copies it to `out/<name>.log` as well as it can: when the disk is full (the very fault a
    node is reporting), the node's reason still reaches the user."""

    TAIL_LINES = 40

    def __init__(self, out: Path) -> None:
        self.out = out
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.tails: dict[str, collections.deque[str]] = {}
        self._readers: list[threading.Thread] = []

    def start(self, name: str, argv: list[str]) -> None:
        log = self.out / f"{name}.log"
        self.logs[name] = log
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[PARENT_ENV] = str(os.getpid())  # the nodes stop when this process dies (rt/lifetime.py)
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True, text=True, errors="replace")
        self.procs[name] = proc
        tail: collections.deque[str] = collections.deque(maxlen=self.TAIL_LINES)
        self.tails[name] = tail
        t = threading.Thread(target=_tee, args=(proc, log, tail), name=f"tee-{name}", daemon=True)
        t.start()
        self._readers.append(t)

    def tail(self, name: str) -> str:
        """The last lines the node printed (from memory: the log file may be on a full disk)."""
        for t in self._readers:
            if t.name == f"tee-{name}":
                t.join(2.0)
        return "\n".join(line.rstrip("\n") for line in self.tails.get(name, ())) or "(no output)"

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def stop(self, name: str, grace_s: float = 5.0) -> int | None:
        p = self.procs.get(name)
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def stop_all(self) -> dict[str, int | None]:
        return {n: self.stop(n) for n in list(self.procs)}


def keep_off_the_loop_core(ncpu: int) -> list[int]:
    """Move this supervising process off the controller's core (the last one, where the
    node pins itself): `Popen.wait(timeout)` polls every 50 ms, and on the loop's core each
    wake-up preempted the spinning controller (77 switches in 4 s at 5 kHz, `perf record -e
    sched:sched_switch -C 1`). Returns the cores it now runs on (all of them on one CPU)."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return list(range(ncpu))
    others = [c for c in allowed if c != allowed[-1]]
    if others:
        try:
            os.sched_setaffinity(0, others)
            return others
        except OSError:
            pass
    return allowed


def wait_for_heartbeats(bus: str, session: Session, timeout_s: float, profile: Profile = PROFILES["classic"]
                        ) -> dict[str, float]:
    """Listen on the bus (transmitting nothing, in the frames of `profile`) until both nodes'
    heartbeats are heard."""
    from firmware_py.bus import PROTOCOL, open_link
    from firmware_py.bus import CONTROLLER_HEARTBEAT, DRIVE_HEARTBEAT

    seen: dict[str, float] = {}
    t0 = time.monotonic()
    # listen only: the controller's node id with no own ids, so nothing is filtered out
    with open_link(bus, node_id=2, own_ids=set(), protocol=PROTOCOL.with_profile(profile)) as link:
        while time.monotonic() - t0 < timeout_s and len(seen) < 2:
            for name in ("drive", "controller"):
                if not session.alive(name):
                    raise RuntimeError(f"the {name} node exited before its heartbeat "
                                       f"(code {session.procs[name].returncode}):\n{session.tail(name)}")
            d = link.recv(0.05)
            if d is None:
                continue
            if d.frame is DRIVE_HEARTBEAT and "drive" not in seen:
                seen["drive"] = time.monotonic() - t0
            elif d.frame is CONTROLLER_HEARTBEAT and "controller" not in seen:
                seen["controller"] = time.monotonic() - t0
    if len(seen) < 2:
        missing = {"drive", "controller"} - set(seen)
        raise RuntimeError(f"no heartbeat from {', '.join(sorted(missing))} within {timeout_s:g} s on {bus}")
    return seen


def offline_reference(ctrl: NodeConfig, duration_s: float, drive: DriveConfig) -> dict:
    """The offline study's metrics for the same gain file and settings (the 5 % target): the
    drive's rig, x0, (27)-(28) and plant step, the controller's switching law and set-point."""
    import numpy as np

    from firmware_py.scenario import load_scenario, parse_setpoint
    from gains.plant_check import load_offline
    from tools.metrics import control_metrics
    from tools.offline import simulate_sampled

    gf = load_offline(ctrl.gains)
    profile = (load_scenario(ctrl.scenario).profile if ctrl.scenario
               else parse_setpoint(ctrl.setpoint) if ctrl.setpoint else None)
    tr = simulate_sampled([gf], duration_s=duration_s, substeps=drive.substeps, switching=ctrl.switching,
                          disturbances=drive.disturbances(), x0=np.array(drive.x0, float), plant=drive.model(),
                          reference=profile.at if profile is not None else None)[0]
    m = control_metrics(tr.t_s, tr.x, tr.xhat, tr.u_v, tr.sigma, tr.switch_width)
    return {k: v for k, v in m.items() if k != "regulation"}


@dataclass
class HilOptions:
    """`dsmc hil`'s own options (the nodes' options it passes on are declared by the nodes)."""

    out: str = param("out/hil", help="output folder", kind="str", path="outdir")
    cores: str = param("auto", help="split: the drive off the controller's core; shared: both on one core, the "
                       "drive running while the controller waits; auto: split wherever there is a second core "
                       "(docs/hil.md, Layout)", choices=("auto", "split", "shared"))
    no_offline: bool = param(False, help="skip the offline comparison run")
    auth: bool = param(False, help="authenticate the command and state-request frames (with --profile fd or "
                       "fd-combined the positions too) with a key made for this session (OUT/frame.key; "
                       "docs/faults.md), unless --key-file gives one")
    allow_overload: bool = param(False, help="run a rate whose modelled bus load (--profile at --bitrate, "
                                 "--data-bitrate) is over 100 %: the frames then fit only on udp_multicast, which "
                                 "has no bit rate; refused without it")
    allow_plant_mismatch: bool = param(False, help="run a gain file made for another plant than --plant (a warning, "
                                       "recorded in report.json, instead of a refusal)")
    inject: str | None = param(None, help="faults to inject (docs/faults.md): clauses for drive.rx/tx and "
                               "controller.rx/tx go to the nodes, @bus clauses to an attacker process, e.g. "
                               "'drop:rate=0.01@drive.rx; flood:rate_hz=5000,count=100000@bus'", kind="str",
                               check=spec_problem)
    no_figures: bool = param(False, help="write report.json and report.md without the PNG figures")
    start_timeout_s: float = param(HEARTBEAT_TIMEOUT_S, help="how long both nodes may take to start (their first "
                                   "heartbeats; more in an emulated guest, where starting Python is ~20x slower); "
                                   "the session's other wall-clock limits grow by what it adds to the default",
                                   unit="s", gt=0, le=3600)

    @property
    def slack_s(self) -> float:
        """What --start-timeout-s adds to the default: added to the session's other wall-clock
        limits too (a host that starts Python slowly, as the emulated SocketCAN guest, also
        steps slowly)."""
        return max(0.0, self.start_timeout_s - HEARTBEAT_TIMEOUT_S)


CONTROLLER_OPTIONS = ("bus", "gains", "rate_hz", "mode", "duration_s", "switching", "phase_us", "sync_wait",
                      "late_policy", "spin_us", "missing_periods", "position_timeout_ms", "heartbeat_timeout_ms",
                      "position_limit_m",
                      "position_step_m", "speed_limit_m_s", "scenario", "setpoint", "rt", "baseline_s",
                      "mavlink", "mavlink_sysid", "mavlink_compid", "mavlink_key", "mavlink_tlm_hz", "start_disarmed", "key_file")
"""the controller's parameters `dsmc hil` takes and passes on (docs/hil.md; MAVLink: its section)"""
CONTROLLER_DEFAULTS = {"bus": "auto", "gains": str(default_gain_file()), "duration_s": 10.0, "baseline_s": 3.0}
"""where a session's defaults differ from the node's: the paper's gains, a 10 s run, 3 s of baseline"""
DRIVE_OPTIONS = ("profile", "bitrate", "data_bitrate", "plant", "substeps", "x0", "xi_x", "xi_y", "xi_x_scale", "xi_y_scale", "xi_y_amplitude_m",
                 "xi_y_phase_rad", "xi_y_pulses", "controller_timeout_ms", "watchdog_ms")
"""the drive's parameters `dsmc hil` takes and passes on"""


@dataclass
class SessionPlan:
    """Everything a session will run, checked before any process starts."""

    out: Path
    controller: NodeConfig
    drive: DriveConfig
    cores: str
    offline: bool
    hil: HilOptions
    """`dsmc hil`'s own options (figures, start-up limit)"""
    bus_load_pct: float = 0.0
    """the modelled bus load of the session's profile, rate and bit rates (`profiles.Profile.load_pct`)"""
    plant_mismatch: str | None = None
    """what differs between the gain file's plant and --plant, when --allow-plant-mismatch let it run"""
    attack: str | None = None
    """the @bus clauses of --inject, for the attacker process"""


def plan_session(args: argparse.Namespace) -> SessionPlan:
    """Every value `dsmc hil` was given, checked as the nodes will check it, with the gain
    file loaded and the layout worked out: nothing is started before this returns.

    :raises ParamError, GainFileError, ScenarioError, PlantMismatchError: one line naming the problem.
    """
    from firmware_py.scenario import load_scenario
    from gains.plant_check import load_offline

    hil = from_args(HilOptions, args)
    ctrl = values_from_args(NodeConfig, args, only=CONTROLLER_OPTIONS, defaults=CONTROLLER_DEFAULTS)
    drive = values_from_args(DriveConfig, args, only=DRIVE_OPTIONS)
    ctrl["inject"], drive["inject"], attack = hil_inject.parts(hil.inject)
    try:
        bus = resolve_bus(ctrl["bus"])
    except ValueError as exc:
        raise ParamError(f"--bus: {exc}") from None
    profile = PROFILES[drive.get("profile", "classic")]
    ctrl["profile"] = profile.name  # one --profile for both nodes
    why = open_problem(bus, fd=profile.fd)
    if why:
        raise ParamError(f"--bus {bus}: {why}")
    why = key_problem(profile.name, "--auth") if hil.auth else None
    if why:
        raise ParamError(why)
    gains = str(Path(ctrl["gains"]).resolve())
    if ctrl.get("mavlink_key"):
        ctrl["mavlink_key"] = str(Path(ctrl["mavlink_key"]).resolve())
    gf = load_offline(gains, expected_rate_hz=ctrl.get("rate_hz"))
    rate = gf.rate_hz
    # the drive cannot read the controller's gain file over CAN (nor could a real drive): the
    # session compares the rig's plant file with the plant the gain file was made for
    if drive.get("plant"):
        drive["plant"] = str(Path(drive["plant"]).resolve())
    plant = load_plant_file(drive.get("plant"))
    mismatch = check_gain_plant(gf.doc, plant.parameters, gain_source=gains, plant_name=plant.name,
                                allow_mismatch=hil.allow_plant_mismatch)
    if ctrl.get("scenario") and ctrl.get("duration_s") == CONTROLLER_DEFAULTS["duration_s"] \
            and getattr(args, "duration_s", None) is None:
        dur = load_scenario(ctrl["scenario"]).duration_s  # the scenario's, unless --duration says otherwise
        if dur:
            ctrl["duration_s"] = dur
    out = Path(hil.out)
    mode = ctrl.get("mode", "realtime")
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    cores = resolve_cores(hil.cores, ncpu) if mode == "realtime" else "split"
    if ctrl.get("sync_wait") is None:
        ctrl["sync_wait"] = "block" if cores == "shared" else "spin"
    if ctrl.get("spin_us") is None and cores == "shared":
        ctrl["spin_us"] = SHARED_SPIN_FRACTION * 1e6 / rate
    if mode != "realtime":
        ctrl["baseline_s"] = 0.0
    if ctrl.get("key_file"):
        ctrl["key_file"] = drive["key_file"] = str(Path(ctrl["key_file"]).resolve())
    if hil.start_timeout_s != HEARTBEAT_TIMEOUT_S:
        ctrl["wait_drive_s"] = hil.start_timeout_s  # the controller's wait starts when its own start-up is done
    ctrl.update(bus=bus, gains=gains, rate_hz=rate, log=str(out / "controller.mcap"),
                summary=str(out / "controller.json"))
    cfg_c = NodeConfig(**ctrl)
    cfg_c.validate()
    loop_timing(cfg_c, rate)  # the sync window against the rate
    why = mavlink_open_problem(cfg_c.mavlink_conn) if cfg_c.mavlink_conn.lower() != "none" else None
    if why:
        raise ParamError(f"--mavlink {cfg_c.mavlink_conn}: {why}")
    duration = cfg_c.duration_s or 0.0
    drive["allow_plant_mismatch"] = hil.allow_plant_mismatch  # the drive checks the gain file's plant too
    drive.update(bus=bus, mode=mode, rate_hz=rate, log_path=str(out / "drive.mcap"),
                 summary_path=str(out / "drive.json"), u_limit_v=gf.u_max_v,
                 max_seconds=duration * 20 + 120 + hil.slack_s)
    if cores == "shared":
        # the drive on the controller's core (the controller pins itself to the last one), its
        # log writer on the others, where the controller's goes too; SCHED_OTHER under the
        # SCHED_FIFO controller: the drive runs exactly when the controller yields (the sync
        # window, the sleep before the spin), never inside a tick
        drive.update(cpus=(ncpu - 1,), rt="off")
        if ncpu >= 2:
            drive["logger_cpus"] = tuple(range(ncpu - 1))
    else:
        drive["cpus"] = tuple(range(max(1, ncpu - 1)))  # keep the drive off the controller's core
    cfg_d = DriveConfig(**drive)
    cfg_d.validate()
    load = overload_check(cfg_d, hil.auth or bool(cfg_c.key_file), hil.allow_overload)
    try:  # the folder the session writes into, made and tried last: a refused value writes nothing
        out.mkdir(parents=True, exist_ok=True)
        (out / ".write-test").write_bytes(b"")
        (out / ".write-test").unlink()
    except OSError as exc:
        raise ParamError(f"--out {out}: cannot be written ({exc.strerror or exc})") from None
    if hil.auth and not cfg_c.key_file:  # a new key for every session: no frame of another verifies
        key = out / "frame.key"
        key.unlink(missing_ok=True)
        write_new_key(key)
        cfg_c.key_file = cfg_d.key_file = str(key.resolve())
    return SessionPlan(out=out, controller=cfg_c, drive=cfg_d, cores=cores, offline=not hil.no_offline, hil=hil,
                       bus_load_pct=load, plant_mismatch=mismatch, attack=attack)


def overload_check(drive: DriveConfig, auth: bool, allow: bool) -> float:
    """The modelled bus load (%) of the session; over 100 % refused unless `allow`.

    :raises ParamError: one line with the load and the profiles that would fit."""
    prof, rate, rates = drive.bus_profile, drive.rate_hz, (drive.bitrate, drive.data_bitrate)
    load = prof.load_pct(rate, *rates, auth=auth)
    if load <= 100.0 or allow:
        return load
    fits = [f"{p.name} {p.load_pct(rate, *rates, auth=auth):.0f} %" for p in PROFILES.values()
            if p.load_pct(rate, *rates, auth=auth) <= 100.0 and not (auth and p.auth_problem)]
    data = f"/{drive.data_bitrate / 1e6:g}" if prof.fd else ""
    raise ParamError(f"--rate {rate:g}: --profile {prof.name} would load the CAN bus {load:.0f} % at "
                     f"{drive.bitrate / 1e6:g}{data} Mbit/s (over 100 %); "
                     + (f"profiles that fit: {', '.join(fits)}; " if fits else "")
                     + "or --allow-overload (udp_multicast only: it has no bit rate)")


def run(args: argparse.Namespace) -> int:
    from firmware_py.gainfile import GainFileError
    from firmware_py.scenario import ScenarioError

    try:
        plan = plan_session(args)
    except (ParamError, GainFileError, ScenarioError, PlantFileError, PlantMismatchError) as exc:
        print(f"dsmc hil: {exc}")
        return 2
    out = plan.out
    out.mkdir(parents=True, exist_ok=True)
    c, d = plan.controller, plan.drive
    py = sys.executable
    drive_argv = [py, "-m", "plant_sim", *argv_for(d)]
    ctrl_argv = [py, "-m", "firmware_py", *argv_for(c)]
    # a session's outputs are its own: stale files of an earlier run must not be reported
    for name in ("controller.mcap", "drive.mcap", "controller.json", "drive.json", "report.json", "report.md",
                 "attacker.json"):
        (out / name).unlink(missing_ok=True)
    session = Session(out)

    def on_signal(signum, _frame):
        raise KeyboardInterrupt

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rate, duration = c.rate_hz or 0.0, c.duration_s or 0.0
    result: dict = {"bus": c.bus, "mode": c.mode, "rate_hz": rate, "gains": c.gains, "duration_s": duration,
                    "cores": plan.cores, "profile": d.profile, "modelled_bus_load_pct": plan.bus_load_pct,
                    "sync_wait": c.sync_wait, "spin_us": c.spin_us, "late": c.late_policy,
                    "controller_argv": ctrl_argv[1:], "drive_argv": drive_argv[1:], "plant": d.plant_doc(),
                    "plant_mismatch": plan.plant_mismatch}
    print(f"dsmc hil: {c.mode} session at {rate:g} Hz on {c.bus}, gains {Path(c.gains).name}, plant "
          f"{d.plant_file.name}, {duration:g} s" + (f", cores {plan.cores}" if c.mode == "realtime" else "")
          + f", profile {d.profile} (modelled bus load {plan.bus_load_pct:.1f} %)")
    if plan.plant_mismatch:
        print(f"dsmc hil: warning: {plan.plant_mismatch} (--allow-plant-mismatch)")
    t_start = time.monotonic()
    exit_code = 0
    ncpu = os.cpu_count() or 1
    affinity_before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        if plan.attack:  # first, so it hears the session from its first frame
            others = sorted(affinity_before or range(ncpu))[:-1]  # off the controller's core
            session.start(hil_inject.ATTACKER, hil_inject.attacker_argv(c.bus, plan.attack, out / "attacker.json",
                                                                        others, auth=bool(c.key_file),
                                                                        profile=d.profile))
            hil_inject.wait_ready(session)
        session.start("drive", drive_argv)
        session.start("controller", ctrl_argv)
        result["heartbeat_s"] = wait_for_heartbeats(c.bus, session, plan.hil.start_timeout_s, d.bus_profile)
        result["supervisor_cpus"] = keep_off_the_loop_core(ncpu)
        limit = (duration * 20 + 60 if c.mode == "lockstep" else duration + 30) + plan.hil.slack_s
        if not _wait_with_progress(session.procs["controller"], limit, duration if c.mode == "realtime" else None):
            print(f"dsmc hil: the controller did not finish within {limit:g} s; stopping the session")
            exit_code = 1
            result["timed_out"] = True
        try:
            session.procs["drive"].wait(5.0)
        except subprocess.TimeoutExpired:
            pass
    except KeyboardInterrupt:
        print("dsmc hil: interrupted; stopping both nodes")
        exit_code = 130
        result["interrupted"] = True
    except RuntimeError as exc:
        print(f"dsmc hil: {exc}")
        exit_code = 1
    finally:
        codes = session.stop_all()
        for s, h in old.items():
            signal.signal(s, h)
        if affinity_before is not None:
            try:  # a caller in the same process (tests, a notebook) gets its cores back
                os.sched_setaffinity(0, affinity_before)
            except OSError:
                pass
    result["exit_codes"] = codes
    result["wall_s"] = time.monotonic() - t_start
    summaries = {}
    for name in ("controller", "drive"):
        p = out / f"{name}.json"
        if p.exists():
            try:
                summaries[name] = json.loads(p.read_text())
            except ValueError:
                summaries[name] = {"error": f"{p} is not valid JSON"}
    if plan.attack or c.inject or d.inject:
        result.update(hil_inject.collect(out, summaries))
    for name, code in codes.items():  # every node that failed says why (often both: one fault, seen by both)
        if code not in (0, None):
            # the node's own reason first, on the one line a user reads (e.g. the bus went away)
            reason = (summaries.get(name) or {}).get("exit_reason")
            print(f"dsmc hil: the {name} node exited with code {code}" + (f": {reason}" if reason else "")
                  + f"\n{session.tail(name)}")
            exit_code = exit_code or 1
    logs = [str(out / f"{n}.mcap") for n in ("controller", "drive") if (out / f"{n}.mcap").exists()]
    if not logs:
        print("dsmc hil: no logs were written")
        return exit_code or 1
    offline = None
    if plan.offline and exit_code == 0:
        offline = offline_reference(c, duration, d)
    from tools.report import assemble_report, write_report
    from tools.verdict import EXIT_CODES, one_line

    rep, ctrl_log, drive_log = assemble_report(logs, summaries=summaries, offline=offline,
                                               extra={"session_run": result})
    _print_summary(rep)
    try:
        write_report(rep, out, ctrl_log, drive_log, figures=not plan.hil.no_figures)
        print(f"dsmc hil: report in {out / 'report.md'}")
    except OSError as exc:  # e.g. the disk the logs filled: the figures or report.json cannot be written
        print(f"dsmc hil: report not written to {out}: {exc.strerror or exc}")
    print("dsmc hil: " + one_line({"outcome": rep["outcome"], "reasons": rep["outcome_reasons"]}))
    if exit_code == 130:
        return exit_code
    return EXIT_CODES[rep["outcome"]]


def _wait_with_progress(proc: subprocess.Popen, limit_s: float, expected_s: float | None) -> bool:
    """Wait for `proc` at most `limit_s`, with a bar of the wall time on a terminal (a real-time
    session runs its duration plus the baseline; lockstep runs as fast as it can: a counter).
    Polls at 4 Hz, off the controller's core. False on timeout."""
    t0 = time.monotonic()
    with bar(expected_s, "session", "s") as b:
        last = t0
        while proc.poll() is None:
            now = time.monotonic()
            if now - t0 > limit_s:
                return False
            try:
                proc.wait(0.25)
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            b.update(now - last)
            last = now
    return True


def _fmt(d: dict | None, keys) -> str:
    if not d:
        return "-"
    return " ".join(f"{k}={d[k]:.1f}" if isinstance(d.get(k), (int, float)) else f"{k}=-" for k in keys)


def _print_summary(rep: dict) -> None:
    t, lk, c = rep.get("timing", {}), rep.get("link", {}), rep.get("control", {})
    print(f"  ticks {t.get('ticks')}  overruns {t.get('overruns')} deadlines skipped, {t.get('overrun_pct', '-')} % of deadlines"
          f"  records dropped {rep.get('records_dropped')}")
    print(f"  lateness us: {_fmt(t.get('lateness_us'), ('p50', 'p99', 'p999', 'max'))}"
          f"  (same-run spin loop: {_fmt(t.get('spin_baseline_us'), ('p50', 'p99', 'p999'))})")
    lm = t.get("late_measurements")
    if lm and lm.get("policy"):  # real time only: lockstep waits for every position
        print(f"  no position in the window: {lm['predicted_steps']} steps predicted, "
              f"{lm['corrected_next_tick']} corrected a tick later ({lm['policy']})")
    print(f"  tick exec us: {_fmt(t.get('exec_us'), ('p50', 'p99', 'max'))}")
    load = lk.get("bus_load_pct")
    load_s = f"{load:.1f} %" if isinstance(load, (int, float)) else "-"
    print(f"  round trip us: {_fmt(lk.get('rtt_us'), ('p50', 'p99', 'max'))}  frames lost {lk.get('frames_lost')}"
          f"  bus load {load_s}")
    if isinstance(load, (int, float)) and load > 100.0:
        # the drive's model of the rig's CAN bus (worst-case frame lengths at --bitrate)
        print(f"  warning: a {load:.0f} % bus load does not fit a real CAN bus at this bit rate: the session "
              f"ran only because udp_multicast has no bit rate (--allow-overload; --profile fd-combined fits)")
    if c:
        print(f"  control: ISE {c['ISE']:.4g} IAE {c['IAE']:.4g} ITAE {c['ITAE']:.4g} ITSE {c['ITSE']:.4g}"
              f" energy {c['energy']:.4g} V^2 s")
    if rep.get("offline_ratio"):
        print("  HIL/offline: " + " ".join(f"{k} {v:.3f}" for k, v in rep["offline_ratio"].items() if v is not None))


def register(ap: argparse.ArgumentParser) -> None:
    add_params(ap, NodeConfig, only=CONTROLLER_OPTIONS, defaults=CONTROLLER_DEFAULTS,
               default_texts={"sync_wait": "block with --cores shared, else spin",
                              "spin_us": "h/2 with --cores shared, else the node's max(200 us, h/4)",
                              "duration_s": "10 s, or the scenario's"})
    add_params(ap, DriveConfig, only=DRIVE_OPTIONS)
    add_params(ap, HilOptions)
    ap.set_defaults(func=run)
