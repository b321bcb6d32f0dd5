"""The CAN protocol between the controller node and the drive node: the one definition.

Every frame and signal is declared once below (`FRAMES`); the codec, the DBC file
(`to_dbc`, committed as `dsmc.dbc`) and the quantization helpers are all derived from
these declarations, so a capture decoded by cantools/candump and the firmware agree.

Conventions (after ODrive CAN Simple and CANopen, see DESIGN.md "CAN protocol"):

* Classic CAN, 11-bit ids, payload <= 8 bytes, all multi-byte signals little-endian
  (Intel byte order, DBC ``@1``). Bit numbers are LSB-first within the payload.
* ``arbitration_id = node_id << 5 | cmd_id`` as ODrive does: commands *to* the drive and
  telemetry *from* the drive both use the drive's node id (default 1); the controller's
  own heartbeat uses the controller's node id (default 2).
* SYNC is a broadcast at COB-ID 0x080, outside the node scheme (CANopen's SYNC id).
  0x080 = 4 << 5, so **node id 4 is reserved**. Note that unlike in CANopen it is not the
  highest-priority frame: ids of nodes 0..3 (0x000..0x07F) win arbitration over it; on a
  two-node bench below 30 % load that costs SYNC at most one frame time (135 us at 1 Mbit/s).
* End-to-end protection as AUTOSAR E2E Profile 1 (variant with CRC in byte 0 and the
  counter in bits 8..11), applied to **every** frame, cyclic or not:
  byte 0 = CRC-8 SAE J1850 (`crc8.py`) over the 2-byte data ID (the arbitration id,
  low byte then high byte) followed by payload bytes 1..dlc-1;
  bits 8..11 = 4-bit alive counter, incremented by the sender per frame id, mod 16.
  (Parameters are those of AUTOSAR's Crc_CalculateCRC8: init 0xFF, final xor 0xFF.)

:raises FrameError: (and subclasses) from `Protocol.decode` for a frame with an unknown
    id, a wrong length, a wrong CRC or a value outside its declared range.
"""
from __future__ import annotations

import enum
import math
import struct
import sys
import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Iterable, Mapping

import numpy as np

from .crc8 import TABLE as _TABLE
from .crc8 import XOR_OUT, crc8, crc8_update

# --------------------------------------------------------------------------- enums


class DriveState(enum.IntEnum):
    """Drive supervisor state (heartbeat bits 12..15)."""

    BOOT = 0
    IDLE = 1
    RUNNING = 2
    SAFE = 3  # watchdog expired or fault: output voltage forced to 0
    STOPPED = 4


class DriveStateRequest(enum.IntEnum):
    """What the controller may ask of the drive (ODrive Set_Axis_State analogue)."""

    IDLE = DriveState.IDLE
    RUNNING = DriveState.RUNNING
    STOPPED = DriveState.STOPPED


class ControllerState(enum.IntEnum):
    """Controller supervisor state (controller heartbeat bits 12..15)."""

    BOOTING = 0
    WAITING_FOR_DRIVE = 1
    ARMED = 2
    RUNNING = 3
    SAFE = 4
    STOPPED = 5


class DriveFlags(enum.IntFlag):
    """Drive error/status flags (one byte)."""

    WATCHDOG_EXPIRED = 0x01
    VOLTAGE_SATURATED = 0x02
    BAD_FRAME_SEEN = 0x04
    CRC_ERROR = 0x08
    COUNTER_JUMP = 0x10
    LOCKSTEP = 0x20
    ENABLED = 0x40  # output stage enabled (voltage is applied)
    FREE_TRIGGER = 0x80  # samples on its own timer: Position.sample_count is its k, not a SYNC's


class ControllerFlags(enum.IntFlag):
    """Controller error/status flags (one byte)."""

    DRIVE_TIMEOUT = 0x01
    MEASUREMENT_STALE = 0x02
    OVERRUN = 0x04
    BAD_FRAME_SEEN = 0x08
    CRC_ERROR = 0x10
    COUNTER_JUMP = 0x20
    LOCKSTEP = 0x40


class VoltageFlags(enum.IntFlag):
    """Flags of the voltage command."""

    ENABLE = 0x01  # 0: the drive applies 0 V whatever the voltage field says


# --------------------------------------------------------------------------- errors


class FrameError(ValueError):
    """A received frame that cannot be used. `kind` names the counter the Link bumps:
    'unknown_id', 'bad_length', 'crc_error', 'out_of_range' or 'counter_jump'."""

    kind = "bad_frame"

    def __init__(self, message: str, *, arbitration_id: int | None = None, frame: str | None = None):
        super().__init__(message)
        self.arbitration_id = arbitration_id
        self.frame = frame


class UnknownIdError(FrameError):
    kind = "unknown_id"


class BadLengthError(FrameError):
    kind = "bad_length"


class CrcError(FrameError):
    kind = "crc_error"


class OutOfRangeError(FrameError):
    kind = "out_of_range"


class CounterJumpError(FrameError):
    """Alive counter advanced by more than one: `lost` frames were missed (mod 16)."""

    kind = "counter_jump"

    def __init__(self, message: str, *, lost: int, **kw: Any):
        super().__init__(message, **kw)
        self.lost = lost


# --------------------------------------------------------------------------- declarations


@dataclass(frozen=True)
class Signal:
    """One signal: raw integer at bits [start, start+length) LSB-first, little-endian.

    physical = raw * scale + offset. `minimum`/`maximum` are physical limits (default: the
    raw range); the encoder saturates numbers to them, the decoder rejects raw values
    outside them. `enum` is an IntEnum (values must be members) or an IntFlag (only its
    bits may be set). `default` None means the caller must give the value.
    """

    name: str
    start: int
    length: int
    signed: bool = False
    scale: float = 1.0
    offset: float = 0.0
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    enum: type[enum.IntEnum] | type[enum.IntFlag] | None = None
    default: int | float | None = 0
    comment: str = ""

    @cached_property
    def raw_min(self) -> int:
        lo = -(1 << (self.length - 1)) if self.signed else 0
        if self.minimum is not None:
            lo = max(lo, round((self.minimum - self.offset) / self.scale))
        return lo

    @cached_property
    def raw_max(self) -> int:
        hi = (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1
        if self.maximum is not None:
            hi = min(hi, round((self.maximum - self.offset) / self.scale))
        return hi

    @cached_property
    def inverse_scale(self) -> float | None:
        """1/scale when it is an integer (1e3, 1e6): then raw = round(v * inv) and
        v = raw / inv are each one correctly rounded IEEE operation (exact decimals)."""
        inv = 1.0 / self.scale
        r = round(inv)
        return float(r) if r >= 1 and abs(inv - r) < 1e-9 * r else None

    @cached_property
    def flag_bits(self) -> int:
        """All bits of the IntFlag (0 for other signals)."""
        return _all_bits(self.enum) if self.enum is not None and issubclass(self.enum, enum.IntFlag) else 0

    def to_raw(self, value: float) -> int:
        """Physical value -> saturated raw integer (round half to even).

        :raises ValueError: for NaN, or a value not in the signal's enum/flag set.
        """
        if self.enum is not None:
            try:
                member = self.enum(value)
            except ValueError:
                raise ValueError(f"signal {self.name}: {value!r} is not one of "
                                 f"{[m.name for m in self.enum]}") from None
            raw = int(member)
            if issubclass(self.enum, enum.IntFlag) and raw & ~_all_bits(self.enum):
                raise ValueError(f"signal {self.name}: bits 0x{raw & ~_all_bits(self.enum):x} "
                                 f"are not flags of {self.enum.__name__}")
            return raw
        if isinstance(value, int) and self.scale == 1.0 and self.offset == 0.0:
            raw = value
        else:
            inv = self.inverse_scale
            x = (value - self.offset) * inv if inv is not None else (value - self.offset) / self.scale
            if x != x:
                raise ValueError(f"signal {self.name}: NaN cannot be encoded")
            if math.isinf(x):
                return self.raw_max if x > 0 else self.raw_min
            raw = round(x)
        lo, hi = self.raw_min, self.raw_max
        return lo if raw < lo else hi if raw > hi else raw

    def to_physical(self, raw: int) -> Any:
        if self.enum is not None:
            return self.enum(raw)
        if self.scale == 1.0 and self.offset == 0.0:
            return raw
        inv = self.inverse_scale
        v = raw / inv if inv is not None else raw * self.scale
        return v + self.offset if self.offset else v


def _all_bits(flag_cls: type[enum.IntFlag]) -> int:
    bits = 0
    for m in flag_cls:
        bits |= int(m)
    return bits


CRC_SIGNAL = Signal("crc", 0, 8, comment="CRC-8 SAE J1850 over data ID (id lo, id hi) + bytes 1..dlc-1")
COUNTER_SIGNAL = Signal("counter", 8, 4, comment="alive counter, +1 per frame mod 16")


@dataclass(frozen=True)
class FrameDef:
    """A frame: `cmd_id` within the node scheme of `node` ('drive' or 'controller'), or a
    fixed `fixed_id` (SYNC). `sender` is the role that transmits it."""

    name: str
    dbc_name: str
    cmd_id: int | None
    node: str | None
    sender: str
    dlc: int
    signals: tuple[Signal, ...]
    cycle: str = ""
    comment: str = ""
    fixed_id: int | None = None
    e2e_signals: tuple[Signal, ...] = field(default=(CRC_SIGNAL, COUNTER_SIGNAL))

    def signal(self, name: str) -> Signal:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"frame {self.name} has no signal {name!r}; it has {[s.name for s in self.signals]}")


def _mv(name: str, start: int, comment: str, default: float | None = None) -> Signal:
    return Signal(name, start, 16, True, 1e-3, 0.0, "V", -32.767, 32.767, default=default, comment=comment)


def _um(name: str, start: int, comment: str) -> Signal:
    return Signal(name, start, 24, True, 1e-6, 0.0, "m", -8.388607, 8.388607, default=None, comment=comment)


DRIVE_HEARTBEAT = FrameDef(
    "drive_heartbeat", "DriveHeartbeat", 0x01, "drive", "drive", 7,
    (
        Signal("state", 12, 4, enum=DriveState, comment="drive supervisor state"),
        Signal("flags", 16, 8, enum=DriveFlags, comment="drive error/status flags"),
        _mv("applied_voltage_v", 24, "voltage applied to the motor after saturation", 0.0),
        Signal("bad_frames", 40, 8, comment="frames rejected since boot, saturating at 255"),
        Signal("lost_frames", 48, 8, comment="frames lost (counter gaps) since boot, saturating at 255"),
    ),
    cycle="100 ms", comment="drive alive and state (ODrive Heartbeat)")

CONTROLLER_HEARTBEAT = FrameDef(
    "controller_heartbeat", "ControllerHeartbeat", 0x01, "controller", "controller", 7,
    (
        Signal("state", 12, 4, enum=ControllerState, comment="controller supervisor state"),
        Signal("flags", 16, 8, enum=ControllerFlags, comment="controller error/status flags"),
        Signal("overruns", 24, 16, unit="1", comment="loop deadline overruns since start, saturating"),
        Signal("tet_us", 40, 16, unit="us", comment="last loop execution time, saturating at 65535 us"),
    ),
    cycle="100 ms", comment="controller alive and state")

DRIVE_STATE_REQUEST = FrameDef(
    "drive_state_request", "DriveStateRequest", 0x07, "drive", "controller", 2,
    (Signal("requested_state", 12, 4, enum=DriveStateRequest, default=None,
            comment="state the drive shall enter (ODrive Set_Axis_State)"),),
    cycle="on event", comment="controller asks the drive for IDLE, RUNNING or STOPPED")

POSITION = FrameDef(
    "position", "Position", 0x09, "drive", "drive", 8,
    (
        Signal("sample_count", 12, 4, comment="low 4 bits of the sync_count of the SYNC this sample was taken "
               "on (SYNC trigger), else of the drive's sample index k: which instant y belongs to"),
        _um("y1_m", 16, "measured output y1 (quantized to 1 um)"),
        _um("y2_m", 40, "measured output y2 (quantized to 1 um)"),
    ),
    cycle="control period", comment="measurement, drive -> controller (ODrive Get_Encoder_Estimates)")

VOLTAGE_CMD = FrameDef(
    "voltage_cmd", "VoltageCmd", 0x0E, "drive", "controller", 5,
    (
        Signal("answers_counter", 12, 4, comment="alive counter of the Position frame this answers (round trip)"),
        Signal("flags", 16, 8, enum=VoltageFlags, comment="bit 0 ENABLE"),
        _mv("voltage_v", 24, "commanded motor voltage (1 mV resolution)"),
    ),
    cycle="control period", comment="voltage command, controller -> drive (ODrive Set_Input_Torque slot)")

DRIVE_STATUS = FrameDef(
    "drive_status", "DriveStatus", 0x17, "drive", "drive", 7,
    (
        Signal("answers_counter", 12, 4, comment="alive counter of the VoltageCmd now applied"),
        Signal("flags", 16, 8, enum=DriveFlags, comment="drive error/status flags"),
        _mv("applied_voltage_v", 24, "voltage applied after saturation", 0.0),
        Signal("rtt_us", 40, 16, unit="us",
               comment="drive-measured Position -> answering VoltageCmd round trip, saturating"),
    ),
    cycle="control period", comment="what the drive applied, drive -> controller")

SYNC = FrameDef(
    "sync", "Sync", None, None, "controller", 3,
    (Signal("sync_count", 16, 8, comment="full SYNC counter, +1 per SYNC mod 256"),),
    cycle="control period (SYNC mode)", comment="CANopen-style SYNC broadcast", fixed_id=0x080)

FRAMES: dict[str, FrameDef] = {f.name: f for f in (
    SYNC, DRIVE_HEARTBEAT, DRIVE_STATE_REQUEST, POSITION, VOLTAGE_CMD, DRIVE_STATUS, CONTROLLER_HEARTBEAT)}

SYNC_ID = 0x080
RESERVED_NODE_ID = SYNC_ID >> 5
DEFAULT_DRIVE_NODE_ID = 1
DEFAULT_CONTROLLER_NODE_ID = 2
ROLES = ("drive", "controller")


# --------------------------------------------------------------------------- codec


class Decoded:
    """A decoded, CRC-checked frame. `values` maps signal name -> physical value
    (float in the signal's unit, int, or enum member). `lost` is filled by the Link."""

    __slots__ = ("frame", "arbitration_id", "counter", "values", "data", "timestamp", "rx_ns", "lost")

    def __init__(self, frame: FrameDef, arbitration_id: int, counter: int, values: dict, data: bytes):
        self.frame = frame
        self.arbitration_id = arbitration_id
        self.counter = counter
        self.values = values
        self.data = data
        self.timestamp = 0.0  # bus timestamp (s, python-can's clock)
        self.rx_ns = 0  # time.monotonic_ns() when the Link accepted it
        self.lost = 0

    @property
    def name(self) -> str:
        return self.frame.name

    def __getitem__(self, key: str) -> Any:
        return self.values[key]

    def __repr__(self) -> str:
        return f"Decoded({self.frame.name}, id=0x{self.arbitration_id:03x}, counter={self.counter}, {self.values})"


# Field kinds of the compiled codec: plain integer, scaled by an integer inverse (1e3, 1e6),
# scaled otherwise, enum, flags. Enum/flag members are looked up in tables, not constructed,
# because IntFlag construction costs microseconds.
_INT, _INV, _SCALED, _ENUM, _FLAGS = range(5)


def _field(s: Signal) -> tuple:
    if s.enum is not None and issubclass(s.enum, enum.IntFlag):
        kind, table = _FLAGS, {}
    elif s.enum is not None:
        kind, table = _ENUM, {int(m): m for m in s.enum}
    elif s.scale == 1.0 and s.offset == 0.0:
        kind, table = _INT, None
    elif s.inverse_scale is not None:
        kind, table = _INV, None
    else:
        kind, table = _SCALED, None
    return (s, s.name, s.start, (1 << s.length) - 1, s.signed, s.length, kind, table, s.raw_min, s.raw_max)


class _Compiled:
    __slots__ = ("frame", "arbitration_id", "crc_seed", "fields", "required", "defaults", "names", "pack_len")

    def __init__(self, frame: FrameDef, arbitration_id: int):
        self.frame = frame
        self.arbitration_id = arbitration_id
        # CRC register after the 2-byte data ID (id low byte, id high byte).
        self.crc_seed = crc8_update(0xFF, bytes((arbitration_id & 0xFF, arbitration_id >> 8)))
        self.fields = tuple(_field(s) for s in frame.signals)
        self.required = frozenset(s.name for s in frame.signals if s.default is None)
        self.defaults = {s.name: s.default for s in frame.signals if s.default is not None}
        self.names = frozenset(s.name for s in frame.signals)


_Q = struct.Struct("<Q")


class Protocol:
    """Frame ids for one assignment of node ids, and the codec.

    :raises ValueError: if a node id is outside 0..63, equals the reserved node 4 (SYNC)
        or the two nodes share an id.
    """

    def __init__(self, drive_node_id: int = DEFAULT_DRIVE_NODE_ID,
                 controller_node_id: int = DEFAULT_CONTROLLER_NODE_ID):
        for role, nid in (("drive", drive_node_id), ("controller", controller_node_id)):
            if not 0 <= nid <= 0x3F:
                raise ValueError(f"{role}_node_id {nid}: must be 0..63 (6 bits of the 11-bit id)")
            if nid == RESERVED_NODE_ID:
                raise ValueError(f"{role}_node_id {nid}: node 4 is reserved (its ids hold SYNC 0x080)")
        if drive_node_id == controller_node_id:
            raise ValueError(f"drive_node_id and controller_node_id are both {drive_node_id}: must differ")
        self.node_ids = {"drive": drive_node_id, "controller": controller_node_id}
        self._by_name: dict[str, _Compiled] = {}
        self._by_id: dict[int, _Compiled] = {}
        for f in FRAMES.values():
            aid = f.fixed_id if f.fixed_id is not None else self.node_ids[f.node] << 5 | f.cmd_id
            c = _Compiled(f, aid)
            self._by_name[f.name] = c
            self._by_id[aid] = c

    # ---- ids
    def arbitration_id(self, frame: str | FrameDef) -> int:
        return self._compiled(frame).arbitration_id

    def frame_for_id(self, arbitration_id: int) -> FrameDef | None:
        c = self._by_id.get(arbitration_id)
        return c.frame if c is not None else None

    def tx_ids(self, role: str) -> frozenset[int]:
        """Ids that the node of `role` ('drive' or 'controller') transmits."""
        if role not in ROLES:
            raise ValueError(f"role {role!r}: must be one of {ROLES}")
        return frozenset(c.arbitration_id for c in self._by_name.values() if c.frame.sender == role)

    def role_of(self, node_id: int) -> str:
        for role, nid in self.node_ids.items():
            if nid == node_id:
                return role
        raise ValueError(f"node id {node_id}: not a node of this protocol {self.node_ids}")

    def _compiled(self, frame: str | FrameDef) -> _Compiled:
        name = frame.name if isinstance(frame, FrameDef) else frame
        try:
            return self._by_name[name]
        except KeyError:
            raise ValueError(f"unknown frame {name!r}; frames are {list(self._by_name)}") from None

    # ---- codec
    def encode_into(self, buf: bytearray, frame: str | FrameDef, counter: int,
                    values: Mapping[str, Any]) -> int:
        """Encode into `buf` (>= 8 bytes, preallocated); returns the dlc.

        Numbers saturate to the signal range (round half to even at the resolution).
        :raises ValueError: for an unknown frame or signal, a missing required signal,
            NaN, or an enum value that is not a member.
        """
        c = self._compiled(frame)
        missing = c.required.difference(values)
        if missing:
            raise ValueError(f"frame {c.frame.name}: missing signal(s) {sorted(missing)}")
        raw64 = (counter & 0xF) << 8
        for sig, name, start, mask, _signed, _length, kind, table, lo, hi in c.fields:
            v = values[name] if name in values else c.defaults[name]
            if kind == _INV and -1e12 < v < 1e12 and lo <= (raw := round(v * sig.inverse_scale)) <= hi:
                pass  # the common case, inline; NaN and saturation go through to_raw
            elif kind == _INT and v.__class__ is int and lo <= v <= hi:
                raw = v
            elif kind == _ENUM and v.__class__ is sig.enum:
                raw = v._value_
            elif kind == _FLAGS and isinstance(v, int) and not v & ~sig.flag_bits:
                raw = int(v)
            else:
                raw = sig.to_raw(v)
            raw64 |= (raw & mask) << start
        if len(values) > len(c.names) or not c.names.issuperset(values):
            extra = sorted(set(values) - c.names)
            raise ValueError(f"frame {c.frame.name}: unknown signal(s) {extra}; it has {sorted(c.names)}")
        _Q.pack_into(buf, 0, raw64)
        dlc = c.frame.dlc
        state = c.crc_seed
        table = _TABLE
        for i in range(1, dlc):
            state = table[state ^ buf[i]]
        buf[0] = state ^ XOR_OUT
        return dlc

    def encode(self, frame: str | FrameDef, counter: int, **values: Any) -> bytes:
        """Encode one frame; returns exactly dlc bytes. See `encode_into` for errors."""
        buf = bytearray(8)
        dlc = self.encode_into(buf, frame, counter, values)
        return bytes(buf[:dlc])

    def decode(self, arbitration_id: int, data: bytes | bytearray) -> Decoded:
        """Check and decode one received frame.

        :raises UnknownIdError, BadLengthError, CrcError, OutOfRangeError: (all FrameError)
        """
        c = self._by_id.get(arbitration_id)
        if c is None:
            raise UnknownIdError(f"unknown id 0x{arbitration_id:03x} ({len(data)} bytes)",
                                 arbitration_id=arbitration_id)
        f = c.frame
        n = len(data)
        if n != f.dlc:
            raise BadLengthError(f"{f.name} (0x{arbitration_id:03x}): length {n}, expected {f.dlc}",
                                 arbitration_id=arbitration_id, frame=f.name)
        state = c.crc_seed
        table = _TABLE
        for i in range(1, n):
            state = table[state ^ data[i]]
        if state ^ XOR_OUT != data[0]:
            raise CrcError(f"{f.name} (0x{arbitration_id:03x}): CRC 0x{data[0]:02x}, "
                           f"computed 0x{state ^ XOR_OUT:02x}", arbitration_id=arbitration_id, frame=f.name)
        raw64 = int.from_bytes(data, "little")
        values = {}
        for sig, name, start, mask, signed, length, kind, table, lo, hi in c.fields:
            raw = (raw64 >> start) & mask
            if signed and raw >> (length - 1):
                raw -= 1 << length
            if raw < lo or raw > hi:
                raise OutOfRangeError(f"{f.name} (0x{arbitration_id:03x}): {name} raw {raw} outside "
                                      f"[{lo}, {hi}]", arbitration_id=arbitration_id, frame=f.name)
            if kind == _INV:
                values[name] = raw / sig.inverse_scale
            elif kind == _INT:
                values[name] = raw
            elif kind == _ENUM:
                member = table.get(raw)
                if member is None:
                    raise OutOfRangeError(f"{f.name} (0x{arbitration_id:03x}): {name} raw {raw} is not a "
                                          f"{sig.enum.__name__}", arbitration_id=arbitration_id, frame=f.name)
                values[name] = member
            elif kind == _FLAGS:
                member = table.get(raw)
                if member is None:
                    if raw & ~_all_bits(sig.enum):
                        raise OutOfRangeError(f"{f.name} (0x{arbitration_id:03x}): {name} has undefined bits "
                                              f"0x{raw & ~_all_bits(sig.enum):x}",
                                              arbitration_id=arbitration_id, frame=f.name)
                    member = table[raw] = sig.enum(raw)
                values[name] = member
            else:
                values[name] = sig.to_physical(raw)
        return Decoded(f, arbitration_id, (raw64 >> 8) & 0xF, values, bytes(data))

    def load_pct(self, rate_hz_by_frame: Mapping[str, float], bitrate: int = 1_000_000) -> float:
        """Worst-case bus load (%) of the given frames at the given rates (Hz)."""
        by_dlc: dict[int, float] = {}
        for name, rate in rate_hz_by_frame.items():
            dlc = self._compiled(name).frame.dlc
            by_dlc[dlc] = by_dlc.get(dlc, 0.0) + rate
        return bus_load_pct(by_dlc, bitrate)


PROTOCOL = Protocol()


class AliveTracker:
    """Follows the 4-bit alive counter per frame id (E2E Profile 1 receiver state)."""

    __slots__ = ("_last",)

    def __init__(self) -> None:
        self._last: dict[int, int] = {}

    def update(self, arbitration_id: int, counter: int) -> int:
        """Record `counter`; return the step mod 16: 1 in sequence (also for the first
        frame), 0 repeated, k > 1 means k - 1 frames were lost (or a multiple of 16 more)."""
        last = self._last.get(arbitration_id)
        self._last[arbitration_id] = counter
        return 1 if last is None else (counter - last) & 0xF

    def check(self, decoded: Decoded) -> None:
        """Like `update`, but raise on anything but the next counter.

        :raises CounterJumpError: with `lost` = frames missed (15 for a repeated counter).
        """
        step = self.update(decoded.arbitration_id, decoded.counter)
        if step != 1:
            lost = (step - 1) & 0xF
            raise CounterJumpError(f"{decoded.frame.name} (0x{decoded.arbitration_id:03x}): counter "
                                   f"{decoded.counter}, {'repeated' if step == 0 else f'{lost} frame(s) lost'}",
                                   lost=lost, arbitration_id=decoded.arbitration_id, frame=decoded.frame.name)

    def reset(self) -> None:
        self._last.clear()


# --------------------------------------------------------------------------- quantization

_POS = POSITION.signal("y1_m")
_VOLT = VOLTAGE_CMD.signal("voltage_v")
POSITION_RESOLUTION_M = _POS.scale
VOLTAGE_RESOLUTION_V = _VOLT.scale
POSITION_MAX_M = _POS.raw_max / _POS.inverse_scale
VOLTAGE_MAX_V = _VOLT.raw_max / _VOLT.inverse_scale


def quantize_position_m(value: float) -> float:
    """Position as the controller receives it: round half to even to 1 um, saturated to
    +-8.388607 m. Equals decode(encode(value)) bit for bit.
    :raises ValueError: for NaN."""
    return _POS.to_physical(_POS.to_raw(value))


def quantize_voltage_v(value: float) -> float:
    """Voltage as the drive receives it: round half to even to 1 mV, saturated to
    +-32.767 V. Equals decode(encode(value)) bit for bit.
    :raises ValueError: for NaN."""
    return _VOLT.to_physical(_VOLT.to_raw(value))


_ARRAY_LIMITS = {s.name: (np.float64(s.raw_min), np.float64(s.raw_max)) for s in (_POS, _VOLT)}


def _quantize_array(sig: Signal, arr: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    inv = sig.inverse_scale
    if out is None:
        out = np.empty_like(arr, dtype=np.float64)
    lo, hi = _ARRAY_LIMITS[sig.name]
    np.multiply(arr, inv, out=out)
    np.rint(out, out=out)  # round half to even, as Python's round()
    np.minimum(out, hi, out=out)
    np.maximum(out, lo, out=out)
    np.divide(out, inv, out=out)
    np.add(out, 0.0, out=out)  # -0.0 -> +0.0, as the integer codec gives
    return out


def quantize_positions(arr: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Vectorised `quantize_position_m` (m). With `out` (float64, same shape) it allocates
    nothing; `out` may be `arr` itself. NaN stays NaN (the codec would refuse it)."""
    return _quantize_array(_POS, arr, out)


def quantize_voltages(arr: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Vectorised `quantize_voltage_v` (V); same contract as `quantize_positions`."""
    return _quantize_array(_VOLT, arr, out)


# --------------------------------------------------------------------------- bus timing


def frame_bits(dlc: int, extended: bool = False, *, interframe: bool = True) -> int:
    """Worst-case bits a classic CAN data frame occupies on the bus, stuff bits included.

    Davis, Burns, Bril, Lukkien (2007), "CAN schedulability analysis: refuted, revisited
    and revised", eq. (3): 8n + g + 13 + floor((g + 8n - 1) / 4), g = 34 (11-bit id) or
    54 (29-bit id); the 13 includes the 3-bit interframe space. With interframe=False
    this is the formula 8n + 44 + floor((34 + 8n - 1)/4) for 11-bit ids.
    dlc 8, 11-bit: 135 (132 without interframe); dlc 0: 55 (52).
    :raises ValueError: for dlc outside 0..8.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc {dlc}: classic CAN allows 0..8")
    g = 54 if extended else 34
    bits = 8 * dlc + g + 13 + (g + 8 * dlc - 1) // 4
    return bits if interframe else bits - 3


def frame_time_s(dlc: int, bitrate: int = 1_000_000, extended: bool = False) -> float:
    """Worst-case transmission time of one frame (s) at `bitrate` (bit/s), interframe included."""
    return frame_bits(dlc, extended) / bitrate


def bus_load_pct(frames_per_s_by_dlc: Mapping[int, float], bitrate: int = 1_000_000,
                 extended: bool = False) -> float:
    """Worst-case bus load (%) of frames given as {dlc: frames per second}."""
    return 100.0 * sum(rate * frame_bits(dlc, extended) for dlc, rate in frames_per_s_by_dlc.items()) / bitrate


# --------------------------------------------------------------------------- DBC


def _num(x: float) -> str:
    return format(x, ".12g")


def _dbc_signal_lines(sig: Signal, receiver: str) -> Iterable[str]:
    if sig.enum is not None and issubclass(sig.enum, enum.IntFlag):
        for m in sig.enum:
            bit = int(m).bit_length() - 1
            yield f' SG_ {sig.name}_{m.name.lower()} : {sig.start + bit}|1@1+ (1,0) [0|1] "" {receiver}'
        return
    sign = "-" if sig.signed else "+"
    lo = sig.raw_min * sig.scale + sig.offset
    hi = sig.raw_max * sig.scale + sig.offset
    yield (f' SG_ {sig.name} : {sig.start}|{sig.length}@1{sign} ({_num(sig.scale)},{_num(sig.offset)}) '
           f'[{_num(lo)}|{_num(hi)}] "{sig.unit}" {receiver}')


def to_dbc(protocol: Protocol = PROTOCOL) -> str:
    """The DBC text of every frame, generated from the declarations (`dsmc.dbc`)."""
    nodes = {"drive": "DRIVE", "controller": "CONTROLLER"}
    out = ['VERSION ""', "", "NS_ :", "\tCM_", "\tVAL_", "", "BS_:", "",
           "BU_: DRIVE CONTROLLER", ""]
    comments, values = [], []
    for f in FRAMES.values():
        aid = protocol.arbitration_id(f)
        sender = nodes[f.sender]
        receiver = nodes["controller" if f.sender == "drive" else "drive"]
        out.append(f"BO_ {aid} {f.dbc_name}: {f.dlc} {sender}")
        for sig in f.e2e_signals + f.signals:
            out.extend(_dbc_signal_lines(sig, receiver))
        out.append("")
        comments.append(f'CM_ BO_ {aid} "{f.comment}; cycle {f.cycle}";')
        for sig in f.e2e_signals + f.signals:
            if sig.comment and not (sig.enum is not None and issubclass(sig.enum, enum.IntFlag)):
                comments.append(f'CM_ SG_ {aid} {sig.name} "{sig.comment}";')
            if sig.enum is not None and issubclass(sig.enum, enum.IntFlag):
                for m in sig.enum:
                    comments.append(f'CM_ SG_ {aid} {sig.name}_{m.name.lower()} "{sig.comment}: {m.name}";')
            elif sig.enum is not None:
                pairs = " ".join(f'{int(m)} "{m.name}"' for m in sig.enum)
                values.append(f"VAL_ {aid} {sig.name} {pairs} ;")
    out.extend(comments)
    out.append("")
    out.extend(values)
    out.append("")
    return "\n".join(out)


def dbc_values(decoded: Decoded) -> dict[str, float]:
    """`decoded` flattened the way the DBC names its signals (flag bits as 0/1 signals,
    enums as ints, crc and counter included): what cantools' decode returns."""
    out: dict[str, float] = {"crc": decoded.data[0], "counter": decoded.counter}
    for sig in decoded.frame.signals:
        v = decoded.values[sig.name]
        if sig.enum is not None and issubclass(sig.enum, enum.IntFlag):
            for m in sig.enum:
                out[f"{sig.name}_{m.name.lower()}"] = 1 if int(v) & int(m) else 0
        else:
            out[sig.name] = int(v) if sig.enum is not None else v
    return out


def frame_table(protocol: Protocol = PROTOCOL) -> str:
    """Markdown table of the frames (name, id, dlc, sender, layout)."""
    rows = ["| frame | id | dlc | sender | cycle | layout (bit:length) |", "|---|---|---|---|---|---|"]
    for f in FRAMES.values():
        layout = ", ".join(f"{s.name} {s.start}:{s.length}{'s' if s.signed else ''}"
                           + (f" x{_num(s.scale)} {s.unit}" if s.scale != 1.0 else "")
                           for s in f.e2e_signals + f.signals)
        rows.append(f"| {f.name} | 0x{protocol.arbitration_id(f):03X} | {f.dlc} | {f.sender} | {f.cycle} | {layout} |")
    return "\n".join(rows)


# --------------------------------------------------------------------------- bench


def bench(n: int = 20000) -> dict[str, float]:
    """Microseconds per operation of the codec on this machine (no assertions anywhere)."""
    p = PROTOCOL
    buf = bytearray(8)
    samples = {
        "position": {"y1_m": 0.012345, "y2_m": -0.5},
        "voltage_cmd": {"voltage_v": 3.3, "flags": VoltageFlags.ENABLE, "answers_counter": 3},
        "drive_status": {"flags": DriveFlags.ENABLED, "applied_voltage_v": 3.3, "rtt_us": 250},
        "drive_heartbeat": {"state": DriveState.RUNNING},
        "sync": {"sync_count": 7},
    }
    res: dict[str, float] = {}

    def timed(label: str, fn, *args) -> None:
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn(*args)
        res[label] = (time.perf_counter_ns() - t0) / n / 1e3

    timed("crc8_8_bytes", crc8, b"\x01\x02\x03\x04\x05\x06\x07\x08")
    for name, vals in samples.items():
        timed(f"encode_into_{name}", p.encode_into, buf, name, 5, vals)
        data = p.encode(name, 5, **vals)
        aid = p.arbitration_id(name)
        timed(f"decode_{name}", p.decode, aid, data)
    timed("quantize_position_m", quantize_position_m, 0.0123456789)
    arr = np.linspace(-1, 1, 2)
    out = np.empty(2)
    timed("quantize_positions_2", quantize_positions, arr, out)
    return res


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m firmware_py.protocol", description=__doc__.splitlines()[0])
    ap.add_argument("--dbc", action="store_true", help="print the DBC file generated from the declarations")
    ap.add_argument("--table", action="store_true", help="print the frame table (markdown)")
    ap.add_argument("--bench", action="store_true", help="print codec cost (us per op)")
    args = ap.parse_args(argv)
    if args.dbc:
        sys.stdout.write(to_dbc())
    if args.table:
        print(frame_table())
    if args.bench:
        for k, v in bench().items():
            print(f"{k:28s} {v:8.2f} us")
    if not (args.dbc or args.table or args.bench):
        ap.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
