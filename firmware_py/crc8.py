"""CRC-8 SAE J1850, the checksum of AUTOSAR's CRC library (Crc_CalculateCRC8).

Parameters: width 8, poly 0x1D, init 0xFF, no reflection, final xor 0xFF;
check value CRC("123456789") = 0x4B (AUTOSAR SWS CRC Library, SAE J1850 table).
Table-driven so one byte costs one lookup and one xor in pure Python.
"""
from __future__ import annotations

POLY = 0x1D
INIT = 0xFF
XOR_OUT = 0xFF
CHECK = 0x4B  # CRC of b"123456789"


def _make_table(poly: int) -> bytes:
    table = bytearray(256)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return bytes(table)


TABLE = _make_table(POLY)


def crc8_update(state: int, data: bytes | bytearray | memoryview) -> int:
    """Feed bytes into a raw CRC register (before the final xor) and return the new register.

    Chaining `crc8_update` calls over pieces equals one call over their concatenation,
    which is how the E2E data ID is prefixed without copying the payload.
    """
    table = TABLE
    for b in data:
        state = table[state ^ b]
    return state


def crc8(data: bytes | bytearray | memoryview, init: int = INIT) -> int:
    """CRC-8 SAE J1850 of `data` (0..255). `init` is the register start value."""
    return crc8_update(init, data) ^ XOR_OUT
