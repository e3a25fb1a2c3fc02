"""AUTOSAR E2E Profile 1 (variant 1A) for the 8-byte HiL frames: protect and the check.

The profile as the AUTOSAR E2E library specifies it (SWS E2E Library, E2E_P01Protect and
E2E_P01Check; the PRS E2E Protocol for the frame):

- byte 0 is the CRC: CRC-8 SAE J1850 (polynomial 0x1D) with start value 0x00 and no final
  XOR (the library's ``Crc_CalculateCRC8`` chained as the profile does it), over the 16-bit
  data ID as the data ID mode says, then bytes 1..7 (every byte but the CRC);
- the low nibble of byte 1 is the counter, 0..14, +1 mod 15 per frame (15 is invalid);
- data ID modes: BOTH (low byte, then high byte, in every CRC), ALT (low byte with even
  counters, high byte with odd ones), LOW (the low byte only), NIBBLE (low byte and 0x00 in
  the CRC, the high byte's low nibble sent in bits 12..15);
- the receiver's state machine (:class:`P01Receiver`): OK, OKSOMELOST, WRONGSEQUENCE
  against the allowed counter jump (MaxDeltaCounter, which grows by one per check without an
  accepted frame), REPEATED, WRONGCRC, NONEWDATA, INITIAL for the first frame and SYNC while
  the receiver resynchronises (SyncCounterInit frames after a jump beyond the allowed one,
  or after more than MaxNoNewOrRepeatedData checks without new data).

Each protected message's profile, data ID and check parameters are attributes of it in
``hil/ecoacc.dbc`` (:func:`config_from_dbc`). ``templates/ecoacc_e2e.c.j2`` is the same
algorithm in C, rendered with these constants and the DBC's parameters; tests/test_hil_e2e.py
checks both against each other and against the ``autosar-e2e`` package on the same frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, StrEnum

from ..errors import EcoAccError

CRC8_POLY = 0x1D
#: CRC-8 SAE J1850 as the AUTOSAR CRC library defines it (``Crc_CalculateCRC8``)
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
#: ... and as E2E Profile 1 uses it: start value 0x00, no final XOR
P01_CRC_START = 0x00
P01_CRC_XOR_OUT = 0x00
P01_MAX_COUNTER = 14
P01_COUNTER_MODULO = P01_MAX_COUNTER + 1
P01_FRAME_BYTES = 8
#: variant 1A: CRC in byte 0, counter in bits 8..11, the NIBBLE mode's nibble in bits 12..15
P01_CRC_OFFSET_BITS = 0
P01_COUNTER_OFFSET_BITS = 8
P01_DATA_ID_NIBBLE_OFFSET_BITS = 12
#: E2E_E_INPUTERR_WRONG: what E2E_P01Check returns for a counter above 14
E2E_E_OK = 0x00
E2E_E_INPUTERR_WRONG = 0x17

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


class DataIdMode(IntEnum):
    """E2E_P01DataIDMode (the C values)."""

    BOTH = 0
    ALT = 1
    LOW = 2
    NIBBLE = 3


class P01Status(IntEnum):
    """E2E_P01CheckStatusType (the C values)."""

    OK = 0x00
    NONEWDATA = 0x01
    WRONGCRC = 0x02
    SYNC = 0x03
    INITIAL = 0x04
    REPEATED = 0x05
    OKSOMELOST = 0x06
    WRONGSEQUENCE = 0x07


#: the statuses whose data the receivers use (Python's and the C's): the profile's status
#: mapping as it was before R4.2 (E2E_P01MapStatusToSM with profileBehavior FALSE): INITIAL
#: counts as OK, SYNC as a wrong sequence (the data of a resynchronising sender is not used yet)
USABLE_STATUSES = (P01Status.OK, P01Status.OKSOMELOST, P01Status.INITIAL)


@dataclass(frozen=True)
class P01Config:
    """E2E_P01ConfigType of one message (data length 64 bits, offsets of variant 1A)."""

    data_id: int
    data_id_mode: DataIdMode = DataIdMode.BOTH
    max_delta_counter_init: int = 1
    max_no_new_or_repeated_data: int = 2
    sync_counter_init: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.data_id <= 0xFFFF:
            raise EcoAccError(f"E2E data ID {self.data_id} is not a 16-bit value")
        for name in ("max_delta_counter_init", "max_no_new_or_repeated_data", "sync_counter_init"):
            if not 0 <= getattr(self, name) <= P01_MAX_COUNTER:
                raise EcoAccError(f"E2E {name} {getattr(self, name)} is outside 0..14")


def crc8_update(data: bytes, crc: int) -> int:
    """The CRC-8 SAE J1850 register after ``data`` from ``crc`` (no initial value, no XOR)."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 as the AUTOSAR CRC library computes it (initial value, final XOR)."""
    return crc8_update(data, CRC8_INIT) ^ CRC8_XOR_OUT


def counter_of(frame: bytes) -> int:
    return frame[P01_COUNTER_OFFSET_BITS // 8] & 0x0F


def frame_crc(config: P01Config, frame: bytes) -> int:
    """The Profile 1 CRC of an 8-byte frame: data ID as ``config`` says, bytes 1..7."""
    low, high = config.data_id & 0xFF, (config.data_id >> 8) & 0xFF
    mode = config.data_id_mode
    if mode is DataIdMode.BOTH:
        id_bytes = bytes([low, high])
    elif mode is DataIdMode.LOW:
        id_bytes = bytes([low])
    elif mode is DataIdMode.ALT:
        id_bytes = bytes([low if counter_of(frame) % 2 == 0 else high])
    else:  # NIBBLE
        id_bytes = bytes([low, 0x00])
    crc = crc8_update(id_bytes, P01_CRC_START)
    crc = crc8_update(bytes(frame[1:P01_FRAME_BYTES]), crc)
    return crc ^ P01_CRC_XOR_OUT


def protect(config: P01Config, payload: bytes, counter: int) -> bytes:
    """``payload`` with ``counter`` (0..14) in byte 1's low nibble, the NIBBLE mode's data ID
    nibble, and the CRC in byte 0 (E2E_P01Protect, the sender's counter given)."""
    if len(payload) != P01_FRAME_BYTES:
        raise EcoAccError(f"E2E Profile 1 protects {P01_FRAME_BYTES}-byte frames")
    if not 0 <= counter <= P01_MAX_COUNTER:
        raise EcoAccError(f"E2E Profile 1 counter {counter} is outside 0..14")
    frame = bytearray(payload)
    frame[1] = (frame[1] & 0xF0) | counter
    if config.data_id_mode is DataIdMode.NIBBLE:
        frame[1] = (frame[1] & 0x0F) | (((config.data_id >> 8) & 0x0F) << 4)
    frame[0] = frame_crc(config, bytes(frame))
    return bytes(frame)


@dataclass
class P01Receiver:
    """E2E_P01CheckStateType and E2E_P01Check, step for step as the C does it."""

    config: P01Config
    last_valid_counter: int = 0
    max_delta_counter: int = 0
    wait_for_first_data: bool = True
    lost_data: int = 0
    status: P01Status = P01Status.NONEWDATA
    sync_counter: int = 0
    no_new_or_repeated_data_counter: int = 0

    def reset(self) -> None:
        """E2E_P01CheckInit."""
        self.last_valid_counter = self.max_delta_counter = self.lost_data = 0
        self.wait_for_first_data = True
        self.status = P01Status.NONEWDATA
        self.sync_counter = self.no_new_or_repeated_data_counter = 0

    def check(self, frame: bytes | None) -> int:
        """One check: ``frame`` (8 bytes) received, or None: no new data since the last.

        Returns E2E_E_OK, with the result in :attr:`status`, or E2E_E_INPUTERR_WRONG for a
        counter of 15 or a state out of range (the status is left as it was)."""
        if max(self.max_delta_counter, self.last_valid_counter) > P01_MAX_COUNTER:
            return E2E_E_INPUTERR_WRONG
        self.max_delta_counter = min(self.max_delta_counter + 1, P01_MAX_COUNTER)
        if frame is None:
            self.no_new_or_repeated_data_counter = min(
                self.no_new_or_repeated_data_counter + 1, P01_MAX_COUNTER
            )
            self.status = P01Status.NONEWDATA
            return E2E_E_OK
        counter = counter_of(frame)
        if counter > P01_MAX_COUNTER:
            return E2E_E_INPUTERR_WRONG
        nibble_ok = self.config.data_id_mode is not DataIdMode.NIBBLE or (
            frame[1] >> 4 == (self.config.data_id >> 8) & 0x0F
        )
        if frame[0] != frame_crc(self.config, frame) or not nibble_ok:
            self.status = P01Status.WRONGCRC
            return E2E_E_OK
        self._check_counter(counter)
        return E2E_E_OK

    def _check_counter(self, counter: int) -> None:
        c = self.config
        if self.wait_for_first_data:
            self.wait_for_first_data = False
            self.max_delta_counter = c.max_delta_counter_init
            self.last_valid_counter = counter
            self.status = P01Status.INITIAL
            return
        delta = (counter - self.last_valid_counter) % P01_COUNTER_MODULO
        if delta > self.max_delta_counter:
            self.no_new_or_repeated_data_counter = 0
            self.sync_counter = c.sync_counter_init
            if self.sync_counter > 0:
                self.max_delta_counter = c.max_delta_counter_init
                self.last_valid_counter = counter
            self.status = P01Status.WRONGSEQUENCE
        elif delta == 0:
            self.no_new_or_repeated_data_counter = min(
                self.no_new_or_repeated_data_counter + 1, P01_MAX_COUNTER
            )
            self.status = P01Status.REPEATED
        else:
            self.max_delta_counter = c.max_delta_counter_init
            self.last_valid_counter = counter
            self.lost_data = delta - 1
            if self._synchronising():
                self.status = P01Status.SYNC
            else:
                self.status = P01Status.OK if delta == 1 else P01Status.OKSOMELOST

    def _synchronising(self) -> bool:
        """Whether the receiver is (still, or again) resynchronising on the sender."""
        sync = True
        if self.no_new_or_repeated_data_counter <= self.config.max_no_new_or_repeated_data:
            if self.sync_counter > 0:
                self.sync_counter -= 1
            else:
                sync = False
        else:
            self.sync_counter = self.config.sync_counter_init
        self.no_new_or_repeated_data_counter = 0
        return sync


class Verdict(StrEnum):
    """What a receiver makes of one frame (the ECU's and the plant's counters)."""

    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"
    INITIAL = "initial"
    SYNC = "sync"
    BAD_CRC = "bad_crc"
    INVALID_COUNTER = "invalid_counter"
    REPEATED = "repeated_counter"
    WRONG_SEQUENCE = "skipped_counter"  # the counter jumped beyond the allowed delta
    WRONG_LENGTH = "wrong_length"

    @property
    def usable(self) -> bool:
        """Whether the frame's data is used (its status is one of :data:`USABLE_STATUSES`)."""
        return self in _USABLE_VERDICTS


_VERDICTS = {
    P01Status.OK: Verdict.OK,
    P01Status.OKSOMELOST: Verdict.OK_SOME_LOST,
    P01Status.INITIAL: Verdict.INITIAL,
    P01Status.SYNC: Verdict.SYNC,
    P01Status.WRONGCRC: Verdict.BAD_CRC,
    P01Status.REPEATED: Verdict.REPEATED,
    P01Status.WRONGSEQUENCE: Verdict.WRONG_SEQUENCE,
}
_USABLE_VERDICTS = frozenset(_VERDICTS[s] for s in USABLE_STATUSES)


class E2EReceiver:
    """A frame receiver of one message: the length, then E2E_P01Check on the frame."""

    def __init__(self, config: P01Config) -> None:
        self.config = config
        self.state = P01Receiver(config)

    @property
    def lost_data(self) -> int:
        return self.state.lost_data

    def check(self, payload: bytes) -> Verdict:
        if len(payload) != P01_FRAME_BYTES:
            return Verdict.WRONG_LENGTH
        if self.state.check(bytes(payload)) != E2E_E_OK:
            return Verdict.INVALID_COUNTER
        return _VERDICTS[self.state.status]

    def reset(self) -> None:
        self.state.reset()


#: DBC message attributes -> P01Config fields
DBC_ATTRIBUTES = {
    "E2EDataID": "data_id",
    "E2EDataIDMode": "data_id_mode",
    "E2EMaxDeltaCounterInit": "max_delta_counter_init",
    "E2EMaxNoNewOrRepeatedData": "max_no_new_or_repeated_data",
    "E2ESyncCounterInit": "sync_counter_init",
}


def config_from_dbc(message, where: str) -> P01Config:
    """The E2E configuration a cantools DBC message declares (E2EProfile "P01" and the
    E2E* attributes, their defaults from BA_DEF_DEF_), checked against variant 1A."""
    dbc = message.dbc
    attributes = dict(dbc.attributes) if dbc is not None else {}
    profile = attributes.get("E2EProfile")
    if profile is None or profile.value != "P01":
        found = None if profile is None else profile.value
        raise EcoAccError(
            f"{where}: message {message.name} declares E2EProfile {found!r}, not 'P01'"
        )
    values: dict[str, int] = {}
    for attribute, field in DBC_ATTRIBUTES.items():
        if attribute not in attributes:
            raise EcoAccError(f"{where}: message {message.name} has no {attribute} attribute")
        value = attributes[attribute].value
        if attribute == "E2EDataIDMode":
            choices = list(attributes[attribute].definition.choices)
            value = choices[value] if isinstance(value, int) else value
            if value not in DataIdMode.__members__:
                raise EcoAccError(f"{where}: {message.name}: unknown E2EDataIDMode {value!r}")
            value = DataIdMode[value]
        values[field] = value
    if message.length != P01_FRAME_BYTES:
        raise EcoAccError(f"{where}: {message.name} is not an 8-byte frame")
    layout = {s.name: (s.start, s.length) for s in message.signals}
    if layout.get("Crc") != (P01_CRC_OFFSET_BITS, 8) or layout.get("AliveCounter") != (
        P01_COUNTER_OFFSET_BITS,
        4,
    ):
        raise EcoAccError(
            f"{where}: {message.name}: E2E Profile 1 variant 1A needs Crc at bits 0..7 and "
            "AliveCounter at bits 8..11"
        )
    config = P01Config(**values)  # type: ignore[arg-type]
    if config.data_id_mode is DataIdMode.NIBBLE and any(
        s.start < P01_DATA_ID_NIBBLE_OFFSET_BITS + 4 and s.start + s.length > 12
        for s in message.signals
    ):
        raise EcoAccError(f"{where}: {message.name}: the NIBBLE mode needs bits 12..15 free")
    return config
