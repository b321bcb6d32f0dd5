"""The Link: protocol frames over one transport, for one node, counting everything it drops.

A node meets the bus only through a Link: `send_frame(name, **signals)` encodes with the
node's alive counter and sends; `recv(timeout)` and `drain(sink)` hand over decoded,
CRC-checked frames and never raise for a bad one. What the Link throws away it counts in
`stats` (own echoes, duplicates, bad length, CRC, unknown ids, out-of-range values, repeated
or out-of-sequence alive counters, MACs that do not verify, bus errors) and keeps the last few
of in `bad_frames` for the event log.

Freshness: a frame is used only if its alive counter is 1..MAX_DELTA ahead of the last one
used on its id (`e2e.AliveTracker.accept`): a second sender on an id (a forged frame with the
next counter) makes the genuine frame a repeat, and a replayed older frame is out of sequence;
neither is used, both are counted. With a key (`auth`), the authenticated frames must also
carry a MAC over their full frame count (`secoc.py`), which a replay or a forgery cannot have.

Arrival time: every accepted frame carries `arrival_ns`, the kernel's receive time stamp
(CLOCK_REALTIME, as python-can reports it) moved to the monotonic clock the nodes run on, or
the moment the Link took it where the bus has no time stamp. The offset between the two
clocks is read once per Link (`_wall_offset_ns`), so both nodes convert the same way.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import Any

import can

from firmware_py.bus.codec import PROTOCOL, Decoded, Protocol
from firmware_py.bus.e2e import REPEATED, RESYNCED, WRONG_SEQUENCE, AliveTracker
from firmware_py.bus.errors import FrameError
from firmware_py.bus.frames import MAC_BYTES, FrameDef
from firmware_py.bus.secoc import SecOC, next_freshness
from firmware_py.bus.spec import BusSpec, open_bus
from firmware_py.bus.transport import RECV_ERRORS, SEND_ERRORS, Transport, make_transport


@dataclass
class LinkStats:
    """Counters of a Link (frames unless named otherwise)."""

    frames_rx: int = 0  # accepted and handed to the caller
    frames_tx: int = 0
    tx_errors: int = 0  # bus refused a send
    dropped_own: int = 0  # echo of an id this node transmits
    dropped_duplicate: int = 0  # same id and bytes as a recently accepted frame
    crc_errors: int = 0
    bad_length: int = 0
    unknown_id: int = 0  # includes extended ids, remote frames, and FD frames on a classic profile (and back)
    out_of_range: int = 0
    counter_jumps: int = 0  # frames lost, estimated from alive counter gaps
    counter_repeats: int = 0  # rejected: new bytes with the last used frame's counter (a second sender)
    wrong_sequence: int = 0  # rejected: counter 5..15 ahead of the last used (a replay, a restart)
    resyncs: int = 0  # the receiver took a new sequence after a break (RESYNC_AFTER in a row)
    mac_failures: int = 0  # rejected: authenticated frame whose MAC does not verify, or without one
    bus_errors: int = 0  # recv raised (e.g. an undecodable datagram) or error frames
    counter_reused: int = 0  # taken: other bytes with the counter of a frame the node refused (`unuse`),
    # so two senders used that counter and the refused frame was the other sender's (a forgery or replay)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    @property
    def bad_frames(self) -> int:
        """Frames received and not used, but for echoes and exact duplicates."""
        return (
            self.crc_errors
            + self.bad_length
            + self.unknown_id
            + self.out_of_range
            + self.counter_repeats
            + self.wrong_sequence
            + self.mac_failures
        )


@dataclass(frozen=True)
class BadFrame:
    """A rejected frame kept for the event log."""

    rx_ns: int
    arbitration_id: int
    data: bytes
    kind: str
    message: str


_KIND_COUNTER = {
    "crc_error": "crc_errors",
    "bad_length": "bad_length",
    "unknown_id": "unknown_id",
    "out_of_range": "out_of_range",
    "mac_failure": "mac_failures",
}
_DUP_HISTORY = 4  # accepted payloads remembered per id; catches reordered echoes too
MAC_FAILED = -2  # `Link._verify`: not used


class Link:
    """Protocol frames over one python-can bus, for the node `node_id`.

    Receiving drops frames with an id in `own_ids` (default: the ids the node's role
    transmits; udp_multicast and `virtual:` echo a node's own frames back) and exact
    duplicates (same id and payload as one of the last 4 accepted on that id), checks
    length and CRC, uses a frame only when its alive counter is in sequence (and, with
    `auth`, its MAC verifies), and never raises on a bad frame: it counts it in `stats` and
    keeps the last `keep_bad` of them in `bad_frames`.

    The frames travel through `transport` (`transport.make_transport(bus)` unless given): on
    python-can's udp_multicast bus its datagrams on the bus's own socket, elsewhere
    python-can's public API.

    :raises ValueError: if `node_id` is not a node of `protocol`.
    """

    def __init__(
        self,
        bus: can.BusABC,
        node_id: int,
        *,
        own_ids: Iterable[int] | None = None,
        protocol: Protocol = PROTOCOL,
        keep_bad: int = 32,
        transport: Transport | None = None,
        auth: SecOC | None = None,
    ):
        self.bus = bus
        if auth is not None:
            protocol = protocol.with_auth(auth)
        self.protocol = protocol
        self.auth = protocol.auth
        self._mac_ids = frozenset(
            aid for aid in (protocol.arbitration_id(f) for f in protocol.frames.values()) if protocol.authenticated(aid)
        )
        self._fd = protocol.fd
        self._mac_names = frozenset(n for n in protocol.frames if protocol.authenticated(protocol.arbitration_id(n)))
        self._tx_fv: dict[str, int] = {}
        """per authenticated frame sent with the caller's own counter, its freshness value"""
        self._rx_fv: dict[int, int] = {}
        """per authenticated id, the freshness value of the last frame used"""
        self._unused: dict[int, int] = {}
        """per id, the counter of the last frame the node did not use (`unuse`), while it is the last"""
        self.repeats_by_id = [0] * 2048
        """per 11-bit id, frames rejected as counter repeats: a second sender on the id, whose frame
        may have been the one used; a node voids what it took from that id in the same period"""
        self.node_id = node_id
        self.role = protocol.role_of(node_id)
        self.own_ids = frozenset(own_ids) if own_ids is not None else protocol.tx_ids(self.role)
        self.stats = LinkStats()
        self.bad_frames: collections.deque[BadFrame] = collections.deque(maxlen=keep_bad)
        self.tracker = AliveTracker()
        self._history: dict[int, collections.deque[bytes]] = {}
        self._tx_counter: dict[str, int] = {}
        self._buf = bytearray(64)
        self._closed = False
        self.transport = transport if transport is not None else make_transport(bus, protocol.fd)
        self._recv_any = self.transport.recv
        self._send_any = self.transport.send
        self._wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self.bad_kept = 0
        """entries ever appended to `bad_frames` (malformed frames and undecodable datagrams):
        a reader that logs them takes the last `bad_kept - seen` of the deque"""

    # ---- send
    def send_frame(self, frame: str | FrameDef, *, counter: int | None = None, **values: Any) -> bool:
        """Encode and send one frame; the alive counter advances per frame unless given.

        :returns: False if the bus refused the frame (counted in tx_errors).
        :raises ValueError: for an unknown frame/signal or an unencodable value.
        """
        name = frame.name if isinstance(frame, FrameDef) else frame
        fv = -1
        if counter is None:
            fv = self._tx_counter.get(name, -1) + 1  # the full count: an authenticated frame's freshness
            self._tx_counter[name] = fv
            counter = fv & 0xF
        elif self._mac_names and name in self._mac_names:
            # a caller that numbers its frames itself (the drive's positions): the full count whose
            # low 4 bits are that counter, as the receiver reconstructs it (`next_freshness`)
            fv = self._tx_fv[name] = next_freshness(self._tx_fv.get(name, -1), counter & 0xF)
        dlc = self.protocol.encode_into(self._buf, name, counter, values, fv)
        return self.send(self.protocol.arbitration_id(name), self._buf[:dlc])

    def last_counter(self, frame: str) -> int:
        """The alive counter of the last `frame` sent by `send_frame` (-1 before the first)."""
        n = self._tx_counter.get(frame, -1)
        return n & 0xF if n >= 0 else -1

    def send(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> bool:
        """Send raw bytes (fault injection, tests). :returns: False if the bus refused."""
        try:
            self._send_any(arbitration_id, data)
        except SEND_ERRORS:
            self.stats.tx_errors += 1
            return False
        self.stats.frames_tx += 1
        return True

    # ---- receive
    def _accept(self, msg: Any) -> Decoded | None:
        st = self.stats
        if msg.is_error_frame:
            st.bus_errors += 1
            return None
        aid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd is not self._fd:
            st.unknown_id += 1
            what = "classic frame on a CAN FD profile" if self._fd else "FD frame on a classic profile"
            self._keep_bad(
                aid,
                msg.data,
                "unknown_id",
                "extended or remote frame" if msg.is_extended_id or msg.is_remote_frame else what,
            )
            return None
        if aid in self.own_ids:
            st.dropped_own += 1
            return None
        data = bytes(msg.data)
        hist = self._history.get(aid)
        if hist is not None and data in hist:
            st.dropped_duplicate += 1
            return None
        try:
            d = self.protocol.decode(aid, data)
        except FrameError as e:
            counter = _KIND_COUNTER.get(e.kind, "unknown_id")
            setattr(st, counter, getattr(st, counter) + 1)
            self._keep_bad(aid, data, e.kind, str(e))
            return None
        if aid in self._mac_ids:
            step = self._verify(d, aid, data)
        else:
            step = self.tracker.accept(aid, d.counter)
            if self._unused:
                if step == REPEATED and self._unused.get(aid) == d.counter:
                    step = 1  # the frame the node did not use had this counter: this one replaces it
                    st.counter_reused += 1
                self._unused.pop(aid, None)
        if step <= 0:
            if step == REPEATED:
                st.counter_repeats += 1
                self.repeats_by_id[aid] += 1
                self._keep_bad(aid, data, "counter_repeat", f"{d.frame.name}: counter {d.counter} again, other bytes")
            elif step == WRONG_SEQUENCE:
                st.wrong_sequence += 1
                last = self.tracker.last(aid)
                self._keep_bad(aid, data, "wrong_sequence", f"{d.frame.name}: counter {d.counter} after {last}")
            return None
        if step == RESYNCED:
            st.resyncs += 1
        else:
            d.lost = step - 1
            st.counter_jumps += step - 1
        if hist is None:
            hist = self._history[aid] = collections.deque(maxlen=_DUP_HISTORY)
        hist.append(data)
        ts = msg.timestamp
        now = time.monotonic_ns()
        d.timestamp = ts
        d.rx_ns = now
        if ts > 0.0:
            # the kernel's receive time stamp on the monotonic clock; a stamp from the future
            # (the wall clock stepped since the offset was read) falls back to now
            arr = int(ts * 1e9) - self._wall_offset_ns
            d.arrival_ns = arr if 0 < arr <= now else now
        else:
            d.arrival_ns = now
        st.frames_rx += 1
        return d

    def unuse(self, d: Decoded) -> None:
        """The node did not use `d` (a stale sample, an implausible value, a conflicting command).
        If the sender's genuine frame with the same counter comes next (`d` was a replay or a
        forgery that came first), it is taken instead of being rejected as a repeat. The
        sequence itself stays where `d` put it, so a run of genuine frames the node finds stale
        stays in sequence. Authenticated frames need none of this (only the key holder sends them)."""
        aid = d.arbitration_id
        if aid not in self._mac_ids and self.tracker.last(aid) == d.counter:
            self._unused[aid] = d.counter

    def _verify(self, d: Decoded, aid: int, data: bytes) -> int:
        """An authenticated frame: the step its verified freshness value makes (a verified MAC
        proves the frame new, whatever the counter's step), or MAC_FAILED (counted)."""
        last = self._rx_fv.get(aid, -1)
        fv = next_freshness(last, d.counter)
        plain = d.frame.dlc
        assert self.auth is not None
        if not self.auth.verify(aid, data[1:plain], fv, data[plain : plain + MAC_BYTES]):
            self.stats.mac_failures += 1
            self._keep_bad(aid, data, "mac_failure", f"{d.frame.name}: MAC does not verify (freshness {fv})")
            return MAC_FAILED
        self._rx_fv[aid] = fv
        self.tracker.take(aid, d.counter)
        return fv - last if last >= 0 else 1

    def _keep_bad(self, aid: int, data: Any, kind: str, message: str) -> None:
        self.bad_frames.append(BadFrame(time.monotonic_ns(), aid, bytes(data), kind, message))
        self.bad_kept += 1

    def _recv_raw(self, timeout: float) -> Any:
        """The next datagram/message within `timeout` s, or None; a receive error is counted
        (and an undecodable datagram kept in `bad_frames`), never raised."""
        try:
            return self._recv_any(timeout)
        except RECV_ERRORS as e:
            self.stats.bus_errors += 1
            if isinstance(e, ValueError):
                self._keep_bad(-1, b"", "bus_error", str(e))
            return None

    def drain(self, sink: Callable[[Decoded], Any] | list | None = None, *, max_frames: int = 10000) -> Any:
        """Read everything already received (recv(timeout=0) until empty), without blocking.

        :param sink: a callable called per accepted frame, or a list appended to.
        :returns: the accepted frames as a new list if `sink` is None, else their number.
        """
        out: list | None = [] if sink is None else sink if isinstance(sink, list) else None
        call = None if out is not None or isinstance(sink, list) else sink
        n = 0
        st = self.stats
        errors0 = st.bus_errors
        for _ in range(max_frames):
            before = st.bus_errors
            msg = self._recv_raw(0.0)
            if msg is None:
                if st.bus_errors != before and st.bus_errors - errors0 <= 16:
                    continue  # that was a bad datagram, not an empty socket: read on
                break
            d = self._accept(msg)
            if d is None:
                continue
            n += 1
            if call is not None:
                call(d)
            elif out is not None:
                out.append(d)
        return out if sink is None else n

    def recv(self, timeout: float) -> Decoded | None:
        """Wait up to `timeout` seconds for the next accepted frame; None on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            msg = self._recv_raw(max(0.0, remaining))
            if msg is not None:
                d = self._accept(msg)
                if d is not None:
                    return d
            elif remaining <= 0:
                return None

    # ---- lifetime
    def close(self) -> None:
        """Shut the bus down; safe to call twice."""
        if not self._closed:
            self._closed = True
            self.transport.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_link(spec: str | BusSpec, node_id: int, **kw: Any) -> Link:
    """`Link(open_bus(spec), node_id, **kw)`, the bus opened for CAN FD if the `protocol` is."""
    return Link(open_bus(spec, fd=kw.get("protocol", PROTOCOL).fd), node_id, **kw)
