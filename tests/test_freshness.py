"""Which received frames a node uses: alive-counter freshness and, with a key, the MAC.

The attacks of issue #10 at the Link's level: a third node that sends a valid frame with the
next counter, a replayed frame, a repeated counter, and the same with a key, where neither a
forgery nor a replay verifies. Links on python-can's in-process virtual bus, so each frame's
fate is exact."""
from __future__ import annotations

import uuid

import pytest

from firmware_py import bus as P
from firmware_py.bus.e2e import MAX_DELTA, REPEATED, RESYNCED, WRONG_SEQUENCE, AliveTracker
from firmware_py.bus.secoc import KeyFileError, SecOC, load_key, next_freshness, write_new_key

DRIVE, CTRL = P.DEFAULT_DRIVE_NODE_ID, P.DEFAULT_CONTROLLER_NODE_ID
KEY = bytes(range(32))
CMD_ID = P.PROTOCOL.arbitration_id("voltage_cmd")


# ---- the receiver's sequence rule, alone

def test_a_counter_is_used_when_1_to_max_delta_ahead_and_the_state_stays_on_a_rejection():
    t = AliveTracker()
    assert t.accept(0x29, 14) == 1  # first frame of an id
    assert t.accept(0x29, 15) == 1
    assert t.accept(0x29, 0) == 1  # wraps
    assert t.accept(0x29, 3) == 3  # two lost
    assert t.accept(0x29, 3) == REPEATED
    assert t.accept(0x29, 3 + MAX_DELTA + 1 & 0xF) == WRONG_SEQUENCE
    assert t.last(0x29) == 3  # neither moved the state: the genuine next frame is still in sequence
    assert t.accept(0x29, 4) == 1


def test_an_older_frame_replayed_is_out_of_sequence_and_one_replay_cannot_resync():
    t = AliveTracker()
    for c in range(10):
        assert t.accept(0x29, c) == 1
    for back in range(1, 12):  # a frame from 1..11 frames ago: counter behind, or 5..15 ahead
        assert t.accept(0x29, 9 - back & 0xF) == WRONG_SEQUENCE, back
    assert t.accept(0x29, 10) == 1


def test_a_restarted_sender_is_taken_back_after_two_frames_in_sequence():
    t = AliveTracker()
    for c in range(8):
        t.accept(0x29, c)
    assert t.accept(0x29, 0) == WRONG_SEQUENCE  # the sender restarted at 0
    assert t.accept(0x29, 1) == RESYNCED
    assert t.accept(0x29, 2) == 1


def test_max_delta_is_checked():
    with pytest.raises(ValueError, match="max_delta"):
        AliveTracker(max_delta=16)


# ---- the Link, with a third node on the bus

@pytest.fixture
def trio():
    """controller, drive and an intruder (a third node that can compute the CRC) on one bus."""
    spec = f"virtual:fresh-{uuid.uuid4().hex}"
    links = [P.open_link(spec, CTRL), P.open_link(spec, DRIVE), P.open_link(spec, DRIVE, own_ids=())]
    yield links
    for link in links:
        link.close()


def _cmd(counter: int, volts: float, protocol=P.PROTOCOL, freshness: int = -1) -> bytes:
    return protocol.encode("voltage_cmd", counter, freshness=freshness, voltage_v=volts, flags=P.VoltageFlags.ENABLE)


def test_a_forged_command_with_the_next_counter_makes_the_genuine_one_a_counted_repeat(trio):
    ctrl, drive, intruder = trio
    ctrl.send_frame("voltage_cmd", voltage_v=1.0, flags=P.VoltageFlags.ENABLE)  # counter 0
    intruder.send(CMD_ID, _cmd(1, 5.0))  # forged, counter 1
    ctrl.send_frame("voltage_cmd", voltage_v=1.1, flags=P.VoltageFlags.ENABLE)  # genuine, counter 1
    ctrl.send_frame("voltage_cmd", voltage_v=1.2, flags=P.VoltageFlags.ENABLE)  # counter 2
    got = [d["voltage_v"] for d in drive.drain()]
    assert got == [1.0, 5.0, 1.2]  # the forged one is taken first: only a key tells them apart
    assert drive.stats.counter_repeats == 1 and drive.stats.bad_frames == 1
    assert drive.bad_frames[-1].kind == "counter_repeat"


def test_a_frame_the_node_refused_and_the_genuine_one_with_its_counter_are_two_senders(trio):
    """The node refuses a forgery that came first (`unuse`); the genuine frame with the same
    counter is taken and counted as `counter_reused`: the evidence a merely late frame, the only
    one with its counter, never leaves."""
    ctrl, drive, intruder = trio
    ctrl.send_frame("voltage_cmd", voltage_v=1.0, flags=P.VoltageFlags.ENABLE)  # counter 0
    assert len(drive.drain()) == 1
    intruder.send(CMD_ID, _cmd(1, 5.0))  # forged, counter 1: the node refuses it
    (forged,) = drive.drain()
    drive.unuse(forged)
    ctrl.send_frame("voltage_cmd", voltage_v=1.1, flags=P.VoltageFlags.ENABLE)  # genuine, counter 1
    ctrl.send_frame("voltage_cmd", voltage_v=1.2, flags=P.VoltageFlags.ENABLE)  # counter 2
    assert [d["voltage_v"] for d in drive.drain()] == [1.1, 1.2]
    assert drive.stats.counter_reused == 1 and drive.stats.counter_repeats == 0
    # a refused frame that was the only one with its counter (late, not forged): nothing reused
    ctrl.send_frame("voltage_cmd", voltage_v=1.3, flags=P.VoltageFlags.ENABLE)
    (late,) = drive.drain()
    drive.unuse(late)
    ctrl.send_frame("voltage_cmd", voltage_v=1.4, flags=P.VoltageFlags.ENABLE)
    assert [d["voltage_v"] for d in drive.drain()] == [1.4] and drive.stats.counter_reused == 1


def test_a_replayed_command_is_rejected_as_out_of_sequence(trio):
    ctrl, drive, intruder = trio
    sent = []
    for i in range(8):
        ctrl.send_frame("voltage_cmd", voltage_v=0.1 * i, flags=P.VoltageFlags.ENABLE)
        sent.append(_cmd(i, 0.1 * i))
    drive.drain()
    intruder.send(CMD_ID, sent[2])  # counter 2 after 7: 11 ahead
    assert drive.drain() == []
    assert drive.stats.wrong_sequence == 1
    ctrl.send_frame("voltage_cmd", voltage_v=0.8, flags=P.VoltageFlags.ENABLE)
    assert [d.counter for d in drive.drain()] == [8]


# ---- with a key

@pytest.fixture
def keyed(trio):
    spec = f"virtual:mac-{uuid.uuid4().hex}"
    auth = SecOC(KEY)
    links = [P.open_link(spec, CTRL, auth=auth), P.open_link(spec, DRIVE, auth=auth),
             P.open_link(spec, DRIVE, own_ids=())]
    yield links
    for link in links:
        link.close()


def test_authenticated_frames_carry_three_mac_bytes_and_others_none():
    proto = P.PROTOCOL.with_auth(SecOC(KEY))
    assert len(_cmd(0, 1.0, proto)) == P.VOLTAGE_CMD.dlc + 3 == 8
    assert len(proto.encode("drive_state_request", 0, requested_state=P.DriveStateRequest.RUNNING)) == 5 + 3
    assert len(proto.encode("position", 0, y1_m=0.0, y2_m=0.0)) == 8  # classic CAN has no room: no MAC
    assert [f.name for f in P.FRAMES.values() if f.authenticated] == ["drive_state_request", "voltage_cmd"]


def test_with_a_key_a_forged_command_is_rejected_by_its_mac_and_the_genuine_one_used(keyed):
    ctrl, drive, intruder = keyed
    ctrl.send_frame("voltage_cmd", voltage_v=1.0, flags=P.VoltageFlags.ENABLE)
    forged = bytearray(_cmd(1, 5.0, P.PROTOCOL.with_auth(SecOC(bytes(32)))))  # the intruder has no key
    intruder.send(CMD_ID, forged)
    ctrl.send_frame("voltage_cmd", voltage_v=1.1, flags=P.VoltageFlags.ENABLE)
    assert [d["voltage_v"] for d in drive.drain()] == [1.0, 1.1]
    assert drive.stats.mac_failures == 1 and drive.stats.counter_repeats == 0
    assert drive.bad_frames[-1].kind == "mac_failure"


def test_with_a_key_a_replay_never_verifies_even_with_the_right_counter(keyed):
    ctrl, drive, intruder = keyed
    captured = []
    proto = P.PROTOCOL.with_auth(SecOC(KEY))
    for i in range(20):
        ctrl.send_frame("voltage_cmd", voltage_v=0.1 * i, flags=P.VoltageFlags.ENABLE)
        captured.append(_cmd(i & 0xF, 0.1 * i, proto, freshness=i))
    assert len(drive.drain()) == 20
    intruder.send(CMD_ID, captured[4])  # counter 4, 16 frames back: the next counter
    intruder.send(CMD_ID, captured[19])  # the last frame again, byte for byte
    assert drive.drain() == []
    assert drive.stats.mac_failures == 1 and drive.stats.dropped_duplicate == 1
    ctrl.send_frame("voltage_cmd", voltage_v=2.0, flags=P.VoltageFlags.ENABLE)
    assert [d["voltage_v"] for d in drive.drain()] == [2.0]


def test_a_verified_mac_carries_a_sender_over_lost_frames_beyond_max_delta(keyed):
    _, drive, sender = keyed  # `sender` plays the controller whose frames 1..8 were lost
    proto = P.PROTOCOL.with_auth(SecOC(KEY))
    sender.send(CMD_ID, _cmd(0, 0.0, proto, freshness=0))
    sender.send(CMD_ID, _cmd(9, 0.9, proto, freshness=9))
    got = drive.drain()
    assert [d["voltage_v"] for d in got] == [0.0, 0.9] and got[1].lost == 8
    assert drive.stats.wrong_sequence == 0 and drive.stats.counter_jumps == 8


def test_a_keyed_node_counts_an_unkeyed_frame_and_an_unkeyed_node_says_it_has_no_key():
    keyed = P.PROTOCOL.with_auth(SecOC(KEY))
    with pytest.raises(P.FrameError, match="no MAC") as e:
        keyed.decode(CMD_ID, _cmd(0, 1.0))
    assert e.value.kind == "mac_failure"
    with pytest.raises(P.BadLengthError, match="carries a MAC, but this node has no key"):
        P.PROTOCOL.decode(CMD_ID, _cmd(0, 1.0, keyed))


def test_freshness_is_the_smallest_value_above_the_last_with_the_counters_bits():
    assert next_freshness(-1, 5) == 5
    assert next_freshness(15, 0) == 16
    assert next_freshness(17, 1) == 33  # the same counter: 16 frames on
    assert next_freshness(100, 7) == 103


def test_key_files(tmp_path):
    p = write_new_key(tmp_path / "k")
    assert len(load_key(p)) == 32
    assert (p.stat().st_mode & 0o777) == 0o600
    with pytest.raises(FileExistsError):
        write_new_key(p)
    for content, problem in ((b"abc", "not hex"), (b"00" * 8, "8 bytes of key"), (b"\xff\xfe", "not ASCII"),
                             (b"0" * 5000, "not a key file")):
        (tmp_path / "bad").write_bytes(content)
        with pytest.raises(KeyFileError, match=problem):
            load_key(tmp_path / "bad")
    with pytest.raises(KeyFileError, match="No such file"):
        load_key(tmp_path / "missing")
