"""The bus layer: one `--bus` string opens a python-can bus; a `Link` sends and receives
protocol frames over any python-can bus and counts everything it throws away.

Bus specs (one flag for every tool):

* ``socketcan:CHANNEL``   SocketCAN, e.g. ``socketcan:vcan0`` (Linux with CONFIG_CAN).
* ``udp_multicast``, ``udp_multicast:GROUP``, ``udp_multicast:GROUP:PORT``,
  ``udp_multicast:[IPV6GROUP]:PORT``  python-can's UDP multicast bus, hop limit 1.
  IPv4 groups are additionally pinned to the loopback interface (IP_MULTICAST_IF 127.0.0.1,
  membership on lo only, IP_MULTICAST_ALL off), so no datagram leaves the machine.
  IPv6 works too but cannot be pinned here (lo has no multicast route), so its
  datagrams go onto eth0's link with hop limit 1; IPv4 is the default.
* ``virtual:NAME``        python-can's in-process bus, with own frames echoed back, like
  udp_multicast does, so unit tests exercise the Link's own-frame filter.
* ``auto``                ``socketcan:vcan0`` if /sys/class/net/vcan0 exists, else the
  default udp_multicast group.

udp_multicast binds its socket to the wildcard address: without IP_MULTICAST_ALL off, a
bus hears every group joined by anyone on the same port. Use `allocate_session_bus`
for a group *and* port of its own per session or test.
"""
from __future__ import annotations

import collections
import hashlib
import ipaddress
import os
import re
import secrets
import socket
import struct
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterable

import can

from .protocol import PROTOCOL, AliveTracker, Decoded, FrameDef, FrameError, Protocol
from .udp_fastpath import RawFrame, UdpFastPath

VALID_SPECS = ("socketcan:CHANNEL", "udp_multicast[:GROUP[:PORT]]", "udp_multicast:[IPV6]:PORT",
               "virtual:NAME", "auto")
DEFAULT_UDP_GROUP = "239.74.163.2"  # python-can's DEFAULT_GROUP_IPv4
DEFAULT_UDP_PORT = 43113  # python-can's default port
HOP_LIMIT = 1
RCVBUF_BYTES = 4 << 20  # asked for; the kernel caps it at net.core.rmem_max
_IFNAME = re.compile(r"^[A-Za-z0-9_.\-]{1,15}$")
_VCAN_SYSFS = "/sys/class/net/vcan0"
# Linux socket options missing from Python's socket module on some versions.
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_IPV6_MULTICAST_ALL = 29


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec; `str()` gives back the canonical spec string."""

    interface: str  # "socketcan" | "udp_multicast" | "virtual"
    channel: str
    port: int | None = None

    def __str__(self) -> str:
        if self.interface != "udp_multicast":
            return f"{self.interface}:{self.channel}"
        host = f"[{self.channel}]" if ":" in self.channel else self.channel
        return f"udp_multicast:{host}:{self.port}"

    @property
    def ip_version(self) -> int | None:
        return ipaddress.ip_address(self.channel).version if self.interface == "udp_multicast" else None


def _bad(spec: str, why: str) -> ValueError:
    return ValueError(f"bus spec {spec!r}: {why}; valid: {', '.join(VALID_SPECS)}")


def _group(spec: str, text: str) -> str:
    try:
        addr = ipaddress.ip_address(text)
    except ValueError:
        raise _bad(spec, f"{text!r} is not an IP address") from None
    if not addr.is_multicast:
        raise _bad(spec, f"{text} is not a multicast group (IPv4 224.0.0.0/4 or IPv6 ff00::/8)")
    return str(addr)


def _port(spec: str, text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise _bad(spec, f"port {text!r} is not 1..65535")
    return int(text)


def parse_bus_spec(spec: str) -> BusSpec:
    """Parse a bus spec string (see module doc); ``auto`` is resolved here.

    An IPv6 group with a port needs brackets: ``udp_multicast:[ff15::1234]:43113``
    (``udp_multicast:ff15::1234:43113`` is itself a valid IPv6 address, so it is read as one).
    :raises ValueError: naming the bad part and listing the valid forms.
    """
    spec = spec.strip()
    kind, sep, rest = spec.partition(":")
    if kind == "auto" and not sep:
        if os.path.exists(_VCAN_SYSFS):
            return BusSpec("socketcan", "vcan0")
        return BusSpec("udp_multicast", DEFAULT_UDP_GROUP, DEFAULT_UDP_PORT)
    if kind == "socketcan":
        if not _IFNAME.match(rest):
            raise _bad(spec, "socketcan needs a channel name like vcan0 or can0")
        return BusSpec("socketcan", rest)
    if kind == "virtual":
        if not rest:
            raise _bad(spec, "virtual needs a name")
        return BusSpec("virtual", rest)
    if kind == "udp_multicast":
        if not sep:
            return BusSpec("udp_multicast", DEFAULT_UDP_GROUP, DEFAULT_UDP_PORT)
        if rest.startswith("["):
            host, close, tail = rest[1:].partition("]")
            if not close or (tail and not tail.startswith(":")):
                raise _bad(spec, "bracketed IPv6 group must be [GROUP] or [GROUP]:PORT")
            return BusSpec("udp_multicast", _group(spec, host), _port(spec, tail[1:]) if tail else DEFAULT_UDP_PORT)
        if rest.count(":") > 1:  # bare IPv6 group, no port
            return BusSpec("udp_multicast", _group(spec, rest), DEFAULT_UDP_PORT)
        host, _, port = rest.partition(":")
        return BusSpec("udp_multicast", _group(spec, host), _port(spec, port) if port else DEFAULT_UDP_PORT)
    raise _bad(spec, f"unknown interface {kind!r}")


def allocate_session_bus(seed: str | None = None) -> str:
    """A udp_multicast spec of its own for one session or test: IPv4 group in
    239.255.0.0/16 (organisation-local scope) and a port in 20000..59999, both from a hash
    of `seed` (same seed, same bus: how two processes agree) or of pid + time + randomness.
    IPv4 because only IPv4 can be pinned to loopback on this machine (see module doc)."""
    material = seed if seed is not None else f"{os.getpid()}-{time.time_ns()}-{secrets.token_hex(8)}"
    h = hashlib.blake2b(material.encode(), digest_size=8).digest()
    port = 20000 + int.from_bytes(h[2:4], "big") * 40000 // 65536
    return f"udp_multicast:239.255.{h[0]}.{1 + h[1] % 254}:{port}"


def _pin_ipv4_loopback(sock: socket.socket, group: str) -> bool:
    """Send via lo, listen on lo only, and hear only the groups this socket joined."""
    grp = socket.inet_aton(group)
    lo = socket.inet_aton("127.0.0.1")
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, grp + lo)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    except OSError:
        return False
    try:  # python-can joined with INADDR_ANY, i.e. on the default-route interface
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, grp + struct.pack("@I", socket.INADDR_ANY))
    except OSError:
        pass
    try:
        sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
    except OSError:
        pass
    return True


def _udp_socket(bus: can.BusABC) -> socket.socket | None:
    mc = getattr(bus, "_multicast", None)
    return getattr(mc, "_socket", None)


def open_bus(spec: str | BusSpec) -> can.BusABC:
    """Open the python-can bus a spec names (classic CAN, no FD).

    :raises ValueError: for a bad spec.
    :raises can.CanError: if the interface cannot be opened (e.g. no vcan0).
    """
    bs = spec if isinstance(spec, BusSpec) else parse_bus_spec(spec)
    if bs.interface == "socketcan":
        return can.Bus(interface="socketcan", channel=bs.channel, fd=False)
    if bs.interface == "virtual":
        return can.Bus(interface="virtual", channel=bs.channel, receive_own_messages=True)
    bus = can.Bus(interface="udp_multicast", channel=bs.channel, port=bs.port, hop_limit=HOP_LIMIT, fd=False)
    sock = _udp_socket(bus)
    pinned = False
    if sock is not None:
        try:  # the default buffer holds ~256 datagrams: a reader stalled 0.25 s at 1 kHz loses frames
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        except OSError:
            pass
        if bs.ip_version == 4:
            pinned = _pin_ipv4_loopback(sock, bs.channel)
        else:
            try:
                sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
            except OSError:
                pass
    bus.dsmc_loopback_only = pinned  # read by multicast_info() and the session log
    return bus


def multicast_info(bus: can.BusABC) -> dict[str, Any]:
    """What the udp_multicast socket is really set to (hop limit, loop, interface), read
    back with getsockopt; {} for other buses."""
    sock = _udp_socket(bus)
    if sock is None:
        return {}
    if sock.family == socket.AF_INET:
        mif = socket.inet_ntoa(sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4))
        return {"family": "ipv4", "hop_limit": sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL),
                "loop": sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP), "interface": mif,
                "rcvbuf": sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF),
                "loopback_only": getattr(bus, "dsmc_loopback_only", False)}
    return {"family": "ipv6", "hop_limit": sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS),
            "loop": sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP),
            "interface": sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF),
            "loopback_only": False}


# --------------------------------------------------------------------------- Link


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
    unknown_id: int = 0  # includes extended ids, remote and FD frames
    out_of_range: int = 0
    counter_jumps: int = 0  # frames lost, estimated from alive counter gaps
    counter_repeats: int = 0  # new bytes with the previous counter (sender bug or 16k lost)
    bus_errors: int = 0  # recv raised (e.g. an undecodable datagram) or error frames

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    @property
    def bad_frames(self) -> int:
        return self.crc_errors + self.bad_length + self.unknown_id + self.out_of_range


@dataclass(frozen=True)
class BadFrame:
    """A rejected frame kept for the event log."""

    rx_ns: int
    arbitration_id: int
    data: bytes
    kind: str
    message: str


_KIND_COUNTER = {"crc_error": "crc_errors", "bad_length": "bad_length", "unknown_id": "unknown_id",
                 "out_of_range": "out_of_range"}
_DUP_HISTORY = 4  # accepted payloads remembered per id; catches reordered echoes too


class Link:
    """Protocol frames over one python-can bus, for the node `node_id`.

    Receiving drops frames with an id in `own_ids` (default: the ids the node's role
    transmits; udp_multicast and `virtual:` echo a node's own frames back) and exact
    duplicates (same id and payload as one of the last 4 accepted on that id), checks
    length and CRC, follows the alive counters, and never raises on a bad frame: it
    counts it in `stats` and keeps the last `keep_bad` of them in `bad_frames`.

    On python-can's udp_multicast bus, frames go through `udp_fastpath.UdpFastPath` (the
    same datagrams on the bus's own socket, without python-can's per-frame objects; `fast`
    is None on every other bus, which python-can serves as before).

    :raises ValueError: if `node_id` is not a node of `protocol`.
    """

    def __init__(self, bus: can.BusABC, node_id: int, *, own_ids: Iterable[int] | None = None,
                 protocol: Protocol = PROTOCOL, keep_bad: int = 32):
        self.bus = bus
        self.protocol = protocol
        self.node_id = node_id
        self.role = protocol.role_of(node_id)
        self.own_ids = frozenset(own_ids) if own_ids is not None else protocol.tx_ids(self.role)
        self.stats = LinkStats()
        self.bad_frames: collections.deque[BadFrame] = collections.deque(maxlen=keep_bad)
        self.tracker = AliveTracker()
        self._history: dict[int, collections.deque[bytes]] = {}
        self._tx_counter: dict[str, int] = {}
        self._buf = bytearray(8)
        self._closed = False
        # python-can's udp_multicast wire format on the bus's own socket (None: python-can's path)
        self.fast = UdpFastPath.for_bus(bus)
        self._recv_any = self.fast.recv if self.fast is not None else bus.recv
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
        if counter is None:
            counter = self._tx_counter.get(name, -1) + 1 & 0xF
            self._tx_counter[name] = counter
        dlc = self.protocol.encode_into(self._buf, name, counter, values)
        return self.send(self.protocol.arbitration_id(name), self._buf[:dlc])

    def send(self, arbitration_id: int, data: bytes | bytearray) -> bool:
        """Send raw bytes (fault injection, tests). :returns: False if the bus refused."""
        fast = self.fast
        if fast is not None:
            try:
                fast.send(arbitration_id, data)
            except (OSError, ValueError):
                self.stats.tx_errors += 1
                return False
            self.stats.frames_tx += 1
            return True
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.stats.tx_errors += 1
            return False
        self.stats.frames_tx += 1
        return True

    # ---- receive
    def _accept(self, msg: can.Message | RawFrame) -> Decoded | None:
        st = self.stats
        if msg.is_error_frame:
            st.bus_errors += 1
            return None
        aid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            st.unknown_id += 1
            self._keep_bad(aid, msg.data, "unknown_id", "extended, remote or FD frame")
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
        if hist is None:
            hist = self._history[aid] = collections.deque(maxlen=_DUP_HISTORY)
        hist.append(data)
        step = self.tracker.update(aid, d.counter)
        if step == 0:
            st.counter_repeats += 1
        else:
            d.lost = step - 1
            st.counter_jumps += step - 1
        d.timestamp = msg.timestamp
        d.rx_ns = time.monotonic_ns()
        st.frames_rx += 1
        return d

    def _keep_bad(self, aid: int, data: Any, kind: str, message: str) -> None:
        self.bad_frames.append(BadFrame(time.monotonic_ns(), aid, bytes(data), kind, message))
        self.bad_kept += 1

    def _recv_raw(self, timeout: float) -> can.Message | RawFrame | None:
        """The next datagram/message within `timeout` s, or None; a receive error is counted
        (and an undecodable datagram kept in `bad_frames`), never raised."""
        try:
            return self._recv_any(timeout)
        except (can.CanError, ValueError, OSError) as e:
            self.stats.bus_errors += 1
            if isinstance(e, ValueError):
                self._keep_bad(-1, b"", "bus_error", str(e))
            return None

    def drain(self, sink: Callable[[Decoded], Any] | list | None = None, *,
              max_frames: int = 10000) -> Any:
        """Read everything already received (recv(timeout=0) until empty), without blocking.

        :param sink: a callable called per accepted frame, or a list appended to.
        :returns: the accepted frames as a new list if `sink` is None, else their number.
        """
        out: list = [] if sink is None else sink if isinstance(sink, list) else None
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
            if out is not None:
                out.append(d)
            else:
                sink(d)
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
            self.bus.shutdown()

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_link(spec: str | BusSpec, node_id: int, **kw: Any) -> Link:
    """`Link(open_bus(spec), node_id, **kw)`."""
    return Link(open_bus(spec), node_id, **kw)
