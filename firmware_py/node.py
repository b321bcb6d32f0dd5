"""The controller node: gain file -> kernel, supervisor, fixed-rate loop over CAN, MCAP logs.

Real-time tick k (docs/hil.md "Real time"), deadlines d_k = t0 + k h of `time.monotonic_ns`:

    sleep to d_k - spin, drain (outside the tick), spin to d_k    lateness = wake - d_k
    send SYNC (sync_count = k mod 256)
    poll (non-blocking drain; --sync-wait block: sleep in select between polls) until this
    SYNC's position has arrived or d_k + phase passes
                                             (the sync window; phase default 0.4 h)
    this SYNC's POSITION (sample_count =     fresh; else stale (counted) and, with --late
    sync_count mod 16)                       predict, the step goes on the observer's own
                                             prediction of y; a late y of the previous
                                             (predicted) step, if it came, first corrects
                                             the state exactly (kernels.correct_previous);
                                             --late hold steps on the newest old y. Drive
                                             heartbeats update the supervisor
    supervisor watchdogs                     -> SAFE / STOPPED (the 50 ms position watchdog
                                             counts any new position, fresh or one tick late:
                                             at 5 kHz the round trip exceeds the phase)
    RUNNING: r(t_k) -> kernel, step(y), send VOLTAGE_CMD(answers_counter, ENABLE, u)
    SAFE:    send VOLTAGE_CMD(0 V, no ENABLE)
    log hand-off: /timing and /controller rows into shared-memory rings (ring.write)
    every rate/10 ticks: CONTROLLER_HEARTBEAT
    end of tick; if it ended after d_(k+1), the missed deadlines are skipped (counted in
    `overruns`, the tick's `overrun` field = deadlines skipped), never caught up.

Timing record per tick (/timing): t_ns wake-up time, deadline_ns d_k, lateness_ns, exec_ns =
the tick's work (SYNC send + everything from the drain to the end of the tick; the deliberate
phase wait is excluded), io_ns = time inside bus calls (SYNC, drain, command, heartbeat),
overrun (deadlines skipped after this tick), meas_age_ns = step time minus the arrival time
of the newest position (kernel receive time stamp; -1 on ticks without a step), meas = 1
predicted step, 2 held (old y), + 4 if a late y was folded in first.
Controller record (/controller): t_s = (k - k_first) h, the deadline of this tick counted
from the first step (the sample instant t_k of the contract, t = 0 as the drive's; skipped
deadlines leave gaps, they do not shift time), y used, xhat the estimate for t_k used by this step, u the
command computed (applied by the drive from t_(k+1)), u_dot = (u_k - u_(k-1)) / h, sigma[0].

Lockstep: on each POSITION (counter c_k) step and send VOLTAGE_CMD answering c_k; no SYNC; the
tick is triggered by the frame, `deadline_ns` is its arrival, lateness is receive-to-wake.

Bus I/O dominates the tick (python-can udp_multicast: ~20-80 us per send, ~26 us per frame
received; kernel step + log hand-off ~13 us), so the node attaches a kernel BPF filter to its
socket that drops its own echoes and DRIVE_STATUS (`install_echo_filter`): only POSITION and
DRIVE_HEARTBEAT (and anything malformed, to be counted) reach python-can.

Real-time measures (firmware_py/rt.py) are applied before the logger is spawned; SCHED_FIFO
is reset on fork and the logger is moved off the loop's core. The same-run spin baseline is
measured under SCHED_OTHER with the drive up and idle, half just before RUNNING and half after
the loop (the drive back in IDLE), and pooled. Exit codes: 0 done (duration or signal), 2 bad
input (raised before `run`), 3 ended in a fault (SAFE, no drive, never RUNNING).

Summaries are computed from the same per-tick rows that go to /timing (`timing_summary`
works on a /timing array read back from the MCAP file just as well).
"""
from __future__ import annotations

import gc
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_py import clock, rt
from firmware_py.gainfile import GainFile, load_gain_file
from firmware_py.echo_filter import install_echo_filter
from firmware_py.kernels import make_kernel
from firmware_py.link import Link, open_link, parse_bus_spec
from firmware_py.logring import CONTROLLER_FIELDS, TIMING_FIELDS, EventRing, Ring
from firmware_py.protocol import (CONTROLLER_HEARTBEAT, DRIVE_HEARTBEAT, DRIVE_STATE_REQUEST, DRIVE_STATUS,
                                  POSITION, PROTOCOL, SYNC, VOLTAGE_CMD, ControllerFlags, ControllerState,
                                  DriveFlags, DriveStateRequest, VoltageFlags)
from firmware_py.scenario import Profile, constant, load_scenario, parse_setpoint
from firmware_py.supervisor import Supervisor

S = ControllerState
NODE_ID = 2
HEARTBEAT_HZ = 10
DEFAULT_PHASE_FRACTION = 0.4
MAX_PHASE_FRACTION = 0.8
RING_SECONDS = 40.0
"""log rings hold this much of the loop's records (rounded up to a power of two)"""
WINDOW_MIN_SLACK_US = 150.0
"""default window only if at least this much of the period is left after it (a tick's work)"""
LATE_POLICIES = ("predict", "hold")
"""no y_k in the sync window: step on the observer's prediction and correct the state exactly
when y_k comes one tick late (kernels.correct_previous), or hold: step on the newest y"""
"""the sync window, as a fraction of the period: the longest the tick waits for this SYNC's position"""
DEFAULT_SPIN_US = 200.0
EXIT_OK, EXIT_USAGE, EXIT_FAULT = 0, 2, 3


class ConfigError(ValueError):
    """A bad option or input file; one line, naming it (exit code 2)."""


@dataclass
class NodeConfig:
    """Options of the node (see `python -m firmware_py --help`); times in s, rates in Hz."""

    bus: str
    gains: str
    rate_hz: float | None = None  # None: the gain file's rate
    mode: str = "realtime"  # realtime | lockstep
    duration_s: float | None = None  # None: the scenario's, else until a signal
    switching: str = "sign"
    phase_us: float | None = None  # None: DEFAULT_PHASE_FRACTION * h (0 if h - that < 150 us, with predict)
    sync_wait: str = "spin"  # the sync window: "spin" (poll) or "block" (sleep in select)
    spin_us: float | None = None  # None: max(200 us, h/4), at most h
    late_policy: str = "predict"  # no y_k in the window: "predict" (and correct when it comes) or "hold"
    log: str | None = None
    summary: str | None = None
    scenario: str | None = None
    setpoint: str | None = None
    rt: str = "auto"
    cpu: int | None = None
    baseline_s: float = 1.0  # bare spin-loop baseline, s: half before the session, half after
    wait_drive_s: float = 10.0
    arm_timeout_s: float = 2.0
    heartbeat_timeout_ms: float = 500.0
    position_timeout_ms: float | None = None  # None: 50 ms real time, 1000 ms lockstep
    safe_hold_ms: float = 100.0
    extra_metadata: dict = field(default_factory=dict)


def _pow2_at_least(n: int) -> int:
    return 1 << max(1, int(n) - 1).bit_length()


class Node:
    """One controller session. `Node(cfg)` loads and validates everything (raises
    ConfigError / GainFileError), `run()` runs it and returns the exit code."""

    def __init__(self, cfg: NodeConfig):
        self.cfg = cfg
        if cfg.mode not in ("realtime", "lockstep"):
            raise ConfigError(f"--mode {cfg.mode!r}: valid: realtime, lockstep")
        if cfg.rt not in ("auto", "off"):
            raise ConfigError(f"--rt {cfg.rt!r}: valid: auto, off")
        if cfg.rate_hz is not None and not (cfg.rate_hz > 0 and math.isfinite(cfg.rate_hz)):
            raise ConfigError(f"--rate {cfg.rate_hz}: must be a positive number of Hz")
        if cfg.duration_s is not None and not (cfg.duration_s > 0 and math.isfinite(cfg.duration_s)):
            raise ConfigError(f"--duration {cfg.duration_s}: must be a positive number of seconds")
        try:
            self.bus_spec = str(parse_bus_spec(cfg.bus))
        except ValueError as e:
            raise ConfigError(f"--bus: {e}") from None
        self.gf: GainFile = load_gain_file(cfg.gains, expected_rate_hz=cfg.rate_hz)
        self.rate_hz = self.gf.rate_hz
        self.h_ns = int(round(1e9 / self.rate_hz))
        try:
            self.kernel = make_kernel(self.gf, switching=cfg.switching)
        except ValueError as e:
            raise ConfigError(f"--switching: {e}") from None
        h_us = self.h_ns / 1e3
        if cfg.phase_us is None:
            phase_us = DEFAULT_PHASE_FRACTION * h_us
            if cfg.late_policy == "predict" and h_us - phase_us < WINDOW_MIN_SLACK_US:
                # the window and a tick do not both fit (5 kHz: 80 + ~75-150 us of 200): no
                # window; every step goes on the prediction and is corrected a tick later.
                # Measured at 5 kHz: overruns 5.4 % -> 2.8 %, ISE 0.999x offline either way
                phase_us = 0.0
        else:
            phase_us = cfg.phase_us
            if not 0 <= phase_us <= MAX_PHASE_FRACTION * h_us:
                raise ConfigError(f"--phase-us {phase_us:g}: must be >= 0 and <= {MAX_PHASE_FRACTION:g} h = "
                                  f"{MAX_PHASE_FRACTION * h_us:g} us at {self.rate_hz:g} Hz (the command must "
                                  f"still reach the drive before the next SYNC)")
        if cfg.sync_wait not in ("spin", "block"):
            raise ConfigError(f"--sync-wait {cfg.sync_wait!r}: must be spin or block")
        if cfg.late_policy not in LATE_POLICIES:
            raise ConfigError(f"--late {cfg.late_policy!r}: must be one of {', '.join(LATE_POLICIES)}")
        # default margin: 300 us, or h/4 at low rates: after a long sleep the vCPU of this VM
        # can take more than 300 us to run again when the host is busy
        spin_us = max(DEFAULT_SPIN_US, h_us / 4) if cfg.spin_us is None else cfg.spin_us
        if not spin_us >= 0:
            raise ConfigError(f"--spin-us {spin_us:g}: must be >= 0")
        self.phase_ns = int(phase_us * 1e3)
        self.spin_ns = int(min(spin_us, h_us) * 1e3)
        self.duration_s = cfg.duration_s
        self.profile: Profile = constant(0.0)
        if cfg.scenario and cfg.setpoint:
            raise ConfigError("--scenario and --setpoint: give one of them")
        if cfg.scenario:
            sc = load_scenario(cfg.scenario)
            self.profile = sc.profile
            if self.duration_s is None:
                self.duration_s = sc.duration_s
        elif cfg.setpoint:
            self.profile = parse_setpoint(cfg.setpoint)
        if cfg.cpu is not None:
            try:
                allowed = os.sched_getaffinity(0)
            except AttributeError:
                allowed = set(range(os.cpu_count() or 1))
            if cfg.cpu not in allowed:
                raise ConfigError(f"--cpu {cfg.cpu}: not one of this process's CPUs {sorted(allowed)}")
        pos_ms = cfg.position_timeout_ms if cfg.position_timeout_ms is not None else (
            50.0 if cfg.mode == "realtime" else 1000.0)
        self.sup = Supervisor(self._queue_event, heartbeat_timeout_ns=int(cfg.heartbeat_timeout_ms * 1e6),
                              position_timeout_ns=int(pos_ms * 1e6), safe_hold_ns=int(cfg.safe_hold_ms * 1e6))
        self._pending_events: list = []
        self._stop_request = ""
        self.exit_reason = ""
        self.rt_info: dict = {}
        self.baseline_ns = np.zeros(0, np.int64)
        self.baseline_parts: dict[str, np.ndarray] = {}
        # measurement state, written by the frame sink
        self._y = np.zeros(2)
        self._pos_sample = -1          # Position.sample_count of the newest position
        self._y_late = np.zeros(2)     # y of the last (predicted) step, come late
        self._late_new = False
        self._late_counter = 0         # its alive counter (a command after the correction answers it)
        self._pred_sample = -1         # sample_count awaited for a correction; -1 none
        self._pos_alive = False        # a late position came (the drive is alive)
        self._pos_counter = 0
        self._pos_arrival_ns = -1
        self._pos_new = False
        self._have_pos = False
        self._drive_flags = 0
        self._drive_rtt_us = -1
        self._wall_offset_ns = time.time_ns() - time.monotonic_ns()
        # counters
        self.overruns = 0
        self.stale = 0
        self.fresh = 0
        self.predicted = 0        # steps on the observer's prediction (no y_k in the window)
        self.late_corrected = 0   # of those, corrected when y_k came in the next tick
        self.ticks = 0
        self.steps = 0
        self.stalls_logged = 0
        self.link: Link | None = None
        self.logger = None
        self.rings: list[Ring] = []

    # ------------------------------------------------------------------ events
    def _queue_event(self, t_ns: int, kind: str, text: str = "", **fields: Any) -> None:
        # called from inside a tick: only queue; written to the ring after the tick ends
        self._pending_events.append((t_ns, kind, text, fields))

    def _flush_events(self) -> None:
        if not self._pending_events:
            return
        pend, self._pending_events = self._pending_events, []
        if self.events is not None:
            for t_ns, kind, text, fields in pend:
                self.events.emit(t_ns, kind, text, **fields)

    def event(self, kind: str, text: str = "", **fields: Any) -> None:
        """Emit now (outside ticks only)."""
        self._queue_event(time.monotonic_ns(), kind, text, **fields)
        self._flush_events()

    # ------------------------------------------------------------------ frames
    def _on_frame(self, d) -> None:
        f = d.frame
        if f is POSITION:
            v = d.values
            sc = v["sample_count"]
            if sc == self._pred_sample:
                # y of the step that went on a prediction: kept for the correction at the
                # start of the next tick, not taken as the newest measurement
                self._y_late[0] = v["y1_m"]
                self._y_late[1] = v["y2_m"]
                self._late_counter = d.counter
                self._late_new = True
                self._pred_sample = -1
                self._pos_alive = True
                return
            y = self._y
            y[0] = v["y1_m"]
            y[1] = v["y2_m"]
            self._pos_sample = sc
            self._pos_counter = d.counter
            ts = d.timestamp
            # the kernel's receive time stamp (CLOCK_REALTIME) moved to the monotonic clock;
            # Link.rx_ns is the drain time, which says nothing about when the frame came in
            self._pos_arrival_ns = int(ts * 1e9) - self._wall_offset_ns if ts > 0.0 else d.rx_ns
            self._pos_new = True
        elif f is DRIVE_HEARTBEAT:
            v = d.values
            self._drive_flags = v["flags"]
            self.sup.on_drive_heartbeat(v["state"], d.rx_ns)
        elif f is DRIVE_STATUS:
            self._drive_rtt_us = d.values["rtt_us"]

    # ------------------------------------------------------------------ setup
    def _metadata(self) -> dict:
        gf = self.gf
        cert = {k: v for k, v in gf.certificate.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)}
        import can
        import mcap
        try:
            from importlib.metadata import version
            mcap_v = version("mcap")
        except Exception:
            mcap_v = getattr(mcap, "__version__", "?")
        return {
            "role": "controller", "node_id": NODE_ID, "gains_path": os.path.abspath(gf.path),
            "gains_sha256": gf.sha256, "method": gf.method, "certificate": cert,
            "switching": self.cfg.switching, "bus": self.bus_spec, "rate_hz": self.rate_hz,
            "h_s": gf.h, "mode": self.cfg.mode, "phase_us": self.phase_ns / 1e3, "spin_us": self.spin_ns / 1e3,
            "u_max_v": gf.u_max_v, "duration_s": self.duration_s, "setpoint": self.profile.describe(),
            "rt": self.rt_info, "t0_ns_clock": "time.monotonic_ns",
            "versions": {"python": sys.version.split()[0], "numpy": np.__version__, "python-can": can.__version__,
                         "mcap": mcap_v, "firmware_py": "0.1.0"},
            **self.cfg.extra_metadata,
        }

    def _setup_logs(self) -> None:
        # RING_SECONDS of records: at 5 kHz on a 2-core host the logger, which shares its core
        # with the drive, writes slower than the loop produces (measured: 7590 of 40393 /timing
        # records dropped with 6 s of ring); the ring holds the backlog until it catches up
        cap = _pow2_at_least(max(16384, int(self.rate_hz * RING_SECONDS)))
        self.timing_ring = Ring.create("/timing", TIMING_FIELDS, cap)
        self.ctrl_ring = Ring.create("/controller", CONTROLLER_FIELDS, cap)
        self.events = EventRing.create("/events", capacity=4096)
        self.rings = [self.timing_ring, self.ctrl_ring, self.events]
        self.trec = self.timing_ring.record()
        self.crec = self.ctrl_ring.record()
        self._c_xhat = self.crec["xhat"]
        # in-process copy of every /timing row, for the summary (chunks of 64k rows)
        self._hist_chunks: list[np.ndarray] = [np.zeros((65536, self.timing_ring.width), np.int64)]
        self._hist_n = 0
        self._log_enabled = self.cfg.log is not None
        if self._log_enabled:
            from firmware_py.mcaplog import LoggerProcess
            self.logger = LoggerProcess(self.cfg.log, self.rings, self._metadata()).start()
            self._unpin_logger()

    def _control_step(self, t_k: float, predicted: bool = False) -> float:
        """The control law of one sample instant, shared by both loops: the set-point r(t_k),
        the estimate for t_k into the /controller row, the kernel step (on y, or on the
        observer's prediction of it when y_k has not come). Returns u (V)."""
        kernel = self.kernel
        kernel.set_reference(self.profile.value(t_k))
        np.copyto(self._c_xhat, kernel.estimate())
        if predicted:
            return kernel.step_predicted().item(0)
        return kernel.step(self._y).item(0)

    def _fill_controller_row(self, t_k: float, u_v: float, u_prev_v: float) -> None:
        """The rest of the /controller row (t_s, y, u, u_dot, sigma), after the command is out."""
        crec = self.crec
        crec["t_s"][0] = t_k
        self.kernel.last_y(crec["y"])  # the y the step used (the prediction, on a predicted step)
        crec["u"][0] = u_v
        crec["u_dot"][0] = (u_v - u_prev_v) / self.gf.h
        crec["sigma"][0] = self.kernel.sigma.item(0) if self.kernel.n_s else 0.0

    def _unpin_logger(self) -> None:
        """The logger was spawned after the affinity was set: give it the other cores."""
        pid = self.logger.pid if self.logger else None
        pinned = self.rt_info.get("granted", {}).get("affinity")
        if not pid or not pinned:
            return
        try:
            allowed = set(range(os.cpu_count() or 1))
            others = allowed - set(pinned)
            os.sched_setaffinity(pid, others or allowed)
            self.rt_info["logger_affinity"] = sorted(others or allowed)
        except OSError as e:
            self.rt_info["logger_affinity"] = f"not changed: {e}"

    def _install_signals(self) -> None:
        def on_signal(signum, _frame):
            self._stop_request = signal.Signals(signum).name
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, on_signal)

    # ------------------------------------------------------------------ hot path helpers
    def _hist_append(self) -> None:
        n = self._hist_n
        chunk = self._hist_chunks[-1]
        i = n - (len(self._hist_chunks) - 1) * 65536
        if i >= 65536:
            chunk = np.zeros_like(chunk)  # rare: every 65536 ticks
            self._hist_chunks.append(chunk)
            i = 0
        chunk[i] = self.trec.words
        self._hist_n = n + 1

    def timing_rows(self) -> np.ndarray:
        """Every /timing row of the session so far, as the structured dtype of /timing."""
        if self._hist_n == 0:
            return np.zeros(0, self.timing_ring.spec.dtype)
        allr = np.concatenate(self._hist_chunks)[: self._hist_n]
        return np.ascontiguousarray(allr).view(self.timing_ring.spec.dtype).reshape(-1)

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        cfg = self.cfg
        self._install_signals()
        self._cpu_start = _cpu_times()
        self.rt_info = rt.apply_rt(cfg.rt, cpu=cfg.cpu, period_ns=self.h_ns, spin_ns=self.spin_ns,
                                   phase_ns=self.phase_ns if cfg.mode == "realtime" and cfg.sync_wait == "spin" else 0)
        if cfg.mode == "lockstep":
            self.rt_info.setdefault("notes", []).append("lockstep: deadlines do not apply")
        self.events = None
        code = EXIT_OK
        try:
            self._setup_logs()
            self.event("note", "controller booting", rt=self.rt_info)
            self.link = open_link(self.bus_spec, NODE_ID)
            # DRIVE_STATUS (the drive's applied voltage and round trip) is for the drive's own
            # log and for candump: the controller does not act on it, so it does not take it in
            self.rt_info["echo_filter"] = install_echo_filter(
                self.link, also_drop=(PROTOCOL.arbitration_id(DRIVE_STATUS),))
            self.event("note", "link open", bus=self.bus_spec, echo_filter=self.rt_info["echo_filter"])
            self.kernel.reset()
            # before the drive is asked to run: a first collection costs 6-60 ms here, and the
            # drive's 50 ms watchdog starts when it enters RUNNING
            rt.freeze_gc()
            self.sup.booted(time.monotonic_ns())
            self._flush_events()
            if self._wait_for_drive():
                if cfg.mode == "realtime":
                    self._loop_realtime()
                else:
                    self._loop_lockstep()
            code = self._shutdown()
        except BaseException:
            self._emergency_stop()
            raise
        finally:
            self._close()
        return code

    def _send_request(self, state: DriveStateRequest) -> None:
        self.link.send_frame(DRIVE_STATE_REQUEST, requested_state=state)

    def _send_heartbeat(self, tet_ns: int = 0) -> None:
        flags = 0
        if self.stale and self.steps and self._last_stale:
            flags |= ControllerFlags.MEASUREMENT_STALE
        if self._last_overrun:
            flags |= ControllerFlags.OVERRUN
        if self.cfg.mode == "lockstep":
            flags |= ControllerFlags.LOCKSTEP
        st = self.link.stats
        if st.crc_errors:
            flags |= ControllerFlags.CRC_ERROR
        if st.bad_length or st.unknown_id or st.out_of_range:
            flags |= ControllerFlags.BAD_FRAME_SEEN
        if st.counter_jumps:
            flags |= ControllerFlags.COUNTER_JUMP
        ov = self.overruns
        tet = tet_ns // 1000
        self.link.send_frame(CONTROLLER_HEARTBEAT, state=self.sup.state, flags=int(flags),
                             overruns=ov if ov < 65535 else 65535, tet_us=tet if tet < 65535 else 65535)

    _last_stale = False
    _last_overrun = False

    def _wait_for_drive(self) -> bool:
        """WAITING_FOR_DRIVE at 10 Hz heartbeats until the drive's heartbeat; then ARMED and
        RUNNING requested. False if stopped before (signal, timeout)."""
        sup, link = self.sup, self.link
        t_end = time.monotonic_ns() + int(self.cfg.wait_drive_s * 1e9)
        next_hb = 0
        while sup.state == S.WAITING_FOR_DRIVE:
            now = time.monotonic_ns()
            if self._stop_request:
                sup.stop(now, "signal " + self._stop_request + " while waiting for the drive")
                self.exit_reason = "signal " + self._stop_request
                break
            if now > t_end:
                sup.stop(now, f"no drive heartbeat within {self.cfg.wait_drive_s:g} s")
                self.exit_reason = "drive not found"
                break
            if now >= next_hb:
                self._send_heartbeat()
                next_hb = now + 100_000_000
            d = link.recv(min(0.1, max(0.0, (next_hb - time.monotonic_ns()) / 1e9)))
            if d is not None:
                self._on_frame(d)
                link.drain(self._on_frame)
            self._flush_events()
        self._flush_events()
        if sup.state != S.ARMED:
            return False
        self._measure_baseline()
        self._send_request(DriveStateRequest.RUNNING)
        return True

    def _measure_baseline(self, when: str = "before") -> None:
        """The bare spin loop the session's lateness is compared with, measured in the same
        run on the same core with the drive up and idle (its boot, imports and JIT would
        otherwise load the machine during the baseline only): half of `--baseline-s` just
        before RUNNING (`when` "before") and half after the loop, the drive set back to IDLE
        ("after"). Why both: this host's steal drifts over tens of seconds (0 % to 30 % within
        the hour), so a baseline taken only before a 50 s session can describe a different
        machine than the session ran on; bracketing it pools both ends of the run."""
        cfg = self.cfg
        if not (cfg.baseline_s > 0 and cfg.mode == "realtime"):
            return
        half = max(100, int(cfg.baseline_s * self.rate_hz / 2))
        # under SCHED_OTHER: a bare spin loop under SCHED_FIFO would be RT-throttled
        fifo = "sched_fifo" in self.rt_info["granted"] and when == "before"
        if fifo:
            rt.set_fifo(False)
        part = clock.measure_spin_baseline(self.rate_hz, half)
        if fifo:
            rt.set_fifo(True)
        self.baseline_parts[when] = part
        self.baseline_ns = np.concatenate([self.baseline_parts[k] for k in ("before", "after")
                                           if k in self.baseline_parts])
        # what queued meanwhile (drive heartbeats) is taken now, with fresh receive times
        self.link.drain(self._on_frame)
        self.event("baseline", f"bare spin loop, same run, drive idle ({when} the session)", rate_hz=self.rate_hz,
                   when=when, lateness_us=clock.percentiles_us(part))

    # ------------------------------------------------------------------ real time
    def _loop_realtime(self) -> None:
        cfg = self.cfg
        sup, link = self.sup, self.link
        h, phase, spin = self.h_ns, self.phase_ns, self.spin_ns
        hf = self.gf.h
        clockf = time.monotonic_ns
        sleep_until = clock.sleep_until
        send = link.send_frame
        drain = link.drain
        recv = link.recv
        block = cfg.sync_wait == "block"
        sink = self._on_frame
        control_step = self._control_step
        fill_row = self._fill_controller_row
        tw = self.trec.words
        tring, cring = self.timing_ring, self.ctrl_ring
        trow, crow = self.trec.row, self.crec.row
        log_on = self._log_enabled
        hist = self._hist_append
        hb_every = max(1, int(round(self.rate_hz / HEARTBEAT_HZ)))
        enable = VoltageFlags.ENABLE
        off = VoltageFlags(0)
        RUNNING, SAFE, STOPPED, ARMED = S.RUNNING, S.SAFE, S.STOPPED, S.ARMED
        n_run_max = int(round(self.duration_s * self.rate_hz)) if self.duration_s else -1
        arm_deadline = clockf() + int(cfg.arm_timeout_s * 1e9)
        u_prev = 0.0
        k_run = 0  # steps taken
        k_first = 0  # deadline index of the first step (t = 0)
        last_exec = 0
        rerequest_every = hb_every

        def warm():
            # before the deadline, outside the tick: takes heartbeats and late positions off
            # the socket (a late one counts as new, and stale, in the next tick) and wakes up
            # the receive path after the sleep
            drain(sink)

        # Which instant a position belongs to: a SYNC-triggered drive echoes the SYNC's count
        # in Position.sample_count (exact); a free-running one does not (FREE_TRIGGER in its
        # heartbeat), and then "fresh" falls back to "arrived after this SYNC went out"
        by_sample = not (self._drive_flags & DriveFlags.FREE_TRIGGER)
        predict = cfg.late_policy == "predict" and by_sample
        kernel = self.kernel
        t0 = clockf() + 2 * h
        sup.entered_running(t0)
        self._usage_start = rt.process_usage()
        self.t0_ns = t0
        k = 0
        tick = 0
        while True:
            d = t0 + k * h
            wake = sleep_until(d, spin, warm)
            kk = k & 0xF
            send(SYNC, sync_count=k & 0xFF)
            t_a = clockf()
            # the sync window: poll without blocking until this SYNC's position is in, or
            # the window (phase) closes; then act on the newest position either way. The
            # command is latched by the drive and applied at the next SYNC, so computing
            # early changes nothing in the sampled-data timing and shortens the round trip
            t_phase = d + phase
            while True:
                drain(sink)
                t_io = clockf()
                fresh = self._pos_new and (self._pos_sample == kk if by_sample else self._pos_arrival_ns >= wake)
                if fresh or t_io >= t_phase:
                    break
                if block:
                    # yield the core until a frame comes (the drive, when it shares this
                    # core, runs now) or the window closes
                    f = recv((t_phase - t_io) * 1e-9)
                    if f is not None:
                        sink(f)
            t_b = t_io
            io = t_a - wake
            if self._pos_new:
                # the position watchdog counts any new position, fresh or late: the drive is alive
                sup.on_position(True, t_b)
                if sup.state == RUNNING:
                    self._have_pos = True
                self._pos_new = False
            elif self._pos_alive:
                sup.on_position(True, t_b)
            self._pos_alive = False
            st = sup.poll(t_b)
            age = -1
            meas = 0
            if st == RUNNING and self._have_pos:
                answers = self._pos_counter
                if self._late_new:
                    # y of the last step, which went on a prediction, came one tick late:
                    # the state becomes what that y would have made it (exact)
                    self._late_new = False
                    if kernel.correct_previous(self._y_late):
                        self.late_corrected += 1
                        meas = 4
                        answers = self._late_counter
                pred = False
                if fresh:
                    self.fresh += 1
                    self._last_stale = False
                    answers = self._pos_counter
                else:
                    self.stale += 1
                    self._last_stale = True
                    pred = predict
                    meas |= 1 if pred else 2
                    if pred:
                        self.predicted += 1
                self._pred_sample = kk if pred else -1
                if k_run == 0:
                    k_first = k
                # sample instant on the deadline grid: after skipped deadlines the set-point
                # and the logged time follow the wall clock, as the drive's plant does
                t_k = (k - k_first) * hf
                uk = control_step(t_k, pred)
                t_c = clockf()
                # answers the newest position this command reflects: this SYNC's, else the
                # late one just folded in (the drive's round trip is then honest), else the last
                send(VOLTAGE_CMD, answers_counter=answers, flags=enable, voltage_v=uk)
                t_d = clockf()
                io += t_d - t_c
                age = t_c - self._pos_arrival_ns
                fill_row(t_k, uk, u_prev)
                u_prev = uk
                if log_on:
                    cring.write(crow)
                k_run += 1
                self.steps = k_run
                if k - k_first + 1 >= n_run_max > 0:
                    sup.stop(t_d, "duration " + str(self.duration_s) + " s reached")
            elif st == SAFE:
                t_c = clockf()
                send(VOLTAGE_CMD, answers_counter=self._pos_counter, flags=off, voltage_v=0.0)
                io += clockf() - t_c
            elif st == ARMED:
                if t_b > arm_deadline:
                    sup.to(SAFE, t_b, "drive did not enter RUNNING within " + str(cfg.arm_timeout_s) + " s")
                elif tick % rerequest_every == rerequest_every - 1:
                    t_c = clockf()
                    self._send_request(DriveStateRequest.RUNNING)
                    io += clockf() - t_c
            if tick % hb_every == 0:
                t_c = clockf()
                self._send_heartbeat(last_exec)
                io += clockf() - t_c
            if self._stop_request and sup.state != STOPPED:
                sup.stop(clockf(), "signal " + self._stop_request)
                self.exit_reason = "signal " + self._stop_request
            end = clockf()
            exe = (t_a - wake) + (end - t_io)
            last_exec = exe
            # overrun policy: skip every deadline already passed, never drift
            k += 1
            nd = t0 + k * h
            skipped = 0
            if end >= nd:
                kn = (end - t0) // h + 1
                skipped = kn - k
                k = kn
                self.overruns += skipped
            self._last_overrun = skipped > 0
            tw[0] = wake
            tw[1] = d
            tw[2] = wake - d
            tw[3] = exe
            tw[4] = io
            tw[5] = skipped
            tw[6] = age
            tw[7] = meas
            if log_on:
                tring.write(trow)
            hist()
            tick += 1
            self.ticks = tick
            # after the tick: rare work (events are JSON) in the slack before the next deadline
            if self._pending_events:
                self._flush_events()
            if wake - d > 5 * h and self.stalls_logged < 100:
                self.stalls_logged += 1
                self.event("stall", "woke late", lateness_us=(wake - d) // 1000, k=k)
            if sup.state == STOPPED:
                break
        gc.enable()
        self.t_end_ns = clockf()
        self._usage_end = rt.process_usage()  # before the baseline's second half

    # ------------------------------------------------------------------ lockstep
    def _loop_lockstep(self) -> None:
        cfg = self.cfg
        sup, link = self.sup, self.link
        hf = self.gf.h
        clockf = time.monotonic_ns
        send = link.send_frame
        recv = link.recv
        tw = self.trec.words
        tring, cring = self.timing_ring, self.ctrl_ring
        trow, crow = self.trec.row, self.crec.row
        log_on = self._log_enabled
        enable = VoltageFlags.ENABLE
        n_run_max = int(round(self.duration_s * self.rate_hz)) if self.duration_s else -1
        arm_deadline = clockf() + int(cfg.arm_timeout_s * 1e9)
        k_run = 0
        u_prev = 0.0
        next_hb = 0
        next_req = clockf() + 100_000_000
        self.t0_ns = clockf()
        sup.entered_running(self.t0_ns)
        while sup.state != S.STOPPED:
            now = clockf()
            if self._stop_request:
                sup.stop(now, "signal " + self._stop_request)
                self.exit_reason = "signal " + self._stop_request
                break
            if now >= next_hb:
                self._send_heartbeat(tw[3])
                next_hb = now + 100_000_000
            st = sup.state
            if st == S.ARMED:
                if now > arm_deadline:
                    sup.to(S.SAFE, now, f"drive did not enter RUNNING within {cfg.arm_timeout_s} s")
                elif now >= next_req:
                    self._send_request(DriveStateRequest.RUNNING)
                    next_req = now + 100_000_000
            elif st == S.SAFE:
                send(VOLTAGE_CMD, answers_counter=self._pos_counter, flags=VoltageFlags(0), voltage_v=0.0)
            self._pos_new = False
            dfr = recv(0.02)
            wake = clockf()
            if dfr is not None:
                self._on_frame(dfr)
            if self._pos_new:
                sup.on_position(True, wake)
            sup.poll(wake)
            if self._pos_new:
                if sup.state == S.RUNNING:
                    t_k = k_run * hf
                    uk = self._control_step(t_k)
                    t_c = clockf()
                    send(VOLTAGE_CMD, answers_counter=self._pos_counter, flags=enable, voltage_v=uk)
                    end = clockf()
                    self._fill_controller_row(t_k, uk, u_prev)
                    u_prev = uk
                    arr = self._pos_arrival_ns
                    tw[0] = wake
                    tw[1] = arr
                    tw[2] = wake - arr
                    tw[3] = end - wake
                    tw[4] = end - t_c
                    tw[5] = 0
                    tw[6] = t_c - arr
                    tw[7] = 0
                    if log_on:
                        cring.write(crow)
                        tring.write(trow)
                    self._hist_append()
                    self.fresh += 1
                    k_run += 1
                    self.steps = k_run
                    self.ticks = k_run
                    if k_run == n_run_max:
                        sup.stop(end, f"duration {self.duration_s} s reached ({k_run} steps)")
            if self._pending_events:
                self._flush_events()
        gc.enable()
        self.t_end_ns = clockf()
        self._usage_end = rt.process_usage()  # before the baseline's second half

    # ------------------------------------------------------------------ shutdown
    def _emergency_stop(self) -> None:
        try:
            if self.link is not None:
                self.link.send_frame(VOLTAGE_CMD, answers_counter=self._pos_counter, flags=VoltageFlags(0), voltage_v=0.0)
                self._send_request(DriveStateRequest.STOPPED)
        except Exception:
            pass

    def _shutdown(self) -> int:
        sup = self.sup
        if (self.cfg.mode == "realtime" and self.link is not None and self.steps and not self._stop_request
                and not any(h["to"] == "SAFE" for h in sup.history)):
            # the second half of the same-run baseline: the drive idle again, as before RUNNING
            self.link.send_frame(VOLTAGE_CMD, answers_counter=self._pos_counter, flags=VoltageFlags(0), voltage_v=0.0)
            self._send_request(DriveStateRequest.IDLE)
            self._measure_baseline("after")
        rt.drop_rt()
        gc.enable()
        if sup.state != S.STOPPED:
            sup.stop(time.monotonic_ns(), self.exit_reason or "loop ended")
        safe_seen = any(h["to"] == "SAFE" for h in sup.history)
        if not self.exit_reason:
            if safe_seen:
                self.exit_reason = "SAFE: " + sup.safe_reason
            elif self.steps and self.duration_s:
                self.exit_reason = "duration reached"
            else:
                self.exit_reason = sup.history[-1]["reason"] if sup.history else "stopped"
        link = self.link
        if link is not None:
            link.send_frame(VOLTAGE_CMD, answers_counter=self._pos_counter, flags=VoltageFlags(0), voltage_v=0.0)
            self._send_request(DriveStateRequest.STOPPED)
            self._send_heartbeat()
            time.sleep(0.02)
            self._send_request(DriveStateRequest.STOPPED)
            link.drain(self._on_frame)
        self._flush_events()
        self.event("note", "controller stopped", exit_reason=self.exit_reason, overruns=self.overruns,
                   stale=self.stale, steps=self.steps)
        log_stats = {}
        if self.logger is not None:
            self.logger.stop()
            log_stats = {r.spec.topic: r.stats() for r in self.rings}
        summary = self.summary(log_stats)
        self.summary_doc = summary
        if self.cfg.summary:
            with open(self.cfg.summary, "w") as f:
                json.dump(summary, f, indent=2, default=str)
        if self.exit_reason.startswith("signal") or self.exit_reason == "duration reached":
            return EXIT_OK
        return EXIT_FAULT if (safe_seen or not self.steps) else EXIT_OK

    def summary(self, log_stats: dict | None = None) -> dict:
        rows = self.timing_rows()
        host = _host_figures(getattr(self, "_cpu_start", None), _cpu_times())
        out = timing_summary(rows, self.baseline_ns)
        if self.baseline_parts:
            out["spin_baseline_parts_us"] = {k: clock.percentiles_us(v) for k, v in self.baseline_parts.items()}
        out.update({
            "rate_hz": self.rate_hz, "mode": self.cfg.mode, "bus": self.bus_spec,
            "phase_us": self.phase_ns / 1e3, "spin_us": self.spin_ns / 1e3,
            "gains": {"path": self.gf.path, "sha256": self.gf.sha256, "method": self.gf.method},
            "switching": self.cfg.switching, "duration_s": self.duration_s,
            "steps": self.steps, "fresh_measurements": self.fresh, "stale_measurements": self.stale,
            "late_policy": self.cfg.late_policy if self.cfg.mode == "realtime" else "",
            "predicted_steps": self.predicted, "late_corrected": self.late_corrected,
            "rt_granted": self.rt_info.get("granted", {}), "rt": self.rt_info,
            "link": self.link.stats.as_dict() if self.link is not None else {},
            "drive_last_rtt_us": self._drive_rtt_us,
            "exit_reason": self.exit_reason, "host": host,
            "process_while_running": rt.usage_between(getattr(self, "_usage_start", None),
                                                      getattr(self, "_usage_end", None) or rt.process_usage(),
                                                      len(rows)),
            "state_history": self.sup.history,
            "log": {"path": self.cfg.log, "rings": log_stats or {},
                    "dropped": sum(v.get("dropped", 0) for v in (log_stats or {}).values()),
                    "lost": sum(v.get("written", 0) - v.get("read", 0) + v.get("dropped", 0)
                                for v in (log_stats or {}).values())},
        })
        return out

    def _close(self) -> None:
        try:
            if self.link is not None:
                self.link.close()
        finally:
            if self.logger is not None and self.logger.is_alive():
                self.logger.stop()
            for r in self.rings:
                try:
                    r.unlink()
                except Exception:
                    pass


def _cpu_times() -> list[int] | None:
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def _host_figures(a, b) -> dict:
    """Share of CPU time the hypervisor stole and the load average over the session: the
    context that makes a run's timing tails comparable (or not) with another's."""
    out: dict = {"cpus": os.cpu_count()}
    try:
        out["loadavg_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    if a and b and len(a) > 7 and len(b) > 7:
        d = [y - x for x, y in zip(a, b)]
        tot = sum(d[:8]) or 1
        out["steal_pct"] = round(100.0 * d[7] / tot, 2)
        out["busy_pct"] = round(100.0 * (tot - d[3] - d[4] - d[7]) / tot, 2)
    return out


def timing_summary(rows: np.ndarray, baseline_ns: np.ndarray | None = None) -> dict:
    """Timing figures from /timing rows (structured array with TIMING_FIELDS, as `read_mcap`
    returns them): ticks, overruns, lateness/exec/io/measurement-age percentiles (us), and
    the ratio of the loop's lateness to a bare spin loop's (`baseline_ns`) if given."""
    n = int(len(rows))
    out: dict = {"ticks": n}
    if n == 0:
        out.update({"overruns": 0, "overrun_ticks": 0, "lateness_us": clock.percentiles_us([]),
                    "exec_us": clock.percentiles_us([]), "io_us": clock.percentiles_us([])})
        return out
    ov = rows["overrun"]
    out["overruns"] = int(ov.sum())
    out["overrun_ticks"] = int((ov > 0).sum())
    out["overrun_pct"] = round(100.0 * out["overruns"] / (n + out["overruns"]), 4)
    out["lateness_us"] = clock.percentiles_us(rows["lateness_ns"])
    out["exec_us"] = clock.percentiles_us(rows["exec_ns"])
    out["io_us"] = clock.percentiles_us(rows["io_ns"])
    age = rows["meas_age_ns"]
    out["meas_age_us"] = clock.percentiles_us(age[age >= 0])
    if baseline_ns is not None and len(baseline_ns):
        b = clock.percentiles_us(baseline_ns)
        # share of bare-spin ticks woken later than half a period: host stalls in this run
        h_ns = int(np.median(np.diff(rows["deadline_ns"]))) if n > 1 else 0
        b["stalled_pct"] = round(100.0 * float(np.mean(baseline_ns > h_ns // 2)), 3) if h_ns > 0 else 0.0
        out["spin_baseline_us"] = b
        lat = out["lateness_us"]
        out["lateness_ratio_to_spin"] = {k: (round(lat[k] / b[k], 3) if b[k] > 0 else None) for k in ("p50", "p99", "p999")}
    return out
