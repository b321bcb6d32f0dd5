"""The controller's two loops: real time (absolute deadlines, SYNC) and lockstep (one step per
position). Both call the same control step and the same tick-record writer; only what
triggers a tick differs (docs/hil.md is the contract). SYNC and the command below go on the bus
as the session's profile carries them (`frames_out.py`: on the combined profiles the command is
held and sent with the next SYNC, in one frame; docs/hil.md "Bus profiles").

Real-time tick k, deadlines d_k = t0 + k h of `time.monotonic_ns`, t0 half a grid step from the
kernel's tick (`rt.clock.grid_start`):

    sleep to d_k - spin, drain (outside the tick; only with WARM_MIN_NS left), spin to d_k    lateness = wake - d_k
    send SYNC (sync_count = k mod 256)
    sync window: drain (--sync-wait block: sleep in select between drains) until this
    SYNC's position is in (sample_count = k mod 16) or d_k + phase passes
    position watchdog: any position used (fresh, or a late one) counts; --missing-periods
    deadlines in a row without one -> SAFE (the steps before go on the prediction); a counter
    repeat with other bytes on POSITION (a second sender: a replay landed first) -> SAFE
    RUNNING: a late y of the previous (predicted) step first corrects the state exactly;
             then r(t_k) -> kernel, step on y_k (fresh) or on the observer's prediction
             (--late predict) or the newest old y (--late hold); send VOLTAGE_CMD
    DISARMED (a ground station's disarm): the same step, then the command pinned to the 0 V
             the drive applies (the observer integrates it); VOLTAGE_CMD(0 V, no ENABLE)
    SAFE:    send VOLTAGE_CMD(0 V, no ENABLE)
    log rows (/timing, /controller) into shared-memory rings; every rate/10 ticks a heartbeat
    end of tick: deadlines already passed are skipped (counted in `overruns`), never caught up.
    after the tick, every `node.mav.every` ticks: the ground-station hand-off (one row into
    shared memory, a look at the command ring; commands served only when one waits)

/timing per tick: t_ns wake-up time, deadline_ns d_k, lateness_ns, exec_ns = the tick's work
(SYNC send + everything from the end of the sync window to the end of the tick: the
deliberate wait is excluded), io_ns = time inside bus calls, overrun (deadlines skipped after
this tick), meas_age_ns = step time minus the arrival of the newest position (-1 without a
step), meas (MeasFlags). /controller per step: t_s = (k - k_first) h on the deadline grid (t = 0
at the first step, as the drive's; skipped deadlines leave gaps, they do not shift time), y
used, xhat the estimate for t_k, u computed (applied by the drive from t_(k+1)), u_dot, sigma.

Lockstep: on each POSITION (counter c_k) step and send VOLTAGE_CMD answering c_k; no SYNC; the
tick is triggered by the frame: `deadline_ns` is its arrival, lateness is receive-to-wake.
The ground-station hand-off runs every `every` steps and whenever no position came.

A run of duration T has the offline study's N = T rate + 1 samples t_k = k h of [0, T]
(`Node.samples`): the last one is stepped and logged, and in lockstep its command is not
sent, as the offline study never applies it; so a lockstep session's metrics equal the
offline run's.

The hot loop binds what it calls to local names (a global or attribute lookup per call costs
as much as a numpy store); it keeps nothing per tick and collects no garbage (tests/test_timing.py
measures the real loop against a scripted drive: tracemalloc from tick N to 2N, gc callbacks;
tests/test_mavlink_loop.py reads tracemalloc inside the real loop, both modes, with the MAVLink
endpoint on, over N and 2N ticks).
"""

from __future__ import annotations

import gc
from typing import TYPE_CHECKING

import numpy as np

from firmware_py.bus import POSITION, DriveStateRequest, VoltageFlags
from firmware_py.bus import ControllerState as S
from firmware_py.bus.socketcan import BusWatch
from firmware_py.frames_out import FramesOut
from firmware_py.measurement import NEW_ARRIVAL
from firmware_py.rt import clock, lifetime, usage

if TYPE_CHECKING:
    from firmware_py.node import Node

HEARTBEAT_HZ = 10
STALL_EVENTS_MAX = 100
"""ticks woken more than 5 periods late are events (host stalls), up to this many"""
WARM_MIN_NS = 100_000
"""the drain before the spin (`warm`) runs only with this much of the margin left: it takes
15 us at p50 and 64-71 us at p99 here (after a sleep the first socket calls are slow), so a
sleep that overslept into the margin would be pushed past the deadline by it; the frames wait
for the sync window's drain instead"""


class ControlStep:
    """The control law of one sample instant, shared by both loops: the set-point r(t_k), the
    estimate for t_k into the /controller row, the kernel step on y (or on the observer's
    prediction when y_k has not come); then the rest of the row once the command is out."""

    def __init__(self, node: Node):
        self.kernel = node.kernel
        self.profile = node.profile
        self.y = node.meas.y
        self.rec = node.logs.recorder
        self._xhat = self.rec.xhat
        self._y_row = self.rec.y
        self._switched = bool(self.kernel.n_s)

    def __call__(self, t_k: float, predicted: bool) -> float:
        kernel = self.kernel
        kernel.set_reference(self.profile.value(t_k))
        np.copyto(self._xhat, kernel.estimate())
        if predicted:
            return kernel.step_predicted().item(0)
        return kernel.step(self.y).item(0)

    def record(self, t_k: float, u_v: float, u_prev_v: float) -> None:
        self.kernel.last_y(self._y_row)  # the y the step used (the prediction, on a predicted step)
        self.rec.control(t_k, u_v, u_prev_v, self.kernel.sigma.item(0) if self._switched else 0.0)


def run_realtime(node: Node) -> None:
    """The real-time loop (module docstring) until the supervisor is STOPPED."""
    cfg, sup, link, meas, counters = node.cfg, node.sup, node.link, node.meas, node.counters
    h, phase, spin = node.timing.h_ns, node.timing.phase_ns, node.timing.spin_ns
    hf = node.gf.h
    clockf = clock.now_ns
    sleep_until = clock.sleep_until
    out = FramesOut(link, cfg.bus_profile, lockstep=False)  # SYNC and the command, as the profile carries them
    send_sync, send_cmd = out.sync, out.command
    drain = link.drain
    recv = link.recv
    block = cfg.sync_wait == "block"
    sink = node.on_frame
    step = ControlStep(node)
    record_timing, record_step = node.logs.recorder.timing, step.record
    send_heartbeat, send_request = node.send_heartbeat, node.send_request
    hb_every = max(1, int(round(node.timing.rate_hz / HEARTBEAT_HZ)))
    enable, off = VoltageFlags.ENABLE, VoltageFlags(0)
    RUNNING, SAFE, STOPPED, ARMED, DISARMED = S.RUNNING, S.SAFE, S.STOPPED, S.ARMED, S.DISARMED
    mav = node.mav
    mav_every = mav.every  # 0: no ground-station link
    n_run_max = node.samples()
    arm_deadline = clockf() + int(cfg.arm_timeout_s * 1e9)
    kernel = node.kernel
    is_fresh, take_arrival, account = meas.is_fresh, meas.take_arrival, meas.account
    u_prev = 0.0
    k_run = 0  # steps taken
    k_first = 0  # deadline index of the first step (t = 0)
    have_pos = False
    duration_text = "duration " + str(node.duration_s) + " s reached"
    parent_gone = node.parent.gone
    bus_down = BusWatch(link).down  # a SocketCAN interface gone away: SAFE with its name (10 Hz)
    missing_max = cfg.missing_periods_rule  # 0: the supervisor's time rule instead
    missing_text = "no position for " + str(missing_max) + " periods"
    k_arrival = 0  # deadline index of the last tick a position came in
    # a counter repeat with other bytes on POSITION is a second sender: the frame used may have
    # been the replay (classic CAN leaves no room for a MAC on it), so the run ends SAFE at once
    repeats, pos_id = link.repeats_by_id, link.protocol.arbitration_id(POSITION)
    seen_repeats = repeats[pos_id]
    second_sender_text = "a second sender on position (a counter repeated with other bytes)"

    def warm() -> None:
        # before the deadline, outside the tick: takes heartbeats and late positions off the
        # socket and wakes up the receive path after the sleep
        drain(sink)

    # a free-running drive (FREE_TRIGGER in its heartbeat) does not echo the SYNC's count
    meas.set_free_trigger(node.drive_free_trigger)
    if cfg.late_policy != "predict":
        meas.predict = False
    t0 = clock.grid_start(clockf(), h)  # deadlines half a grid step from the kernel's tick (rt/clock.py)
    sup.entered_running(t0)
    node.usage_start = usage.process_usage()
    node.t0_ns = t0
    k = 0
    tick = 0
    while True:
        d = t0 + k * h
        wake = sleep_until(d, spin, warm, WARM_MIN_NS)
        kk = k & 0xF
        send_sync(k)
        meas.expect(k)
        t_a = clockf()
        # the sync window: drain until this SYNC's position is in or the window closes; the
        # command is latched by the drive and applied at the next SYNC, so computing early
        # changes nothing in the sampled-data timing and shortens the round trip
        t_phase = d + phase
        while True:
            drain(sink)
            t_io = clockf()
            fresh = is_fresh(kk, wake)
            if fresh or t_io >= t_phase:
                break
            if block:
                # yield the core until a frame comes (the drive, when it shares this core,
                # runs now) or the window closes
                f = recv((t_phase - t_io) * 1e-9)
                if f is not None:
                    sink(f)
        t_b = t_io
        io = t_a - wake
        arrived = take_arrival()
        if arrived:
            # the position watchdog counts any new position, fresh or late: the drive is alive
            sup.on_position(True, t_b)
            k_arrival = k
            if arrived == NEW_ARRIVAL and (sup.state == RUNNING or sup.state == DISARMED):
                have_pos = True
        st = sup.state
        if repeats[pos_id] != seen_repeats:
            seen_repeats = repeats[pos_id]
            if st == RUNNING or st == DISARMED:
                sup.fail(t_b, second_sender_text)
                st = sup.state
        if st != RUNNING and st != DISARMED:
            k_arrival = k
        elif missing_max and k - k_arrival >= missing_max:
            sup.lost_positions(t_b, missing_text)
        st = sup.poll(t_b)
        age = -1
        mflags = 0
        if (st == RUNNING or st == DISARMED) and have_pos:
            corrected = False
            if meas.late_pending:
                # y of the last step, which went on a prediction, came one tick late: the
                # state becomes what that y would have made it (exact)
                meas.late_pending = False
                corrected = kernel.correct_previous(meas.y_late)
            account(fresh, kk, corrected)
            mflags = meas.meas
            if k_run == 0:
                k_first = k
            # sample instant on the deadline grid: after skipped deadlines the set-point and
            # the logged time follow the wall clock, as the drive's plant does
            t_k = (k - k_first) * hf
            uk = step(t_k, meas.predicted_step)
            if st == DISARMED:
                kernel.hold_output(0.0)  # the drive applies 0 V: the observer must integrate it
                uk = 0.0
            t_c = clockf()
            send_cmd(meas.answers, enable if st == RUNNING else off, uk)
            t_d = clockf()
            io += t_d - t_c
            age = t_c - meas.arrival_ns
            record_step(t_k, uk, u_prev)
            u_prev = uk
            k_run += 1
            counters.steps = k_run
            if k - k_first + 1 >= n_run_max > 0:
                sup.stop(t_d, duration_text)
        elif st == SAFE:
            t_c = clockf()
            send_cmd(meas.counter, off, 0.0)
            io += clockf() - t_c
        elif st == ARMED:
            if t_b > arm_deadline:
                sup.to(SAFE, t_b, "drive did not enter RUNNING within " + str(cfg.arm_timeout_s) + " s")
            elif tick % hb_every == hb_every - 1:
                t_c = clockf()
                send_request(DriveStateRequest.RUNNING)
                io += clockf() - t_c
        if tick % hb_every == 0:
            t_c = clockf()
            send_heartbeat()
            io += clockf() - t_c
        if node.stop_request and sup.state != STOPPED:
            sup.stop(clockf(), node.stop_request)
            node.exit_reason = node.stop_request
        end = clockf()
        exe = (t_a - wake) + (end - t_io)
        # overrun policy: skip every deadline already passed, never drift
        k += 1
        skipped = 0
        if end >= t0 + k * h:
            kn = (end - t0) // h + 1
            skipped = kn - k
            k = kn
            counters.overruns += skipped
        counters.last_overrun = skipped > 0
        record_timing(wake, d, exe, io, skipped, age, mflags)
        tick += 1
        counters.ticks = tick
        if mav_every and tick % mav_every == 0:
            # after the tick's measured work, as the log rows: the newest rows to the ground station
            mav.after_tick(sup.state, tick, k_run, counters.overruns, meas.stale_steps)
        # after the tick: rare work (events are JSON) in the slack before the next deadline
        node.logs.flush()
        if tick % hb_every == 0:
            why = node.logs.failure() or bus_down()  # loads and compares: the logger or the bus failed?
            if why:
                sup.fail(clockf(), why)
            node.logs.log_rejects(link, meas)  # compares two counts; JSON only for a new reject
            if parent_gone():  # dsmc hil was killed: nobody supervises this session any more
                node.stop_request = lifetime.PARENT_GONE
        if wake - d > 5 * h and counters.stalls_logged < STALL_EVENTS_MAX:
            counters.stalls_logged += 1
            node.logs.event("stall", "woke late", lateness_us=(wake - d) // 1000, k=k)
        if sup.state == STOPPED:
            break
    gc.enable()
    node.t_end_ns = clockf()
    node.usage_end = usage.process_usage()  # before the baseline's second half


def run_lockstep(node: Node) -> None:
    """The lockstep loop (module docstring) until the supervisor is STOPPED."""
    cfg, sup, link, meas, counters = node.cfg, node.sup, node.link, node.meas, node.counters
    hf = node.gf.h
    kernel = node.kernel
    clockf = clock.now_ns
    send_cmd = FramesOut(link, cfg.bus_profile, lockstep=True).command  # the command, as the profile carries it
    recv = link.recv
    step = ControlStep(node)
    record_timing, record_step = node.logs.recorder.timing, step.record
    enable, off = VoltageFlags.ENABLE, VoltageFlags(0)
    mav = node.mav
    mav_every = mav.every
    n_run_max = node.samples()
    parent_gone = node.parent.gone
    bus_down = BusWatch(link).down  # a SocketCAN interface gone away: SAFE with its name
    arm_deadline = clockf() + int(cfg.arm_timeout_s * 1e9)
    k_run = 0
    u_prev = 0.0
    next_hb = 0
    next_req = clockf() + 100_000_000
    node.t0_ns = clockf()
    sup.entered_running(node.t0_ns)
    node.usage_start = usage.process_usage()
    meas.set_lockstep()
    while sup.state != S.STOPPED:
        now = clockf()
        if node.stop_request:
            sup.stop(now, node.stop_request)
            node.exit_reason = node.stop_request
            break
        if now >= next_hb:
            node.send_heartbeat()
            next_hb = now + 100_000_000
        st = sup.state
        if st == S.ARMED:
            if now > arm_deadline:
                sup.to(S.SAFE, now, f"drive did not enter RUNNING within {cfg.arm_timeout_s} s")
            elif now >= next_req:
                node.send_request(DriveStateRequest.RUNNING)
                next_req = now + 100_000_000
        elif st == S.SAFE:
            send_cmd(meas.counter, VoltageFlags(0), 0.0)
        dfr = recv(0.02)
        wake = clockf()
        if dfr is not None:
            node.on_frame(dfr)
        elif (gone := bus_down()) is not None:  # nothing came: was it the bus?
            sup.fail(wake, gone)
        new = meas.take_arrival() == NEW_ARRIVAL
        if new:
            sup.on_position(True, wake)
        polled = sup.poll(wake)
        if new and (polled == S.RUNNING or polled == S.DISARMED):
            meas.account(True, 0, False)
            t_k = k_run * hf
            uk = step(t_k, False)
            flags = enable
            if polled == S.DISARMED:
                kernel.hold_output(0.0)
                uk, flags = 0.0, off
            t_c = clockf()
            last = k_run + 1 == n_run_max
            if not last:
                # the sample at t = T is stepped (its estimate and sigma are the run's last
                # row) but, as in the offline study, its command is never applied
                send_cmd(meas.answers, flags, uk)
            end = clockf()
            record_step(t_k, uk, u_prev)
            u_prev = uk
            arr = meas.arrival_ns
            record_timing(wake, arr, end - wake, end - t_c, 0, t_c - arr, 0)
            k_run += 1
            counters.steps = k_run
            counters.ticks = k_run
            if last:
                sup.stop(end, f"duration {node.duration_s} s reached ({k_run} steps)")
        if mav_every and (not new or k_run % mav_every == 0):
            mav.after_tick(sup.state, k_run, k_run, 0, meas.stale_steps)
        node.logs.flush()
        if k_run % 100 == 0:
            why = node.logs.failure()
            if why:
                sup.fail(clockf(), why)
            node.logs.log_rejects(link, meas)
            if parent_gone():
                node.stop_request = lifetime.PARENT_GONE
    gc.enable()
    node.t_end_ns = clockf()
    node.usage_end = usage.process_usage()
