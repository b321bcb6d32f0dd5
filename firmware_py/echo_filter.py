"""A kernel-side receive filter for python-can's udp_multicast bus: drop a node's own echoes.

Why: multicast loopback hands every frame back to its sender (sometimes twice), and each
received frame costs a python-can recv (msgpack decoding, a Message) of 15-25 us of CPU on
this VM, more right after a wake-up. SocketCAN drops own frames by default
(CAN_RAW_RECV_OWN_MSGS off) and a CAN controller's acceptance filter drops ids a node does
not use; this gives a udp_multicast socket the same, as classic BPF (SO_ATTACH_FILTER).
Link's own-id filter stays as the second line, so a refused filter changes only the cost.
"""
from __future__ import annotations

import ctypes
import socket
import struct

from firmware_py.link import Link, _udp_socket

_SO_ATTACH_FILTER = 26
_BPF_LDB_ABS, _BPF_JEQ, _BPF_JGE, _BPF_RET = 0x30, 0x15, 0x35, 0x06


def _echo_filter_program(own_ids) -> list[tuple[int, int, int, int]]:
    """Classic BPF: drop a python-can udp_multicast datagram whose arbitration id is one of
    `own_ids`, accept everything else (and anything not laid out as expected).

    python-can packs a frame as a msgpack map of 11 entries whose first two are "timestamp"
    (a float64) and "arbitration_id", so the id starts at payload byte 35: a positive fixint
    (< 128) or 0xcc + one byte (128..255). The filter sees the UDP header first (8 bytes).
    """
    base = 8
    small = sorted(i for i in own_ids if i < 128)
    big = sorted(i for i in own_ids if 128 <= i < 256)
    # layout: 0..6 checks, then the small-id compares, ACCEPT, big branch, ACCEPT, DROP
    n_small, n_big = len(small), len(big)
    i_acc1 = 7 + n_small
    i_big = i_acc1 + 1
    i_acc2 = i_big + 1 + n_big
    i_drop = i_acc2 + 1
    prog = []

    def emit(code, jt, jf, k):
        prog.append((code, jt, jf, k))

    def to(target):
        return target - len(prog) - 1

    emit(_BPF_LDB_ABS, 0, 0, base + 0)
    emit(_BPF_JEQ, 0, to(i_acc1), 0x8B)  # a map of 11 entries
    emit(_BPF_LDB_ABS, 0, 0, base + 11)
    emit(_BPF_JEQ, 0, to(i_acc1), 0xCB)  # the timestamp is a float64
    emit(_BPF_LDB_ABS, 0, 0, base + 35)
    emit(_BPF_JEQ, to(i_big), 0, 0xCC)
    emit(_BPF_JGE, to(i_acc1), 0, 0x80)
    for i in small:
        emit(_BPF_JEQ, to(i_drop), 0, i)
    emit(_BPF_RET, 0, 0, 0xFFFFFFFF)
    emit(_BPF_LDB_ABS, 0, 0, base + 36)
    for i in big:
        emit(_BPF_JEQ, to(i_drop), 0, i)
    emit(_BPF_RET, 0, 0, 0xFFFFFFFF)
    emit(_BPF_RET, 0, 0, 0)
    assert len(prog) == i_drop + 1
    return prog


def install_echo_filter(link: Link, also_drop=()) -> str:
    """Make the kernel drop this node's own frames on a udp_multicast bus, as SocketCAN does
    by default (CAN_RAW_RECV_OWN_MSGS off), and the ids in `also_drop`, as a CAN controller's
    acceptance filter would. Each frame received costs ~26 us of python-can recv inside the
    tick (python-can's msgpack decoding and Message construction): the own SYNC and command
    echoes and the drive's DRIVE_STATUS would be three per tick. The Link's own-id filter stays
    as the second line. Returns what was done (for the session log); never raises.
    """
    sock = _udp_socket(link.bus)
    if sock is None:
        return "not a udp_multicast bus: nothing to do"
    try:
        ids = set(link.own_ids) | set(also_drop)
        prog = _echo_filter_program(ids)
        raw = b"".join(struct.pack("HBBI", *ins) for ins in prog)
        buf = ctypes.create_string_buffer(raw, len(raw))
        fprog = struct.pack("HL", len(prog), ctypes.addressof(buf))
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)  # the kernel copies it
    except (OSError, struct.error, ValueError) as e:
        return f"refused: {e}"
    return (f"kernel BPF filter drops own ids {sorted(link.own_ids)} and acceptance-filters "
            f"{sorted(set(also_drop))}")
