"""The SocketCAN path as a specification, on vcan0/vcan1 (marker `socketcan`: the host's vcan0
where it exists, else one qemu guest for the whole group, tests/socketcan_plugin.py).

Peers nobody here wrote: `cansend` and `candump` of can-utils put frames on the bus and log
it, and `cantools decode` reads that log with the project's DBC. The numbers the nodes send
are checked against the project's own decoder and against a kernel stepped directly.
Times are generous: in the guest everything runs ~20x slower than on the host (TCG).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_py.bus import PROTOCOL, DriveState, DriveStateRequest, VoltageFlags, open_link
from firmware_py.bus.socketcan import install_kernel_filter, kernel_filter_ids
from tools.cli import main as dsmc
from tools.dbc import dbc_values
from tools.verdict import EXIT_CODES

pytestmark = pytest.mark.socketcan

ROOT = Path(__file__).resolve().parent.parent
DBC = ROOT / "firmware_py" / "bus" / "dsmc.dbc"
GAINS = ROOT / "gains" / "paper-aem-dsmc-1000hz.json"
PY = sys.executable
CH = "vcan0"
DRIVE, CTRL = 1, 2
ID = {name: PROTOCOL.arbitration_id(name) for name in ("drive_heartbeat", "drive_state_request", "position",
                                                        "voltage_cmd", "drive_status", "controller_heartbeat",
                                                        "sync")}
START_S = 240.0  # a node's start-up (imports, bus) in the guest: ~15 s, more when loaded
# The nodes' liveness timeouts (drive heartbeat 500 ms, watchdog 50 ms / 1 s) are a rig's; in
# the emulated guest five busy processes share two slow vCPUs and a node can be off the CPU
# for longer than that, so sessions there get generous ones (a SAFE would be the guest's
# stall, not the bus's behaviour)
SLOW_HOST = ["--heartbeat-timeout-ms", "5000", "--watchdog-ms", "5000", "--position-timeout-ms", "5000",
             "--start-timeout-s", f"{START_S:g}"]


def needs_root() -> None:
    if os.geteuid() != 0:
        pytest.skip("changes network interfaces (ip link): needs root")


def needs_interface(name: str) -> None:
    if not os.path.exists(f"/sys/class/net/{name}"):
        pytest.skip(f"no {name} here (tools/vcan-guest brings vcan0 and vcan1 up)")


# --------------------------------------------------------------------------- can-utils peers
def cansend(aid: int | str, data: bytes = b"", channel: str = CH) -> None:
    """One frame through can-utils' cansend (`aid` a number, or cansend's own id text)."""
    ident = aid if isinstance(aid, str) else f"{aid:03X}"
    subprocess.run(["cansend", channel, f"{ident}#{data.hex().upper()}"], check=True, timeout=60)


def send(name: str, counter: int, channel: str = CH, **values) -> None:
    cansend(ID[name], PROTOCOL.encode(name, counter, **values), channel)


_CANDUMP = re.compile(r"^\((?P<ts>\d+\.\d+)\) (?P<ch>\S+) (?P<id>[0-9A-F]{3})#(?P<data>[0-9A-F]*)$")


class Candump:
    """`candump -L CHANNEL` into a file (its log format, which cantools reads), parsed on demand."""

    def __init__(self, path: Path, channel: str = CH):
        self.path = path
        self._offset = 0
        self._frames: list[tuple[float, int, bytes]] = []
        self._fh = open(path, "w")
        self.proc = subprocess.Popen(["candump", "-L", channel], stdout=self._fh, stderr=subprocess.STDOUT)
        time.sleep(0.3)  # its socket is bound before anyone sends

    def frames(self) -> list[tuple[float, int, bytes]]:
        """Every frame logged so far, (kernel time stamp s, id, data); read incrementally."""
        with open(self.path) as f:
            f.seek(self._offset)
            chunk = f.read()
        complete, _, _ = chunk.rpartition("\n")
        if complete:
            self._offset += len(complete) + 1
            for line in complete.splitlines():
                m = _CANDUMP.match(line.strip())
                if m:
                    self._frames.append((float(m["ts"]), int(m["id"], 16), bytes.fromhex(m["data"])))
        return self._frames

    def wait_for(self, pred, timeout_s: float, what: str):
        """The first frame (ts, id, data) with pred(frame) true; fails naming `what`."""
        end = time.monotonic() + timeout_s
        checked = 0
        while time.monotonic() < end:
            frames = self.frames()
            for fr in frames[checked:]:
                if pred(fr):
                    return fr
            checked = len(frames)
            time.sleep(0.02)
        raise AssertionError(f"no {what} on {CH} within {timeout_s:g} s; candump saw {len(self.frames())} frames")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)
        self._fh.close()


def cantools_decode(log: Path) -> list[tuple[int, bytes, str, dict[str, float]]]:
    """`cantools decode --single-line --no-decode-choices DBC < log`: (id, data, message, signals)."""
    r = subprocess.run([PY, "-m", "cantools", "decode", "-s", "-c", str(DBC)], stdin=open(log),
                       capture_output=True, text=True, timeout=300, check=True)
    out = []
    for line in r.stdout.splitlines():
        head, _, body = line.partition(" :: ")
        m = re.match(r"^\(\S+\) \S+ ([0-9A-F]+)#([0-9A-F]*)$", head.strip())
        mm = re.match(r"^(\w+)\((.*)\)$", body.strip())
        assert m and mm, f"cantools printed {line!r}"
        sigs = {}
        for part in mm[2].split(", "):
            name, _, value = part.partition(": ")
            sigs[name] = float(value.split()[0])  # "0.001234 m" -> 0.001234
        out.append((int(m[1], 16), bytes.fromhex(m[2]), mm[1], sigs))
    return out


def assert_cantools_agrees_with_our_decoder(log: Path) -> set[str]:
    """Every frame of the log decodes to the same signals with cantools and the DBC as with
    firmware_py.bus's codec; returns the frame names seen."""
    decoded = cantools_decode(log)
    assert decoded, "cantools decoded nothing"
    names = set()
    for aid, data, message, sigs in decoded:
        ours = PROTOCOL.decode(aid, data)
        names.add(ours.frame.name)
        want = dbc_values(ours)
        assert set(sigs) == set(want), (ours.frame.name, sorted(sigs), sorted(want))
        for k, v in want.items():
            assert sigs[k] == pytest.approx(float(v), abs=1e-9), (ours.frame.name, k, sigs[k], v)
    return names


def wait_exit(proc: subprocess.Popen, timeout_s: float) -> int:
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        raise AssertionError(f"{proc.args[:3]} did not exit within {timeout_s:g} s") from None


# --------------------------------------------------------------------------- whole sessions
def test_realtime_session_on_vcan0_completes_and_reports_its_timing(tmp_path, record_property, gain_file_at):
    """Real time on SocketCAN at 100 Hz (a gain file made for that rate): the session runs to
    its end and writes its report; its timing is printed, not judged (an emulated guest is
    not a real-time machine: docs/socketcan.md)."""
    gains = gain_file_at(100.0)
    # --spin-us 500: on the guest's one emulated CPU the drive's cycle takes milliseconds, and the
    # shared layout's default spin (half of each period) left it so little CPU that its round
    # trip grew to 2 s (0.5 ms: 13 ms, docs/socketcan.md)
    rc = dsmc(["hil", "--bus", "socketcan:vcan0", "--gains", str(gains), "--duration", "3", "--baseline-s", "0.2",
               *SLOW_HOST, "--spin-us", "500", "--no-offline", "--no-figures", "--out", str(tmp_path / "s")])
    rep = json.loads((tmp_path / "s" / "report.json").read_text())
    # the guest's timing may make the verdict `degraded` (tools/verdict.py): deadlines skipped,
    # steps on an uncorrected prediction, positions that came more than a tick late (stale
    # samples), a SYNC count that jumped past the drive's window in a stall of over 127 periods
    # (stale syncs), and, when the guest starved the loop so long that it ran open and the plant
    # ran away, positions beyond the rig's physics (implausible: a 2-core host loaded by two more
    # guests did that once, 98 % of the steps on a prediction); never anything else about the bus
    # or the frames (no CRC, length, id, counter or MAC reject, no frame lost)
    of_the_guest = ("deadlines skipped", "uncorrected", "more than a period late", "stale syncs", "implausible")
    other = [r for r in rep["outcome_reasons"] if not any(w in r for w in of_the_guest)]
    assert rep["outcome"] in ("ok", "degraded") and not other, rep["outcome_reasons"]
    assert rc == EXIT_CODES[rep["outcome"]]
    t, lk = rep["timing"], rep["link"]
    assert rep["session"]["bus"] == "socketcan:vcan0" and t["rate_hz"] == 100.0
    assert t["ticks"] + t["overruns"] >= 290          # 3 s at 100 Hz, skipped deadlines counted
    assert rep["records_dropped"] == 0
    assert lk["rtt_us"]["p50"] > 0 and lk["frames_lost"] == 0
    assert all(np.isfinite(rep["control"][k]) for k in ("ISE", "IAE", "energy"))
    def pct(d: dict) -> str:
        return "/".join(f"{d[k]:.0f}" for k in ("p50", "p99", "max"))
    record_property("timing", f"100 Hz, {t['ticks']} ticks, {t['overruns']} overruns, lateness p50/p99/max "
                    f"{pct(t['lateness_us'])} us, exec {pct(t['exec_us'])} us, round trip {pct(lk['rtt_us'])} us, "
                    f"{t['late_measurements']['predicted_steps']} steps predicted, ISE {rep['control']['ISE']:.3g} "
                    f"(not representative: "
                    f"{'an emulated guest' if os.environ.get('DSMC_VCAN_GUEST') == '1' else 'a test host'})")


# --------------------------------------------------------------------------- each node alone
def test_the_drive_alone_serves_cansend_and_cantools_reads_its_frames_as_we_do(tmp_path):
    """The drive (lockstep) against can-utils: cansend asks it to run and answers each
    position with a command; every command advances it one sample; candump's log decoded by
    cantools with the DBC gives the signals of our own decoder, frame by frame."""
    cap = Candump(tmp_path / "cap.log")
    drive = subprocess.Popen([PY, "-m", "plant_sim", "--bus", f"socketcan:{CH}", "--mode", "lockstep",
                              "--summary", str(tmp_path / "drive.json"), "--max-seconds", "600",
                              "--watchdog-ms", "0"], cwd=ROOT)  # cansend's pace is not a controller's
    volts = [0.5, 1.0, -0.75, 2.0, 0.25]
    try:
        cap.wait_for(lambda f: f[1] == ID["drive_heartbeat"], START_S, "drive heartbeat")
        send("drive_state_request", 0, requested_state=DriveStateRequest.RUNNING)
        for k, v in enumerate(volts):
            _, _, data = cap.wait_for(lambda f: f[1] == ID["position"] and PROTOCOL.decode(f[1], f[2])["sample_count"] == k,
                                      60, f"position {k}")
            pos = PROTOCOL.decode(ID["position"], data)
            send("voltage_cmd", k, answers_counter=pos.counter, flags=VoltageFlags.ENABLE, voltage_v=v)
        cap.wait_for(lambda f: f[1] == ID["position"] and PROTOCOL.decode(f[1], f[2])["sample_count"] == len(volts),
                     60, "the last position")
        t_last = time.time()
        hb = cap.wait_for(lambda f: f[1] == ID["drive_heartbeat"] and f[0] > t_last, 60, "a heartbeat after the run")
        # as the controller ends a run: IDLE first, STOPPED is taken in IDLE only (docs/hil.md)
        send("drive_state_request", 1, requested_state=DriveStateRequest.IDLE)
        send("drive_state_request", 2, requested_state=DriveStateRequest.STOPPED)
        assert wait_exit(drive, 120) == 0
    finally:
        if drive.poll() is None:
            drive.kill()
        cap.stop()
    status = PROTOCOL.decode(ID["drive_heartbeat"], hb[2])
    assert status["state"] == DriveState.RUNNING and status["applied_voltage_v"] == volts[-1]
    positions = [PROTOCOL.decode(i, d) for _, i, d in cap.frames() if i == ID["position"]]
    assert [p["sample_count"] for p in positions] == list(range(len(volts) + 1))  # one per command
    summary = json.loads((tmp_path / "drive.json").read_text())
    assert summary["stale_commands"] == 0 and summary["link"]["crc_errors"] == 0
    assert summary["refused_requests"] == 0 and summary["final_state"] == "STOPPED"
    names = assert_cantools_agrees_with_our_decoder(tmp_path / "cap.log")
    assert {"drive_heartbeat", "drive_state_request", "position", "voltage_cmd"} <= names


class DriveHeartbeats:
    """A drive's 10 Hz heartbeat played by cansend from a thread (its alive counter advances)."""

    def __init__(self, state: DriveState):
        self.state = state
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        c = 0
        while not self._stop.is_set():
            send("drive_heartbeat", c & 0xF, state=self.state, flags=0)
            c += 1
            self._stop.wait(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._t.join(30)


def test_the_controller_alone_answers_cansend_positions_with_the_kernels_commands(tmp_path):
    """The controller (lockstep) against can-utils playing the drive: heartbeats and six
    positions by cansend for a run of 5 ms (the offline study's 6 samples t = 0 .. T); each
    command it sends answers its position and equals, bit for bit, the kernel stepped directly
    on the same (quantized) measurements, and the sixth, at t = T, is stepped but not answered
    (as the offline study never applies it); cantools reads the capture as our decoder does."""
    from firmware_py.gainfile import load_gain_file
    from firmware_py.kernels import make_kernel
    ys = [(1e-3 * (k + 1), -2e-3 * k + 5e-4) for k in range(6)]
    cap = Candump(tmp_path / "cap.log")
    # cansend's pace is not a drive's: no position time-out in lockstep within the test's own
    ctrl = subprocess.Popen([PY, "-m", "firmware_py", "--bus", f"socketcan:{CH}", "--gains", str(GAINS),
                             "--mode", "lockstep", "--duration", f"{(len(ys) - 1) / 1000:g}", "--rt", "off",
                             "--wait-drive-s", "600", "--position-timeout-ms", "60000",
                             "--summary", str(tmp_path / "ctrl.json")], cwd=ROOT)
    hb = None
    got = []
    try:
        cap.wait_for(lambda f: f[1] == ID["controller_heartbeat"], START_S, "controller heartbeat")
        hb = DriveHeartbeats(DriveState.IDLE)
        cap.wait_for(lambda f: f[1] == ID["drive_state_request"] and
                     PROTOCOL.decode(f[1], f[2])["requested_state"] == DriveStateRequest.RUNNING, 120,
                     "request RUNNING")
        hb.state = DriveState.RUNNING
        for k, (y1, y2) in enumerate(ys):
            send("position", k, sample_count=k, y1_m=y1, y2_m=y2)
            if k == len(ys) - 1:
                break  # t = T: stepped, not answered
            _, _, data = cap.wait_for(lambda f: f[1] == ID["voltage_cmd"] and
                                      PROTOCOL.decode(f[1], f[2])["answers_counter"] == k, 60, f"command {k}")
            got.append(PROTOCOL.decode(ID["voltage_cmd"], data)["voltage_v"])
        assert wait_exit(ctrl, 120) == 0
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
        if hb is not None:
            hb.stop()
        cap.stop()
    kern = make_kernel(load_gain_file(GAINS), switching="sign")
    kern.reset()
    want = [kern.step(np.array([round(y1 * 1e6) / 1e6, round(y2 * 1e6) / 1e6])).item(0) for y1, y2 in ys[:-1]]
    assert got == want  # floats compared with ==
    answered = [PROTOCOL.decode(i, d)["answers_counter"] for _, i, d in cap.frames() if i == ID["voltage_cmd"]
                and PROTOCOL.decode(i, d)["flags"] & VoltageFlags.ENABLE]
    assert answered == list(range(len(ys) - 1))
    s = json.loads((tmp_path / "ctrl.json").read_text())
    assert s["steps"] == len(ys) and s["exit_reason"] == "duration reached"
    names = assert_cantools_agrees_with_our_decoder(tmp_path / "cap.log")
    assert {"drive_heartbeat", "drive_state_request", "position", "voltage_cmd", "controller_heartbeat"} <= names


# --------------------------------------------------------------------------- SocketCAN specifics
def test_frames_carry_the_kernels_receive_time_stamp_not_the_time_they_were_read():
    link = open_link(f"socketcan:{CH}", DRIVE)
    try:
        t0 = time.time()
        send("voltage_cmd", 3, answers_counter=0, flags=VoltageFlags.ENABLE, voltage_v=1.5)
        t1 = time.time()
        time.sleep(0.5)
        t_read = time.time()
        d = link.recv(30.0)
    finally:
        link.close()
    assert d is not None and d["voltage_v"] == 1.5
    assert t0 <= d.timestamp <= t1                     # stamped while cansend ran (CLOCK_REALTIME)
    assert t_read - d.timestamp >= 0.45                # not when the node got round to reading it


def test_socketcan_hands_no_node_its_own_frames_back():
    """Unlike udp_multicast (whose loop echoes every frame to its sender, dropped by a BPF
    filter and the Link), SocketCAN does not deliver a socket's own frames to it."""
    a, b = open_link(f"socketcan:{CH}", CTRL), open_link(f"socketcan:{CH}", DRIVE)
    try:
        for v in (1.0, 2.0, 3.0):
            assert a.send_frame("voltage_cmd", voltage_v=v)
        got = []
        end = time.monotonic() + 30
        while len(got) < 3 and time.monotonic() < end:
            d = b.recv(0.5)
            if d is not None:
                got.append(d["voltage_v"])
        time.sleep(0.2)
        assert got == [1.0, 2.0, 3.0]
        assert a.drain() == [] and a.stats.dropped_own == 0
    finally:
        a.close()
        b.close()


def test_the_kernel_filter_passes_only_the_ids_a_node_takes_in():
    """A frame of an id the drive does not take in (an unknown id, or one of its own ids sent by
    someone else) never reaches its socket with the kernel filter; without it, Python sees and
    counts them."""
    filtered, plain = open_link(f"socketcan:{CH}", DRIVE), open_link(f"socketcan:{CH}", DRIVE)
    try:
        what = install_kernel_filter(filtered)
        assert what.startswith("kernel CAN_RAW_FILTER passes ids"), what
        assert kernel_filter_ids(filtered) == sorted(PROTOCOL.tx_ids("controller"))
        cansend(0x123, b"\x11\x22")
        send("position", 0, sample_count=0, y1_m=0.0, y2_m=0.0)   # the drive's own id, from elsewhere
        send("voltage_cmd", 0, answers_counter=0, flags=VoltageFlags.ENABLE, voltage_v=0.5)
        time.sleep(0.3)
        for link in (filtered, plain):
            got = []
            end = time.monotonic() + 30
            while not got and time.monotonic() < end:
                link.drain(got)
                time.sleep(0.05)
            assert [d.frame.name for d in got] == ["voltage_cmd"]
        assert (filtered.stats.unknown_id, filtered.stats.dropped_own) == (0, 0)
        assert (plain.stats.unknown_id, plain.stats.dropped_own) == (1, 1)
    finally:
        filtered.close()
        plain.close()


def test_error_frames_pass_the_kernel_filter_and_are_counted_as_bus_errors():
    link = open_link(f"socketcan:{CH}", DRIVE)
    try:
        install_kernel_filter(link)
        for _ in range(3):
            cansend("20000004", bytes([0, 4, 0, 0, 0, 0, 0, 0]))  # CAN_ERR_CRTL: rx error warning
        send("voltage_cmd", 0, answers_counter=0, flags=VoltageFlags.ENABLE, voltage_v=0.5)
        got = []
        end = time.monotonic() + 30
        while not got and time.monotonic() < end:
            link.drain(got)
            time.sleep(0.05)
        time.sleep(0.2)
        link.drain(got)
        assert [d.frame.name for d in got] == ["voltage_cmd"]
        assert link.stats.bus_errors == 3 and link.stats.bad_frames == 0
    finally:
        link.close()


def test_a_bus_that_goes_down_mid_session_ends_it_with_one_line_naming_the_interface(tmp_path):
    """`ip link set vcan1 down` during a lockstep session: both nodes notice (the kernel
    reports ENETDOWN to their sockets), the controller goes SAFE and stops, the drive exits,
    and `dsmc hil` says in one line which bus went away, within seconds, not at a timeout."""
    needs_root()
    needs_interface("vcan1")
    import can
    out = tmp_path / "s"
    p = subprocess.Popen([PY, "-m", "tools.cli", "hil", "--bus", "socketcan:vcan1", "--mode", "lockstep",
                          "--duration", "600", "--no-offline", "--no-figures", *SLOW_HOST, "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bus = can.Bus(interface="socketcan", channel="vcan1")
    t_down = None
    try:
        n = 0
        end = time.monotonic() + START_S + 60
        while n < 200 and time.monotonic() < end and p.poll() is None:
            m = bus.recv(0.5)
            n += m is not None and m.arbitration_id == ID["position"]
        assert n >= 200, f"the session did not run: {n} positions"
        subprocess.run(["ip", "link", "set", "vcan1", "down"], check=True)
        t_down = time.monotonic()
        text, _ = p.communicate(timeout=120)
        took = time.monotonic() - t_down
    finally:
        if p.poll() is None:
            p.kill()
        bus.shutdown()
        subprocess.run(["ip", "link", "set", "vcan1", "up"], check=True)
    assert p.returncode == 1, text
    assert took < 60, took                                   # seconds in the guest, far below any timeout
    line = "bus socketcan:vcan1 went away: interface vcan1 is down"
    assert any(line in ln and ln.startswith("dsmc hil:") for ln in text.splitlines()), text
    ctrl = json.loads((out / "controller.json").read_text())
    assert ctrl["exit_reason"] == "SAFE: " + line
    drive = json.loads((out / "drive.json").read_text())
    assert line in drive["exit_reason"]


def test_setup_vcan_sh_creates_vcan0_up_and_is_idempotent():
    needs_root()
    script = ROOT / "tools" / "setup_vcan.sh"
    first = subprocess.run(["sh", str(script)], capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    subprocess.run(["ip", "link", "del", "vcan0"], check=True)
    assert not os.path.exists("/sys/class/net/vcan0")
    try:
        again = subprocess.run(["sh", str(script)], capture_output=True, text=True, timeout=120)
    finally:
        if not os.path.exists("/sys/class/net/vcan0"):  # leave vcan0 up for the other tests
            subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], check=False)
            subprocess.run(["ip", "link", "set", "up", "vcan0"], check=False)
    assert again.returncode == 0, again.stderr
    assert "vcan" in again.stdout and "UP" in again.stdout.split("\n")[0]
    flags = int(Path("/sys/class/net/vcan0/flags").read_text(), 16)
    assert flags & 1                                        # IFF_UP
    assert subprocess.run(["sh", str(script)], capture_output=True, timeout=120).returncode == 0
