"""The drive node of the HIL session: the true plant behind a motor drive on a CAN bus.

Contract: docs/hil.md (timing semantics, frames, supervisor, logs). In short:

* Supervisor BOOT -> IDLE (heartbeat 10 Hz) -> RUNNING (on `drive_state_request` RUNNING)
  -> SAFE (watchdog: no `voltage_cmd` for `watchdog_ms`; 0 V, flag WATCHDOG_EXPIRED, until
  RUNNING is requested again) / STOPPED (on request STOPPED: finish the log, exit 0).
  IDLE -> RUNNING starts a new run (t = 0, x = x0, u = 0); SAFE -> RUNNING resumes the plant
  where it is (a real rig does not teleport).
* Sampled-data timing, the same as `tools.offline.simulate_sampled`: y_k sampled at t_k =
  quantize(C x(t_k) + xi_y(t_k)); the command computed from y_k acts on [t_(k+1), t_(k+2)).
* Lockstep: only a `voltage_cmd` answering the last `position` advances the plant:
  integrate [t_k, t_(k+1)) with the held u, log the truth row of t_k, apply the new command
  (limit), k += 1, sample, send `position`, then `drive_status`.
* Real time, SYNC-triggered: on `sync` advance the plant from its last event to the SYNC's
  receive time with the held u, apply the command latched since the previous SYNC, sample,
  send `position` (then `drive_status`); on `voltage_cmd` latch it, measure the round trip,
  feed the watchdog. `trigger="free"`: the drive samples on its own timer at t0 + k h (its
  plant then advances by exactly h per sample, its labels are t_k = k h).
  Between events the node blocks in `Link.recv(timeout)` (never spins). To keep the
  SYNC -> position latency short, the next period is integrated right after a sample
  (x(t_k + h) with the u now held, which is known then) and the SYNC only corrects it by
  the residual (t_sync - t_k - h), one RK4 step of that length, forwards or backwards.

Logs (MCAP via shared-memory rings and a logger process, `firmware_py.mcaplog`):
`/plant/truth` (PLANT_FIELDS at each sample instant: x, xi_x, xi_y at t_k and the u applied
on [t_k, t_(k+1))), `/drive/link` (LINK_FIELDS, one row per cycle) and `/events`.
Counters for the summary: frames tx/rx by name and dlc (bus load at `bitrate` via
`protocol.frame_bits`), link stats, round trips, watchdog trips, saturations.

The drive imports only the declared-message border of firmware_py (protocol, link,
logring, mcaplog, echo_filter, and rt's process-usage helpers), never the controller.
"""
from __future__ import annotations

import array
import gc
import json
import math
import os
import platform
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from firmware_py.echo_filter import install_echo_filter
from firmware_py.link import Link, open_link, parse_bus_spec
from firmware_py.logring import EventRing, Field, PLANT_FIELDS, Ring
from firmware_py.protocol import (DEFAULT_DRIVE_NODE_ID, FRAMES, DriveFlags, DriveState, bus_load_pct,
                                  DriveStateRequest, VoltageFlags, frame_bits, frame_time_s,
                                  quantize_position_m, quantize_positions)
from firmware_py.protocol import SYNC as SYNC_FRAME
from firmware_py.rt import fifo, process_usage, usage_between
from plant_sim.disturbances import DisturbanceConfig, XiX, xi_y, xi_y_at
from plant_sim.integrator import BatchRK4
from plant_sim.model import PAPER_MODEL, LinearModel

X0_DEFAULT = (0.4, 0.05, 0.2, -0.07, 0.0)
"""Section 5.6 initial state (m, m/s, m, m/s, A), as tools.offline.X0_PAPER"""

HEARTBEAT_PERIOD_NS = 100_000_000  # 10 Hz
MAX_BLOCK_S = 0.1  # longest single wait: bounds the reaction to SIGTERM
_XI_BLOCK = 1024  # lockstep: xi_y evaluated for this many samples at once
MAX_EVENTS_PER_S = 50  # bad-frame events beyond this are counted, not logged

LINK_FIELDS = (
    Field("t_ns", "i8", unit="ns"),            # monotonic time of the cycle (command rx / SYNC rx / tick)
    Field("k", "i8"),                          # sample index
    Field("rtt_ns", "i8", unit="ns"),          # position sent -> answering command received; -1 unknown
    Field("applied_v", unit="V"),              # voltage applied from t_k on
    Field("cmd_v", unit="V"),                  # the command before the limit (0 if not enabled)
    Field("saturated", "i8"),
    Field("latched_age_ns", "i8", unit="ns"),  # time from the applied command's reception to t_ns
    Field("fresh", "i8"),                      # 1 if a new command took effect at this cycle
    Field("state", "i8"),                      # DriveState
    Field("flags", "i8"),                      # DriveFlags
    Field("turnaround_ns", "i8", unit="ns"),   # cycle event rx -> position sent
    Field("bad_frames", "i8"),
    Field("lost_frames", "i8"),
)


DRIVE_FIFO_PRIORITY = 5
"""below the controller's (firmware_py.rt.FIFO_PRIORITY = 10)"""


@dataclass
class DriveConfig:
    """Run-time parameters of the drive node (units in the names).

    :param mode: "lockstep" or "realtime"
    :param trigger: "sync" (sample on SYNC) or "free" (own timer); realtime only
    :param watchdog_ms: no voltage_cmd for this long while RUNNING -> SAFE; 0 disables
    :param max_seconds: wall-clock limit of the whole run (None: none)
    """

    bus: str
    mode: str = "realtime"
    rate_hz: float = 1000.0
    trigger: str = "sync"
    substeps: int = 10
    x0: tuple = X0_DEFAULT
    u_limit_v: float = 24.0
    bitrate: int = 1_000_000
    watchdog_ms: float = 50.0
    xi_x: bool = True
    xi_y: bool = True
    log_path: str | None = None
    summary_path: str | None = None
    max_seconds: float | None = None
    node_id: int = DEFAULT_DRIVE_NODE_ID
    cpus: tuple | None = None  # CPU affinity of the drive (and its logger), None: the OS's choice
    logger_cpus: tuple | None = None  # the logger's own affinity, None: as the drive's
    rt: str = "auto"  # "auto": SCHED_FIFO (below the controller's priority) in real time; "off"
    integrator: str = "auto"  # "numpy" (BatchRK4), "compiled" (CompiledRK4), "auto": numpy in
    # lockstep (bit-equal to the offline study), compiled in real time (~50x cheaper a period)

    def validate(self) -> None:
        """:raises ValueError: naming the offending parameter and what would be valid."""
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode {self.mode!r}: must be lockstep or realtime")
        if self.rt not in ("auto", "off"):
            raise ValueError(f"rt {self.rt!r}: must be auto or off")
        if self.integrator not in ("auto", "numpy", "compiled"):
            raise ValueError(f"integrator {self.integrator!r}: must be auto, numpy or compiled")
        if self.trigger not in ("sync", "free"):
            raise ValueError(f"trigger {self.trigger!r}: must be sync or free")
        if self.trigger == "free" and self.mode != "realtime":
            raise ValueError("trigger free: only with mode realtime (lockstep is command-driven)")
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 20000):
            raise ValueError(f"rate {self.rate_hz}: must be in (0, 20000] Hz")
        if not 1 <= self.substeps <= 1000:
            raise ValueError(f"substeps {self.substeps}: must be 1..1000")
        if len(self.x0) != 5 or not all(math.isfinite(v) for v in self.x0):
            raise ValueError(f"x0 {self.x0}: must be 5 finite numbers (m, m/s, m, m/s, A)")
        if not (math.isfinite(self.u_limit_v) and 0 < self.u_limit_v <= 32.767):
            raise ValueError(f"u-limit {self.u_limit_v}: must be in (0, 32.767] V (the voltage frame's range)")
        if not 10_000 <= self.bitrate <= 1_000_000:
            raise ValueError(f"bitrate {self.bitrate}: classic CAN runs 10000..1000000 bit/s")
        if not (math.isfinite(self.watchdog_ms) and self.watchdog_ms >= 0):
            raise ValueError(f"watchdog-ms {self.watchdog_ms}: must be >= 0 (0 disables)")
        if self.max_seconds is not None and not (math.isfinite(self.max_seconds) and self.max_seconds > 0):
            raise ValueError(f"max-seconds {self.max_seconds}: must be > 0")
        parse_bus_spec(self.bus)

    @property
    def h_s(self) -> float:
        return 1.0 / self.rate_hz

    def disturbances(self) -> DisturbanceConfig:
        return DisturbanceConfig(xi_x_enabled=self.xi_x, xi_y_enabled=self.xi_y)

    def integrator_used(self) -> str:
        """The RK4 implementation this run uses ("auto" resolved)."""
        if self.integrator != "auto":
            return self.integrator
        return "numpy" if self.mode == "lockstep" else "compiled"


# --------------------------------------------------------------------------- the plant


class DrivePlant:
    """The true plant as the drive sees it: state, held voltage, sampling and stepping.

    Pure computation, no I/O, so the lockstep semantics can be tested in-process.
    `row` is the truth row of the last sample (PLANT_FIELDS order: t_s, x[5], xi_x[5],
    xi_y[2], u) with u = the voltage applied from that instant on.
    """

    def __init__(self, h_s: float, substeps: int = 10, x0=X0_DEFAULT, u_limit_v: float = 24.0,
                 disturbances: DisturbanceConfig | None = None, model: LinearModel = PAPER_MODEL,
                 integrator: str = "numpy"):
        self.h_s = float(h_s)
        self.cfg = disturbances if disturbances is not None else DisturbanceConfig()
        if integrator == "compiled":
            from plant_sim.compiled_rk4 import CompiledRK4  # numba: imported only where used
            self.rk = CompiledRK4(model, self.cfg, h_s=self.h_s, substeps=substeps)
        elif integrator == "numpy":
            self.rk = BatchRK4(model, self.cfg, h_s=self.h_s, substeps=substeps, batch=1)
        else:
            raise ValueError(f"integrator {integrator!r}: must be numpy or compiled")
        self.integrator = integrator
        self.C_T = np.ascontiguousarray(np.asarray(model.C).T)
        self.x0 = np.asarray(x0, float).reshape(1, 5).copy()
        self.u_limit_v = float(u_limit_v)
        self._xi_x = XiX(model.parameters, self.cfg)
        self.x = self.x0.copy()
        self.u = np.zeros(1)
        self.y_raw = np.zeros((1, 2))
        self.y = np.zeros((1, 2))
        self.row = np.zeros(14)
        self._xi_row = self.row[6:11]  # a view: XiX.into writes the truth row's xi_x in place
        self._x_pred = np.zeros((1, 5))
        self._pred_s: float | None = None
        C = np.asarray(model.C)
        sel = np.zeros((2, 5))
        sel[0, 0] = sel[1, 2] = 1.0
        self._c_select = bool(np.array_equal(C, sel))
        self.lockstep_grid = True  # t_k = k h exactly (lockstep, free trigger); False: SYNC times
        self._xi_k0 = -_XI_BLOCK
        self._xi_block = None
        self._row_done = False
        self.reset()

    def reset(self) -> None:
        """t = 0, k = 0, x = x0, u = 0."""
        self.x[:] = self.x0
        self.u[0] = 0.0
        self.t_s = 0.0
        self.k = 0
        self._pred_s = None

    def limit(self, voltage_v: float, enable: bool = True) -> tuple[float, bool]:
        """The drive's output stage: 0 V unless enabled, else saturated to +-u_limit_v.
        Returns (applied V, saturated)."""
        if not enable:
            return 0.0, False
        lim = self.u_limit_v
        if voltage_v > lim:
            return lim, True
        if voltage_v < -lim:
            return -lim, True
        return float(voltage_v), False

    def sample(self) -> tuple[float, float]:
        """y at the current t as the position frame carries it (m); starts the truth row
        (`finish_row` adds x and xi_x, off the latency path).

        y = quantize(C x + xi_y(t)) with the operations of simulate_sampled: C selects
        x1 and x3 (the dot product is exact), the scalar codec quantization equals the
        array one bit for bit, and in lockstep xi_y comes from the same array expression
        xi_y(np.arange(...) * h) as the offline run, evaluated in blocks."""
        x = self.x[0]
        if self.lockstep_grid:
            j = self.k - self._xi_k0
            if not 0 <= j < _XI_BLOCK:
                self._xi_k0 = self.k
                self._xi_block = xi_y(np.arange(self.k, self.k + _XI_BLOCK) * self.h_s, self.cfg)
                j = 0
            e1, e2 = self._xi_block[j]
            e1, e2 = float(e1), float(e2)
        else:
            e1, e2 = xi_y_at(self.t_s, self.cfg)
        y1 = quantize_position_m(float(x[0]) + e1) if self._c_select else None
        y2 = quantize_position_m(float(x[2]) + e2) if self._c_select else None
        if not self._c_select:  # a general C: the array path
            np.dot(self.x, self.C_T, out=self.y_raw)
            self.y_raw[0, 0] += e1
            self.y_raw[0, 1] += e2
            quantize_positions(self.y_raw, out=self.y)
            y1, y2 = float(self.y[0, 0]), float(self.y[0, 1])
        r = self.row
        r[0] = self.t_s
        r[11] = e1
        r[12] = e2
        r[13] = self.u[0]
        self._row_done = False
        return y1, y2

    def finish_row(self) -> np.ndarray:
        """The truth row of the last sample (x and xi_x added here, after the position
        frame is out; x has not moved since `sample`)."""
        if not self._row_done:
            r = self.row
            r[1:6] = self.x[0]
            self._xi_x.into(self.x[0], self._xi_row)
            self._row_done = True
        return self.row

    def set_voltage(self, applied_v: float) -> None:
        """Change the held voltage from now on (invalidates a prediction)."""
        self.u[0] = applied_v
        self.row[13] = applied_v
        self._pred_s = None

    # ---- lockstep
    def lockstep_step(self, voltage_v: float, enable: bool = True) -> tuple[np.ndarray, float, bool]:
        """One lockstep cycle on a command answering the last sample: integrate
        [t_k, t_(k+1)) with the held u, then apply the new command. Returns (the truth row
        of t_k (a copy), applied V, saturated); the caller then calls `sample()` for y_(k+1)."""
        done = self.finish_row().copy()
        self.rk.advance(self.x, self.u)
        self.k += 1
        self.t_s = self.k * self.h_s  # as simulate_sampled's np.arange(N) * h
        applied, sat = self.limit(voltage_v, enable)
        self.set_voltage(applied)
        return done, applied, sat

    # ---- real time
    def predict(self, duration_s: float) -> None:
        """Integrate ahead by `duration_s` with the held u (off the latency path)."""
        self._x_pred[:] = self.x
        self.rk.advance_by(self._x_pred, self.u, duration_s)
        self._pred_s = duration_s

    def advance(self, duration_s: float, t_new_s: float) -> None:
        """Advance by `duration_s` from the last sample/event with the held u, using the
        prediction if there is one, and label the new instant `t_new_s`."""
        if self._pred_s is not None:
            self.x[:] = self._x_pred
            rest = duration_s - self._pred_s
            if rest != 0.0:
                self.rk.advance_by(self.x, self.u, rest)
            self._pred_s = None
        else:
            self.rk.advance_by(self.x, self.u, duration_s)
        self.t_s = t_new_s


# --------------------------------------------------------------------------- the node


def _pct(values: array.array) -> dict[str, float | int]:
    if not len(values):
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.frombuffer(values, dtype=np.int64) / 1e3
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


class DriveNode:
    """The drive process: `DriveNode(DriveConfig(bus=...)).run()` returns the exit code.

    `request_stop(reason)` (signal handlers, tests) makes `run` finish the log and the
    summary and return 0 within MAX_BLOCK_S. `link` may be given (tests); else it is
    opened from `config.bus`.

    :raises ValueError: from the constructor for a bad config (naming the parameter).
    """

    def __init__(self, config: DriveConfig, link: Link | None = None):
        config.validate()
        self.cfg = config
        self.link = link
        self.state = DriveState.BOOT
        self.exit_reason = ""
        self._stop_reason: str | None = None
        self.h_s = config.h_s
        self.h_ns = int(round(1e9 / config.rate_hz))
        self.lockstep = config.mode == "lockstep"
        self.plant = DrivePlant(self.h_s, config.substeps, config.x0, config.u_limit_v, config.disturbances(),
                                integrator=config.integrator_used())
        self.plant.lockstep_grid = self.lockstep or config.trigger == "free"
        self.wd_ns = int(round(config.watchdog_ms * 1e6))
        # flags and counters
        self.flags = DriveFlags.LOCKSTEP if self.lockstep else DriveFlags(0)
        self._sync_sampled = not self.lockstep and config.trigger == "sync"
        if not self.lockstep and config.trigger == "free":
            self.flags |= DriveFlags.FREE_TRIGGER
        self._sample_count = 0  # Position.sample_count of the next sample (SYNC trigger: the SYNC's)
        self.saturated = False
        self.cycles = 0
        self.saturations = 0
        self.watchdog_trips = 0
        self.stale_commands = 0      # lockstep: command not answering the last position
        self.missed_commands = 0     # real time: sample with no new command since the last
        self.missed_deadlines = 0    # free trigger: timer deadlines skipped
        self.ignored_commands = 0    # commands outside RUNNING
        self.events_suppressed = 0
        self.faults = 0
        self.sync_skipped = 0        # real time: queued SYNCs superseded by a newer one
        self.frames_tx: dict[str, int] = {name: 0 for name in FRAMES}
        self.frames_rx: dict[str, int] = {name: 0 for name in FRAMES}
        self.dlc_tx = [0] * 9
        self.dlc_rx = [0] * 9
        self._run_frames_by_dlc = [0] * 9
        self.rtt_ns = array.array("q")
        self.turnaround_ns = array.array("q")
        self.handler_ns = array.array("q")
        # position bookkeeping for the round trip: per alive counter, when sent and which k
        self._pos_counter = -1
        self._pos_sent_ns = [0] * 16
        self._pos_k = [-1] * 16
        self._status_counter = -1
        # commands
        self._last_cmd_ns = 0
        self._latched: tuple | None = None     # (voltage_v, enable, counter, rx_ns, rtt_ns)
        self._applied_cmd_v = 0.0
        self._applied_rx_ns = 0
        self._applied_counter = 0
        self._applied_rtt_ns = -1
        self._applied_fresh = 0
        # time
        self._t_boot_ns = time.monotonic_ns()
        self._t_run_start_ns = 0
        self._usage_start: dict | None = None  # process_usage() on first entering RUNNING
        self._usage_cycles0 = 0
        self._running_wall_ns = 0
        self._t0_ns = 0                # real time: sample clock origin
        self._last_sample_us = 0       # real time SYNC: plant time of the last event, us
        self._status_every = max(1, int(round(config.rate_hz / 10.0)))
        self._started = False          # real time: first sample taken
        self._next_tick_ns = 0         # free trigger
        self._next_hb_ns = 0
        self._bad_seen = 0
        self._ev_window = (0, 0)
        # logging
        self._rings: list[Ring] = []
        self._truth = self._linkr = self._events = None
        self._logger = None
        self._link_row = None
        self.log_stats: dict = {}

    # ---------------------------------------------------------------- public
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask `run` to finish (safe from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def run(self) -> int:
        """BOOT, serve the bus until STOPPED / request_stop / max_seconds, then finish the
        log and the summary. Returns 0 (also after a signal).

        :raises can.CanError, ValueError: if the bus cannot be opened (before any log exists).
        """
        try:
            self._boot()
            self._loop()
        except BaseException as e:
            self.exit_reason = f"error: {type(e).__name__}: {e}"
            self._finish()
            raise
        self._finish()
        return 0

    # ---------------------------------------------------------------- boot / finish
    def _boot(self) -> None:
        cfg = self.cfg
        if cfg.cpus:
            os.sched_setaffinity(0, cfg.cpus)
        self.rt_granted = self._apply_rt()
        if self.link is None:
            self.link = open_link(cfg.bus, cfg.node_id)
        # the kernel drops the drive's own echoes (a position, sometimes twice, each cycle):
        # one python-can recv less per cycle
        self.echo_filter = install_echo_filter(self.link)
        if cfg.log_path:
            # 40 s of cycles at the rate (at least 2^16): the logger's backlog at 5 kHz
            cap = 1 << max(16, math.ceil(math.log2(cfg.rate_hz * 40.0)))
            self._truth = Ring.create("/plant/truth", PLANT_FIELDS, cap)
            self._linkr = Ring.create("/drive/link", LINK_FIELDS, cap, time_field="t_ns")
            self._events = EventRing.create("/events", capacity=4096)
            self._rings = [self._truth, self._linkr, self._events]
            self._link_row = self._linkr.record()
            from firmware_py.mcaplog import LoggerProcess
            self._logger = LoggerProcess(cfg.log_path, self._rings, self._metadata()).start()
            if cfg.logger_cpus and self._logger.pid:
                # e.g. when the drive shares the controller's core: the log encoder must not
                # compete there (under SCHED_OTHER it would take CFS slices from a spinning loop)
                try:
                    os.sched_setaffinity(self._logger.pid, cfg.logger_cpus)
                except OSError as e:
                    self._event("note", f"logger affinity not set: {e}")
        self._event("boot", "drive node up", pid=os.getpid(), mode=cfg.mode, trigger=cfg.trigger,
                    echo_filter=self.echo_filter)
        gc.collect()
        gc.freeze()  # the objects made so far are never scanned again: short gen2 passes
        self._set_state(DriveState.IDLE, "boot complete")

    def _apply_rt(self) -> dict:
        """SCHED_FIFO for the real-time drive: it blocks in recv between events and never
        spins, so RT priority cannot starve the machine or hit RT throttling; it keeps the
        SYNC -> position path ahead of the loggers on its core. Priority below the
        controller's; reset on fork, so the logger child runs SCHED_OTHER."""
        if self.cfg.mode != "realtime" or self.cfg.rt == "off":
            return {"sched_fifo": f"not requested (mode {self.cfg.mode}, rt {self.cfg.rt})"}
        try:
            fifo(DRIVE_FIFO_PRIORITY)
            return {"sched_fifo": DRIVE_FIFO_PRIORITY}
        except (AttributeError, OSError) as e:
            return {"sched_fifo": f"refused: {e}"}

    def _metadata(self) -> dict:
        cfg = self.cfg
        import can
        return {"node": "drive", "bus": cfg.bus, "rate_hz": cfg.rate_hz, "mode": cfg.mode,
                "trigger": cfg.trigger if not self.lockstep else "command", "bitrate": cfg.bitrate,
                "x0": list(cfg.x0), "disturbances": cfg.disturbances().as_dict(),
                "u_limit_v": cfg.u_limit_v, "substeps": cfg.substeps,
                "integrator": self.plant.integrator, "watchdog_ms": cfg.watchdog_ms,
                "node_id": cfg.node_id, "pid": os.getpid(), "cpus": sorted(os.sched_getaffinity(0)),
                "versions": {"python": platform.python_version(), "numpy": np.__version__,
                             "python-can": can.__version__}}

    def _finish(self) -> None:
        if self.state != DriveState.BOOT and self.link is not None:
            if self.lockstep and self.state in (DriveState.RUNNING, DriveState.SAFE):
                self._write_truth(self.plant.finish_row())  # x(t_K) with the u applied from t_K
            if self.state != DriveState.STOPPED:
                self._set_state(DriveState.STOPPED, self._stop_reason or self.exit_reason or "finish")
        if not self.exit_reason:
            self.exit_reason = self._stop_reason or "stopped"
        self._event("exit", self.exit_reason, cycles=self.cycles)
        if self._logger is not None:
            try:
                self._logger.stop()
            except Exception:
                pass
            self._logger = None
        if self._rings:
            self.log_stats = {r.spec.topic: r.stats() for r in self._rings}
            for r in self._rings:
                r.unlink()
            self._rings = []
            self._truth = self._linkr = self._events = None
        if self.link is not None:
            stats = self.link.stats
            self.link.close()
            self.link_stats = stats
        if self.cfg.summary_path:
            tmp = self.cfg.summary_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(self.summary(), f, indent=2)
            os.replace(tmp, self.cfg.summary_path)

    # ---------------------------------------------------------------- main loop
    def _loop(self) -> None:
        link = self.link
        clock = time.monotonic_ns
        cfg = self.cfg
        end_ns = self._t_boot_ns + int(cfg.max_seconds * 1e9) if cfg.max_seconds else None
        realtime_free = not self.lockstep and cfg.trigger == "free"
        dispatch = {"drive_state_request": self._on_request, "voltage_cmd": self._on_command,
                    "sync": self._on_sync}
        while self._stop_reason is None and self.state != DriveState.STOPPED:
            now = clock()
            if now >= self._next_hb_ns:
                self._send_heartbeat()
                self._next_hb_ns += HEARTBEAT_PERIOD_NS
                if self._next_hb_ns <= now:
                    self._next_hb_ns = now + HEARTBEAT_PERIOD_NS
            wake = self._next_hb_ns
            if self.state == DriveState.RUNNING and self.wd_ns:
                wd_at = self._last_cmd_ns + self.wd_ns
                if now >= wd_at:
                    self._watchdog_trip(now)
                else:
                    wake = min(wake, wd_at)
            if realtime_free and self.state in (DriveState.RUNNING, DriveState.SAFE):
                if now >= self._next_tick_ns:
                    try:
                        self._on_tick(now)
                    except Exception as e:
                        self._next_tick_ns = now + self.h_ns
                        self._fault(f"tick: {type(e).__name__}: {e}")
                    now = clock()
                wake = min(wake, self._next_tick_ns)
            if end_ns is not None:
                if now >= end_ns:
                    self.request_stop("max_seconds")
                    break
                wake = min(wake, end_ns)
            timeout = min(MAX_BLOCK_S, max(0.0, (wake - clock()) * 1e-9))
            d = link.recv(timeout)
            if d is None:
                if link.bad_kept != self._bad_seen:
                    self._log_bad_frames()
                continue
            # Whatever queued up meanwhile (the drive was descheduled): handled in order, but
            # of several SYNCs only the newest is acted on, so a drive that fell behind
            # catches up at once instead of answering stale SYNCs (counted in sync_skipped).
            batch = link.drain()
            if link.bad_kept != self._bad_seen:
                self._log_bad_frames()
            if batch:
                batch.insert(0, d)
                last_sync = max((i for i, f in enumerate(batch) if f.frame is SYNC_FRAME), default=-1)
            else:
                batch = (d,)
                last_sync = 0
            for i, f in enumerate(batch):
                name = f.frame.name
                self.frames_rx[name] += 1
                dlc = f.frame.dlc
                self.dlc_rx[dlc] += 1
                if self.state in (DriveState.RUNNING, DriveState.SAFE):
                    self._run_frames_by_dlc[dlc] += 1
                if f.frame is SYNC_FRAME and i != last_sync:
                    self.sync_skipped += 1
                    continue
                handler = dispatch.get(name)
                if handler is not None:
                    try:
                        handler(f)
                    except Exception as e:  # a frame must never crash the drive: fault -> SAFE
                        self._fault(f"{name}: {type(e).__name__}: {e}")
                if self.state == DriveState.STOPPED:
                    break
        if self._stop_reason is not None and not self.exit_reason:
            self.exit_reason = self._stop_reason

    # ---------------------------------------------------------------- supervisor
    def _set_state(self, new: DriveState, reason: str) -> None:
        old = self.state
        if new == old:
            return
        now = time.monotonic_ns()
        running = (DriveState.RUNNING, DriveState.SAFE)
        if new in running and old not in running:
            self._t_run_start_ns = now
            if self._usage_start is None:
                self._usage_start = process_usage()
                self._usage_cycles0 = self.cycles
        elif old in running and new not in running and self._t_run_start_ns:
            self._running_wall_ns += now - self._t_run_start_ns
        self.state = new
        self._event("state", reason, **{"from": old.name, "to": new.name})
        self._send_heartbeat()  # at once, so the controller sees the change without waiting
        self._next_hb_ns = now + HEARTBEAT_PERIOD_NS

    def _on_request(self, d) -> None:
        req = d["requested_state"]
        st = self.state
        if req == DriveStateRequest.STOPPED:
            if self.lockstep and st in (DriveState.RUNNING, DriveState.SAFE):
                self._write_truth(self.plant.finish_row())  # x(t_K) with the u applied from t_K, as offline
            self._output_off()
            self._set_state(DriveState.STOPPED, "stop requested")
            self.exit_reason = "stop requested"
        elif req == DriveStateRequest.IDLE:
            if st in (DriveState.RUNNING, DriveState.SAFE):
                if self.lockstep:
                    self._write_truth(self.plant.finish_row())
                self._output_off()
                self._set_state(DriveState.IDLE, "idle requested")
        elif req == DriveStateRequest.RUNNING:
            if st == DriveState.RUNNING:
                return
            resume = st == DriveState.SAFE
            self.flags &= ~DriveFlags.WATCHDOG_EXPIRED
            self._latched = None
            self._last_cmd_ns = time.monotonic_ns()
            if not resume:
                self.plant.reset()
                self._applied_cmd_v, self._applied_rtt_ns, self._applied_fresh = 0.0, -1, 0
                self._applied_rx_ns = self._last_cmd_ns
                self._started = False
            self._set_state(DriveState.RUNNING, "resume requested" if resume else "running requested")
            if self.lockstep:
                self._sample_and_send(time.monotonic_ns(), fresh_status=False)
            elif self.cfg.trigger == "free" and not resume:
                self._next_tick_ns = time.monotonic_ns()

    def _output_off(self) -> None:
        """0 V from now on (real time: the plant is advanced to now first)."""
        if not self.lockstep and self.cfg.trigger == "free":
            pass  # a free-running drive actuates on its ticks: 0 V from the next one (state != RUNNING)
        else:
            if not self.lockstep and self._started and self.state in (DriveState.RUNNING, DriveState.SAFE):
                self._advance_realtime_to(time.monotonic_ns())
            self.plant.set_voltage(0.0)
        self.flags &= ~(DriveFlags.ENABLED | DriveFlags.VOLTAGE_SATURATED)
        self.saturated = False
        self._latched = None

    def _watchdog_trip(self, now: int) -> None:
        self.watchdog_trips += 1
        self._output_off()
        self.flags |= DriveFlags.WATCHDOG_EXPIRED
        self._event("watchdog", f"no voltage_cmd for {self.cfg.watchdog_ms:g} ms",
                    since_last_cmd_ns=now - self._last_cmd_ns, k=self.plant.k)
        self._set_state(DriveState.SAFE, "watchdog expired")

    def _fault(self, text: str) -> None:
        """An internal error while handling an event (e.g. a diverged plant): log it and,
        if running, go SAFE (0 V) as a drive does on a fault."""
        self.faults += 1
        if self.faults <= 20:  # a persistent fault (a diverged plant) must not flood the log
            self._event("fault", text[:180], k=self.plant.k)
        if self.state == DriveState.RUNNING:
            try:
                self._output_off()
            except Exception:
                self.plant.u[0] = 0.0
            self._set_state(DriveState.SAFE, "fault")

    # ---------------------------------------------------------------- commands
    def _on_command(self, d) -> None:
        # "command received" is its arrival at this node's socket: the kernel's receive time
        # stamp (CLOCK_REALTIME, moved to the monotonic clock), not the moment this loop got
        # round to draining it (it may have been integrating the next period meanwhile)
        ts = d.timestamp
        rx = int(ts * 1e9) - (time.time_ns() - time.monotonic_ns()) if ts and ts > 0.0 else d.rx_ns
        if rx > d.rx_ns or rx <= 0:
            rx = d.rx_ns
        if self.state != DriveState.RUNNING:
            self.ignored_commands += 1
            return
        self._last_cmd_ns = rx  # only commands feed the watchdog
        c = d["answers_counter"]
        rtt = rx - self._pos_sent_ns[c] if self._pos_k[c] >= 0 and self.plant.k - self._pos_k[c] < 16 else -1
        enable = bool(d["flags"] & VoltageFlags.ENABLE)
        v = d["voltage_v"]
        if self.lockstep:
            if c != self._pos_counter:
                self.stale_commands += 1
                return
            t0 = time.monotonic_ns()
            done, applied, sat = self.plant.lockstep_step(v, enable)
            self._write_truth(done)
            self._record_apply(v if enable else 0.0, applied, sat, enable, d.counter, rx, rtt)
            self._sample_and_send(rx, fresh_status=True)
            self.handler_ns.append(time.monotonic_ns() - t0)
        else:
            self._latched = (v, enable, d.counter, rx, rtt)

    def _record_apply(self, cmd_v: float, applied: float, sat: bool, enable: bool, counter: int, rx: int,
                      rtt: int) -> None:
        fresh = 1
        self._applied_cmd_v = cmd_v
        self._applied_counter = counter
        self._applied_rx_ns = rx
        self._applied_rtt_ns = rtt
        self._applied_fresh = fresh
        if rtt >= 0 and fresh:
            self.rtt_ns.append(rtt)
        self.saturated = sat
        if sat:
            self.saturations += 1
            self.flags |= DriveFlags.VOLTAGE_SATURATED
        else:
            self.flags &= ~DriveFlags.VOLTAGE_SATURATED
        if enable:
            self.flags |= DriveFlags.ENABLED
        else:
            self.flags &= ~DriveFlags.ENABLED

    # ---------------------------------------------------------------- real time
    def _advance_realtime_to(self, now_ns: int) -> None:
        if self.cfg.trigger == "free":
            return  # the free-running plant is advanced only on its own ticks (exact h)
        # plant time on a 1 us grid: the durations repeat, so their RK4 coefficients are cached
        t_us = (now_ns - self._t0_ns + 500) // 1000
        self.plant.advance((t_us - self._last_sample_us) * 1e-6, t_us * 1e-6)
        self._last_sample_us = t_us

    def _on_sync(self, d) -> None:
        if self.lockstep or self.cfg.trigger != "sync" or self.state not in (DriveState.RUNNING, DriveState.SAFE):
            return
        rx = d.rx_ns
        t0 = time.monotonic_ns()
        self._sample_count = d["sync_count"] & 0xF
        if not self._started:
            self._started = True
            self._t0_ns = rx
            self._last_sample_us = 0
            self.plant.t_s = 0.0
        else:
            self._advance_realtime_to(rx)
            self.plant.k += 1
        self._apply_latched(rx)
        self._sample_and_send(rx, fresh_status=self._applied_fresh == 1)
        self._write_truth(self.plant.finish_row())
        self.plant.predict(self.h_s)
        self.handler_ns.append(time.monotonic_ns() - t0)

    def _on_tick(self, now: int) -> None:
        """Free trigger: sample at t0 + k h; late wake-ups sample late (counted), the plant
        still advances by whole periods."""
        t0 = now
        if not self._started:
            self._started = True
            self._t0_ns = self._next_tick_ns
            self.plant.t_s = 0.0
        else:
            self.plant.advance(self.h_s, (self.plant.k + 1) * self.h_s)
            self.plant.k += 1
            missed = (now - self._next_tick_ns) // self.h_ns
            for _ in range(int(missed)):  # skipped deadlines: whole periods with the held u
                self.plant.sample()
                self._write_truth(self.plant.finish_row())
                self.plant.advance(self.h_s, (self.plant.k + 1) * self.h_s)
                self.plant.k += 1
                self.missed_deadlines += 1
        self._next_tick_ns = self._t0_ns + (self.plant.k + 1) * self.h_ns
        self._apply_latched(now)
        self._sample_and_send(now, fresh_status=self._applied_fresh == 1)
        self._write_truth(self.plant.finish_row())
        self.plant.predict(self.h_s)
        self.handler_ns.append(time.monotonic_ns() - t0)

    def _apply_latched(self, now: int) -> None:
        if self.state != DriveState.RUNNING:
            self.plant.set_voltage(0.0)
            self._applied_fresh = 0
            return
        lat = self._latched
        if lat is None:
            self.missed_commands += self.plant.k > 0
            self._applied_fresh = 0
            return
        self._latched = None
        v, enable, counter, rx, rtt = lat
        applied, sat = self.plant.limit(v, enable)
        self.plant.set_voltage(applied)
        self._record_apply(v if enable else 0.0, applied, sat, enable, counter, rx, rtt)

    # ---------------------------------------------------------------- sampling and frames
    def _sample_and_send(self, t_event_ns: int, fresh_status: bool) -> None:
        y1, y2 = self.plant.sample()
        c = self._pos_counter = (self._pos_counter + 1) & 0xF
        sc = self._sample_count if self._sync_sampled else self.plant.k & 0xF
        # "sent" is when the frame is handed to the bus: on loopback the controller can receive
        # and answer before this send call returns, so the time after it would bias the RTT
        t_send = time.monotonic_ns()
        self._send("position", counter=c, sample_count=sc, y1_m=y1, y2_m=y2)
        sent = time.monotonic_ns()
        self._pos_sent_ns[c] = t_send
        self._pos_k[c] = self.plant.k
        turnaround = sent - t_event_ns
        self.turnaround_ns.append(turnaround)
        self.plant.finish_row()  # xi_x of the truth row, after the frame is out
        # drive_status (the measured round trip, the applied voltage) at the heartbeat rate,
        # not every cycle: a frame costs the drive ~50 us of CPU and 10 % of the bus at 1 kHz,
        # and the per-cycle figures are in the drive's /drive/link log anyway
        if fresh_status and self.cycles % self._status_every == 0:
            self._status_counter = (self._status_counter + 1) & 0xF
            self._send("drive_status", counter=self._status_counter, answers_counter=self._applied_counter,
                       flags=self.flags, applied_voltage_v=float(self.plant.u[0]),
                       rtt_us=min(65535, max(0, self._applied_rtt_ns // 1000)))
        self.cycles += 1
        self._write_link_row(t_event_ns, turnaround)

    def _send(self, name: str, counter: int | None = None, **values: Any) -> bool:
        ok = self.link.send_frame(name, counter=counter, **values)
        if ok:
            self.frames_tx[name] += 1
            dlc = FRAMES[name].dlc
            self.dlc_tx[dlc] += 1
            if self.state in (DriveState.RUNNING, DriveState.SAFE):
                self._run_frames_by_dlc[dlc] += 1
        return ok

    def _send_heartbeat(self) -> None:
        st = self.link.stats
        self._send("drive_heartbeat", state=self.state, flags=self._flags_now(),
                   applied_voltage_v=float(self.plant.u[0]), bad_frames=min(255, st.bad_frames),
                   lost_frames=min(255, st.counter_jumps))

    def _flags_now(self) -> DriveFlags:
        st = self.link.stats
        f = self.flags
        if st.bad_frames:
            f |= DriveFlags.BAD_FRAME_SEEN
        if st.crc_errors:
            f |= DriveFlags.CRC_ERROR
        if st.counter_jumps:
            f |= DriveFlags.COUNTER_JUMP
        self.flags = f
        return f

    # ---------------------------------------------------------------- logging
    def _write_truth(self, row: np.ndarray) -> None:
        if self._truth is not None:
            self._truth.write(row)

    def _write_link_row(self, t_ns: int, turnaround: int) -> None:
        r = self._link_row
        if r is None:  # no log: only keep the flags current (drive_status sends them)
            self._flags_now()
            return
        w = r.words
        st = self.link.stats
        w[0] = t_ns
        w[1] = self.plant.k
        w[2] = self._applied_rtt_ns if self._applied_fresh else -1
        r.row[3] = self.plant.u[0]
        r.row[4] = self._applied_cmd_v
        w[5] = int(self.saturated)
        w[6] = t_ns - self._applied_rx_ns
        w[7] = self._applied_fresh
        w[8] = int(self.state)
        w[9] = int(self._flags_now())
        w[10] = turnaround
        w[11] = st.bad_frames
        w[12] = st.counter_jumps
        self._linkr.write(r.row)

    def _event(self, kind: str, text: str = "", **fields: Any) -> None:
        if self._events is not None:
            self._events.emit(time.monotonic_ns(), kind, text, **fields)

    def _log_bad_frames(self) -> None:
        # by the Link's count of kept entries, not stats.bad_frames: undecodable datagrams are
        # kept too (bus errors), and counting only the bad frames would log the wrong ones
        new = self.link.bad_kept - self._bad_seen
        self._bad_seen = self.link.bad_kept
        recent = list(self.link.bad_frames)[-min(new, len(self.link.bad_frames)):] if new > 0 else []
        now = time.monotonic_ns()
        win_start, n = self._ev_window
        if now - win_start > 1_000_000_000:
            win_start, n = now, 0
        for b in recent:
            if n >= MAX_EVENTS_PER_S:
                self.events_suppressed += 1
                continue
            n += 1
            self._event("bad_frame", b.message, id=b.arbitration_id, data=b.data.hex(), frame_kind=b.kind)
        self.events_suppressed += max(0, new - len(recent))
        self._ev_window = (win_start, n)

    # ---------------------------------------------------------------- summary
    def summary(self) -> dict:
        """The run's figures (written to `summary_path` at exit); see the README."""
        cfg = self.cfg
        now = time.monotonic_ns()
        running_ns = self._running_wall_ns
        if self.state in (DriveState.RUNNING, DriveState.SAFE) and self._t_run_start_ns:
            running_ns += now - self._t_run_start_ns
        # Load while running: over the wall time in real time; in lockstep over the
        # simulated time, i.e. what the same traffic would load a rig running at the rate.
        window_s = self.plant.k * self.h_s if self.lockstep else running_ns * 1e-9
        by_dlc = {d: n / window_s for d, n in enumerate(self._run_frames_by_dlc) if n} if window_s > 0 else {}
        load = bus_load_pct(by_dlc, cfg.bitrate)
        wall_s = (now - self._t_boot_ns) * 1e-9
        all_bits = sum(n * frame_bits(d) for d, n in enumerate(self.dlc_tx)) + \
            sum(n * frame_bits(d) for d, n in enumerate(self.dlc_rx))
        st = getattr(self, "link_stats", None) or (self.link.stats if self.link else None)
        link = st.as_dict() if st else {}
        if st:
            link["bad_frames"] = st.bad_frames
            link["frames_lost"] = st.counter_jumps
        return {
            "node": "drive",
            "exit_reason": self.exit_reason or self._stop_reason or "",
            "rt_granted": getattr(self, "rt_granted", {}),
            "echo_filter": getattr(self, "echo_filter", ""),
            "final_state": self.state.name,
            "config": {**{k: v for k, v in asdict(cfg).items()}, "x0": list(cfg.x0),
                       "integrator": self.plant.integrator},
            "cycles": self.cycles,
            "k": self.plant.k,
            "sim_time_s": self.plant.t_s,
            "wall_time_s": wall_s,
            "running_wall_s": running_ns * 1e-9,
            "frames_tx": {k: v for k, v in self.frames_tx.items() if v},
            "frames_rx": {k: v for k, v in self.frames_rx.items() if v},
            "frames_by_dlc": {"tx": {str(d): n for d, n in enumerate(self.dlc_tx) if n},
                              "rx": {str(d): n for d, n in enumerate(self.dlc_rx) if n}},
            "link": link,
            "rtt_us": _pct(self.rtt_ns),
            "turnaround_us": _pct(self.turnaround_ns),
            "handler_us": _pct(self.handler_ns),
            "process_while_running": usage_between(self._usage_start, process_usage(),
                                                   self.cycles - self._usage_cycles0),
            "bus_load_pct": load,
            "bus_load": {"bitrate": cfg.bitrate, "window_s": window_s,
                         "window": "simulated time" if self.lockstep else "wall time while running",
                         "frames_per_s_by_dlc": {str(d): r for d, r in by_dlc.items()},
                         "frame_time_us_by_dlc": {str(d): frame_time_s(d, cfg.bitrate) * 1e6
                                                  for d in sorted({f.dlc for f in FRAMES.values()})},
                         "session_pct": all_bits * 100.0 / (cfg.bitrate * wall_s) if wall_s > 0 else 0.0},
            "watchdog_trips": self.watchdog_trips,
            "faults": self.faults,
            "saturations": self.saturations,
            "stale_commands": self.stale_commands,
            "missed_commands": self.missed_commands,
            "missed_deadlines": self.missed_deadlines,
            "sync_skipped": self.sync_skipped,
            "ignored_commands": self.ignored_commands,
            "events_suppressed": self.events_suppressed,
            "log": {"path": cfg.log_path, "rings": self.log_stats},
        }
