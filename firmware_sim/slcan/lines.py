"""The SLCAN line codec: the ASCII lines of the LAWICEL protocol, pure and free of I/O.

- :class:`LineSplitter` cuts the host's byte stream into lines (CR, or leniently LF), across
  reads, and discards over-long lines;
- :func:`parse_line` turns one host line into a :class:`Command` (or ``None`` if malformed);
- :func:`format_frame` turns a frame from the CAN bus into the line the adapter sends the host.

What a command does, and which reply it gets, is :mod:`firmware_sim.slcan.device`'s business.
"""

from __future__ import annotations

import binascii
import enum
from dataclasses import dataclass
from typing import Any

import can

CR = b"\r"
BEL = b"\x07"
#: Longest line kept, without its terminator. The longest valid command is an extended data
#: frame, ``T`` + 8 id + 1 dlc + 16 data = 26 bytes; anything past this cap is discarded up to
#: the next terminator and answered with a single BEL.
MAX_LINE_LENGTH = 64

_HEX = b"0123456789ABCDEFabcdef"
_DIGITS = frozenset(b"012345678")  # a classic CAN DLC, and an Sn index
_TIMESTAMP_WRAP_MS = 60_000


class Kind(enum.Enum):
    """What a host line asks for."""

    EMPTY = ""  # a bare terminator: ignored silently
    OPEN = "O"
    LISTEN = "L"
    CLOSE = "C"
    BITRATE = "S"
    BTR = "s"
    VERSION = "V"
    SERIAL = "N"
    STATUS = "F"
    TIMESTAMP = "Z"
    FRAME = "tTrR"


@dataclass(frozen=True, slots=True)
class Frame:
    """A classic CAN frame as SLCAN carries it."""

    arbitration_id: int
    is_extended_id: bool = False
    is_remote_frame: bool = False
    dlc: int = 0
    data: bytes = b""

    def to_message(self, timestamp: float, channel: Any = None) -> can.Message:
        return can.Message(
            timestamp=timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            dlc=self.dlc,
            data=None if self.is_remote_frame else self.data,
            channel=channel,
            check=True,
        )


@dataclass(frozen=True, slots=True)
class Command:
    """One parsed host line. ``value`` is the Sn index, the BTR register pair (BTR0 << 8 |
    BTR1) or the Z flag (0/1); ``frame`` is set for ``Kind.FRAME``."""

    kind: Kind
    value: int = 0
    frame: Frame | None = None


def _hex(field: bytes) -> int | None:
    """The value of a non-empty, strictly hexadecimal field, else None. (``int(x, 16)``
    alone would accept ``" 1"``, ``"+1"`` and ``"1_0"``.)"""
    if not field or field.translate(None, _HEX):  # translate() leaves the non-hex bytes
        return None
    return int(field, 16)


def _parse_frame(line: bytes) -> Frame | None:
    letter = line[:1]
    extended = letter in (b"T", b"R")
    remote = letter in (b"r", b"R")
    id_len = 8 if extended else 3
    head = 1 + id_len + 1  # letter, id, dlc
    if len(line) < head:
        return None
    can_id = _hex(line[1 : 1 + id_len])
    if can_id is None or can_id > (0x1FFF_FFFF if extended else 0x7FF):
        return None
    dlc_char = line[head - 1]
    if dlc_char not in _DIGITS:
        return None
    dlc = dlc_char - 0x30
    if remote:
        if len(line) != head:
            return None
        return Frame(can_id, extended, True, dlc, b"")
    payload = line[head:]
    if len(payload) != 2 * dlc or (dlc and _hex(payload) is None):
        return None
    return Frame(can_id, extended, False, dlc, binascii.unhexlify(payload))


_SIMPLE = {b"O": Kind.OPEN, b"L": Kind.LISTEN, b"C": Kind.CLOSE, b"V": Kind.VERSION}
_SIMPLE |= {b"N": Kind.SERIAL, b"F": Kind.STATUS, b"": Kind.EMPTY}


def parse_line(line: bytes) -> Command | None:
    """Parse one host line (without its terminator). Return ``None`` for anything unknown or
    malformed: bad hex, wrong length, DLC > 8, an id out of range. Never raises."""
    simple = _SIMPLE.get(line)
    if simple is not None:
        return Command(simple)
    letter = line[:1]
    if letter in (b"t", b"T", b"r", b"R"):
        frame = _parse_frame(line)
        return None if frame is None else Command(Kind.FRAME, frame=frame)
    if letter == b"S" and len(line) == 2 and line[1] in _DIGITS:
        return Command(Kind.BITRATE, line[1] - 0x30)
    if letter == b"s" and len(line) == 5:
        btr = _hex(line[1:])
        return None if btr is None else Command(Kind.BTR, btr)
    if line in (b"Z0", b"Z1"):
        return Command(Kind.TIMESTAMP, line[1] - 0x30)
    return None


def format_frame(frame: can.Message | Frame, timestamp_ms: int | None = None) -> bytes:
    """The SLCAN line (with its CR) the adapter sends the host for a frame received from the
    CAN bus: ``tiiildd..`` / ``Tiiiiiiiildd..`` / ``riiil`` / ``Riiiiiiiil``, then a 4-hex-digit
    millisecond timestamp if ``timestamp_ms`` is given.

    :raises ValueError: for frames SLCAN (CAN 2.0) cannot carry: FD or error frames, an id out
        of range, a DLC above 8.
    """
    if isinstance(frame, can.Message):
        if frame.is_fd or frame.is_error_frame:
            raise ValueError(f"SLCAN carries classic CAN 2.0 data/remote frames only, got {frame}")
        data = bytes(frame.data) if not frame.is_remote_frame else b""
    else:
        data = frame.data
    can_id, dlc = frame.arbitration_id, frame.dlc
    limit = 0x1FFF_FFFF if frame.is_extended_id else 0x7FF
    if not 0 <= can_id <= limit:
        raise ValueError(f"arbitration id {can_id:#x} out of range 0..{limit:#x}")
    if not 0 <= dlc <= 8 or (not frame.is_remote_frame and len(data) != dlc):
        raise ValueError(f"DLC must be 0..8 and match the data length, got {dlc}, {len(data)}")
    if frame.is_extended_id:
        head = b"%s%08X%d" % (b"R" if frame.is_remote_frame else b"T", can_id, dlc)
    else:
        head = b"%s%03X%d" % (b"r" if frame.is_remote_frame else b"t", can_id, dlc)
    tail = CR if timestamp_ms is None else b"%04X\r" % (timestamp_ms % _TIMESTAMP_WRAP_MS)
    return head + binascii.hexlify(data).upper() + tail


class LineSplitter:
    """Cuts a byte stream into lines at CR (and, leniently, LF), keeping partial lines across
    ``feed`` calls. A line longer than ``max_length`` is discarded up to its terminator and
    reported once as ``None`` (the adapter answers it with BEL)."""

    def __init__(self, max_length: int = MAX_LINE_LENGTH) -> None:
        if max_length < 1:
            raise ValueError(f"max_length must be >= 1, got {max_length}")
        self.max_length = max_length
        self._buf = bytearray()
        self._discarding = False
        self.overlong_lines = 0
        self.discarded_bytes = 0

    def feed(self, data: bytes) -> list[bytes | None]:
        out: list[bytes | None] = []
        pos, end_of_data = 0, len(data)
        while pos < end_of_data:  # bounded: pos strictly increases
            cr, lf = data.find(b"\r", pos), data.find(b"\n", pos)
            end = min(cr, lf) if cr >= 0 and lf >= 0 else max(cr, lf)
            chunk = data[pos:] if end < 0 else data[pos:end]
            if not self._discarding:
                self._buf += chunk
                if len(self._buf) > self.max_length:
                    self._discarding = True
                    self.discarded_bytes += len(self._buf)
                    self._buf.clear()
            else:
                self.discarded_bytes += len(chunk)
            if end < 0:
                break
            if self._discarding:
                self._discarding = False
                self.overlong_lines += 1
                out.append(None)
            else:
                out.append(bytes(self._buf))
                self._buf.clear()
            pos = end + 1
        return out

    @property
    def pending(self) -> int:
        """Bytes of the unfinished line kept so far (0 while discarding)."""
        return len(self._buf)
