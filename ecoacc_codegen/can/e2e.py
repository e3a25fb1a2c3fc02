"""End-to-end protection of the CAN frames (AUTOSAR E2E profile 1 style).

Byte 0 of every protected frame is a CRC-8 SAE J1850 (polynomial 0x1D, initial
value 0xFF, final XOR 0xFF) over the frame's 16-bit data ID (low byte first)
and bytes 1..7; the low nibble of byte 1 is a 4-bit alive counter, +1 mod 16 per
frame. The receiver drops a frame whose CRC does not match, and one whose counter
repeats the last accepted one or skips ahead (it then resynchronises on it, so
the next consecutive frame is accepted again). The C side (templates/ecoacc_e2e.c.j2)
is checked against the same test vectors (tests/test_hil_e2e.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
COUNTER_MODULO = 16

#: AUTOSAR SWS CRC Library, CRC-8 SAE J1850 check values (data, CRC)
CRC8_TEST_VECTORS = (
    (bytes([0x00, 0x00, 0x00, 0x00]), 0x59),
    (bytes([0xF2, 0x01, 0x83]), 0x37),
    (bytes([0x0F, 0xAA, 0x00, 0x55]), 0x79),
    (bytes([0x00, 0xFF, 0x55, 0x11]), 0xB8),
    (bytes([0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF]), 0xCB),
    (bytes([0x92, 0x6B, 0x55]), 0x8C),
    (bytes([0xFF, 0xFF, 0xFF, 0xFF]), 0x74),
)


def crc8_sae_j1850(data: bytes, crc: int = CRC8_INIT) -> int:
    """CRC-8 SAE J1850 of ``data`` (bitwise; the C side uses the same loop)."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ CRC8_XOR_OUT


def frame_crc(data_id: int, payload: bytes) -> int:
    """The CRC of a frame: over the data ID (low byte first) and payload bytes 1..7."""
    return crc8_sae_j1850(bytes([data_id & 0xFF, (data_id >> 8) & 0xFF]) + bytes(payload[1:]))


def protect(data_id: int, payload: bytes, counter: int) -> bytes:
    """``payload`` with the alive counter in byte 1's low nibble and the CRC in byte 0."""
    frame = bytearray(payload)
    frame[1] = (frame[1] & 0xF0) | (counter % COUNTER_MODULO)
    frame[0] = frame_crc(data_id, bytes(frame))
    return bytes(frame)


class Verdict(StrEnum):
    OK = "ok"
    BAD_CRC = "bad_crc"
    REPEATED = "repeated_counter"
    SKIPPED = "skipped_counter"
    WRONG_LENGTH = "wrong_length"


@dataclass
class E2EReceiver:
    """The receiver's check of one data ID: CRC, then the counter against the last one."""

    data_id: int
    length: int = 8
    last_counter: int | None = None

    def check(self, payload: bytes) -> Verdict:
        if len(payload) != self.length:
            return Verdict.WRONG_LENGTH
        if payload[0] != frame_crc(self.data_id, payload):
            return Verdict.BAD_CRC
        counter = payload[1] & 0x0F
        previous, self.last_counter = self.last_counter, counter
        if previous is None or counter == (previous + 1) % COUNTER_MODULO:
            return Verdict.OK
        return Verdict.REPEATED if counter == previous else Verdict.SKIPPED

    def reset(self) -> None:
        self.last_counter = None
