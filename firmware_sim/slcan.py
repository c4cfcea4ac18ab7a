"""An emulated LAWICEL/SLCAN USB-CAN adapter on the master side of a pty.

The emulator (the device firmware under test) sees the adapter as a python-can bus,
:class:`SlcanPtyBus`: ``send()`` puts a frame "on the CAN wire", which the adapter forwards to
the host as an SLCAN line; frames the host transmits arrive through ``recv()``. The host (the
HIL controller) opens the pty's slave path with python-can's own ``slcan`` interface::

    device = SlcanPtyBus()                      # in the emulator process
    host = can.Bus(interface="slcan", channel=device.slave_path, sleep_after_open=0)

The byte-level pieces are pure and free of I/O so that they can be fuzzed without a pty:

- :class:`LineSplitter` cuts the host's byte stream into lines (CR, or leniently LF),
  across reads, and discards over-long lines;
- :func:`parse_line` turns one line into a :class:`Command` (or ``None`` if malformed);
- :class:`SlcanDevice` is the adapter's state machine (open / listen-only / closed, bitrate,
  timestamps, status flags): it answers each line and formats forwarded frames.

See ``docs/slcan.md`` for the command set, the replies and the python-can behaviours.
"""

from __future__ import annotations

import collections
import enum
import errno
import logging
import os
import queue
import random
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import can

__all__ = [
    "BEL",
    "BITRATES",
    "CR",
    "GARBLE_KINDS",
    "MAX_LINE_LENGTH",
    "Command",
    "Frame",
    "Kind",
    "LineSplitter",
    "Reply",
    "SlcanDevice",
    "SlcanPtyBus",
    "format_frame",
    "garble_line",
    "parse_line",
]

LOG = logging.getLogger(__name__)

CR = b"\r"
BEL = b"\x07"
#: Longest line kept, without its terminator. The longest valid command is an extended data
#: frame, ``T`` + 8 id + 1 dlc + 16 data = 26 bytes; anything past this cap is discarded up to
#: the next terminator and answered with a single BEL.
MAX_LINE_LENGTH = 64
#: ``Sn`` index -> bit/s, as in the LAWICEL CANUSB manual.
BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)

_HEX = frozenset(b"0123456789ABCDEFabcdef")
_DIGITS = frozenset(b"012345678")  # a classic CAN DLC, and an Sn index
_TIMESTAMP_WRAP_MS = 60_000

# F status flag bits (LAWICEL CANUSB manual, "F" command).
FLAG_RX_FIFO_FULL = 0x01  # CAN -> host queue full: our send() path overflowed
FLAG_TX_FIFO_FULL = 0x02  # host -> CAN queue full: our recv() queue overflowed
FLAG_DATA_OVERRUN = 0x08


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


class Reply(NamedTuple):
    """What the adapter answers to one line, and the frame it puts on the CAN wire, if any."""

    data: bytes
    frame: Frame | None
    ok: bool


def _hex(field: bytes) -> int | None:
    """The value of a non-empty, strictly hexadecimal field, else None. (``int(x, 16)``
    alone would accept ``" 1"``, ``"+1"`` and ``"1_0"``.)"""
    if not field or not all(c in _HEX for c in field):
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
    return Frame(can_id, extended, False, dlc, bytes.fromhex(payload.decode("ascii")))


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
        head = f"{'R' if frame.is_remote_frame else 'T'}{can_id:08X}{dlc:d}"
    else:
        head = f"{'r' if frame.is_remote_frame else 't'}{can_id:03X}{dlc:d}"
    tail = "" if timestamp_ms is None else f"{timestamp_ms % _TIMESTAMP_WRAP_MS:04X}"
    return (head + data.hex().upper() + tail).encode("ascii") + CR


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


class SlcanDevice:
    """The adapter's state machine, without I/O.

    ``handle_line`` answers one host line as a LAWICEL adapter does: CR for a valid command,
    BEL for an unknown/malformed one or one not allowed in the current state, ``z``/``Z`` CR
    for a transmitted frame. ``forward`` formats a frame received from the CAN bus for the
    host, or returns None while the channel is closed.
    """

    def __init__(
        self,
        *,
        hardware_version: int = 10,
        software_version: int = 13,
        serial_number: str = "CRP1",
        timestamps: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, value in (("hardware", hardware_version), ("software", software_version)):
            if not 0 <= value <= 99:
                # python-can's get_version() decodes the two digits as decimal
                raise ValueError(f"{name}_version must be 0..99, got {value}")
        if len(serial_number) != 4 or not serial_number.isascii() or not serial_number.isalnum():
            raise ValueError(f"serial_number must be 4 ASCII letters/digits, got {serial_number!r}")
        self._version_reply = b"V%02d%02d\r" % (hardware_version, software_version)
        self._serial_reply = b"N" + serial_number.encode("ascii") + CR
        self._clock = clock
        self._t0 = clock()
        self.is_open = False
        self.listen_only = False
        self.bitrate_index: int | None = None
        self.btr: int | None = None
        self.timestamps = timestamps
        self.flags = 0

    @property
    def bitrate(self) -> int | None:
        """The CAN bitrate set with ``Sn`` (bit/s), None before any ``Sn`` or after ``sxxyy``."""
        return None if self.bitrate_index is None else BITRATES[self.bitrate_index]

    def raise_flags(self, bits: int) -> None:
        self.flags |= bits & 0xFF

    def handle_line(self, line: bytes | None) -> Reply:
        """Answer one line; ``None`` stands for an over-long line that was discarded."""
        cmd = None if line is None else parse_line(line)
        if cmd is None:
            return Reply(BEL, None, False)
        return self.apply(cmd)

    def apply(self, cmd: Command) -> Reply:
        kind = cmd.kind
        if kind is Kind.FRAME:
            if not self.is_open or self.listen_only or cmd.frame is None:
                return Reply(BEL, None, False)
            ack = b"Z\r" if cmd.frame.is_extended_id else b"z\r"
            return Reply(ack, cmd.frame, True)
        if kind is Kind.EMPTY:
            return Reply(b"", None, True)
        if kind in (Kind.OPEN, Kind.LISTEN):
            # python-can sends O twice when it sets a bitrate: a repeated O/L is accepted
            # (a real CANUSB answers BEL) and switches the mode.
            self.is_open, self.listen_only = True, kind is Kind.LISTEN
            return Reply(CR, None, True)
        if kind is Kind.CLOSE:
            self.is_open = self.listen_only = False
            return Reply(CR, None, True)
        if kind is Kind.VERSION:
            return Reply(self._version_reply, None, True)
        if kind is Kind.SERIAL:
            return Reply(self._serial_reply, None, True)
        if kind is Kind.STATUS:
            if not self.is_open:
                return Reply(BEL, None, False)
            flags, self.flags = self.flags, 0  # reading clears the flags
            return Reply(b"F%02X\r" % flags, None, True)
        # S, s and Z are only allowed while the channel is closed
        if self.is_open:
            return Reply(BEL, None, False)
        if kind is Kind.BITRATE:
            self.bitrate_index, self.btr = cmd.value, None
        elif kind is Kind.BTR:
            self.bitrate_index, self.btr = None, cmd.value
        else:
            self.timestamps = bool(cmd.value)
        return Reply(CR, None, True)

    def timestamp_ms(self) -> int:
        return int((self._clock() - self._t0) * 1000) % _TIMESTAMP_WRAP_MS

    def forward(self, frame: can.Message | Frame) -> bytes | None:
        """The line for the host for a frame seen on the CAN bus; None while closed (a
        listen-only channel still receives). Raises ValueError like :func:`format_frame`."""
        line = format_frame(frame, self.timestamp_ms() if self.timestamps else None)
        return line if self.is_open else None  # validated even while closed


_STAT_KEYS = (
    "bytes_in",  # bytes read from the host
    "lines_in",  # lines (including over-long and empty ones) from the host
    "frames_in",  # host frames put on the emulated CAN bus (returned by recv())
    "cr_replies",  # valid commands answered (CR, z, Z, V.., N.., F..)
    "bel_replies",  # lines answered with BEL
    "garbage_bytes",  # bytes of lines answered with BEL, over-long parts included
    "overlong_lines",
    "dropped_in",  # host frames lost because the recv() queue was full
    "frames_out",  # frames forwarded by send() and completely written to the host
    "dropped_closed",  # send() while the channel was closed, or queued when C arrived
    "dropped_out",  # send() while the adapter's FIFO to the host was full
    "dropped_replies",  # replies lost because the FIFO to the host was full
    "errors",  # unexpected exceptions in the I/O thread (logged, the loop goes on)
    "garbled_lines",  # frame lines garbled on purpose by set_line_noise()
)

#: How set_line_noise() garbles a frame line, one picked at random per garbled frame.
GARBLE_KINDS = (
    "digit",  # one data digit changed to another hex digit: parses, the crc must catch it
    "non_hex",  # an id digit replaced by "G"
    "truncated",  # the line cut after 3 characters
    "odd",  # one data digit missing
    "binary",  # one data digit replaced by the byte 0xFF (not ASCII)
    "noise_line",  # a line of noise ("x1Z") before the frame, which itself is intact
    "lost_cr",  # the terminator lost: the frame runs into the next line
)


def garble_line(line: bytes, kind: str, rng: random.Random) -> bytes:
    """``line`` (a frame line with its CR) garbled as ``kind`` (one of GARBLE_KINDS)."""
    body = bytearray(line[:-1])
    data_at = 5 if body[:1] in (b"t", b"r") else 10
    pos = rng.randrange(data_at, len(body)) if len(body) > data_at else len(body) - 1
    if kind == "digit":
        old = chr(body[pos])
        body[pos] = ord(rng.choice([c for c in "0123456789ABCDEF" if c != old.upper()]))
    elif kind == "non_hex":
        body[1] = ord("G")
    elif kind == "truncated":
        del body[3:]
    elif kind == "odd":
        del body[pos]
    elif kind == "binary":
        body[pos] = 0xFF
    elif kind == "noise_line":
        return b"x1Z" + CR + line
    elif kind == "lost_cr":
        return bytes(body)
    else:
        raise ValueError(f"unknown garble kind {kind!r}; one of {', '.join(GARBLE_KINDS)}")
    return bytes(body) + CR


class SlcanPtyBus(can.BusABC):
    """The DEVICE side of an SLCAN adapter: a pty whose slave a python-can ``slcan`` host
    opens, exposed to the emulator as a python-can bus.

    :param channel: only a label for python-can (``msg.channel`` of received frames is the
        slave path); the pty is always a new one.
    :param timestamps: start with timestamps on, as if the host had sent ``Z1``.
    :param tx_queue_size: lines (forwarded frames and replies) the adapter buffers for a
        host that does not read, beyond the kernel's pty buffer (about 16 KiB, some 750
        frames, on Linux 6). ``send()`` never blocks: when this FIFO is full the frame is
        dropped and counted (``stats["dropped_out"]``) and the ``F`` flags show an overrun.
    :param rx_queue_size: frames from the host kept for ``recv()``; further frames are
        dropped and counted (``stats["dropped_in"]``).
    :param poll_interval: the I/O thread's select() bound, in seconds (shutdown wakes it at
        once through a pipe).
    :param read_size: bytes read from the pty per call.
    :param hardware_version, software_version, serial_number: the ``V`` and ``N`` replies.

    The emulator process keeps the slave fd open for the lifetime of the bus, so the pty
    never hangs up: a host can close and reopen the slave path. pyserial's open flushes what
    was queued in the pty for the previous host; the adapter drops its own FIFO on ``C``.
    """

    def __init__(
        self,
        channel: Any = None,
        *,
        timestamps: bool = False,
        tx_queue_size: int = 4096,
        rx_queue_size: int = 10_000,
        poll_interval: float = 0.1,
        read_size: int = 4096,
        hardware_version: int = 10,
        software_version: int = 13,
        serial_number: str = "CRP1",
        **kwargs: Any,
    ) -> None:
        if tx_queue_size < 1:
            raise ValueError(f"tx_queue_size must be >= 1, got {tx_queue_size}")
        if rx_queue_size < 1:
            raise ValueError(f"rx_queue_size must be >= 1, got {rx_queue_size}")
        if not 0 < poll_interval <= 10:
            raise ValueError(f"poll_interval must be in (0, 10] s, got {poll_interval}")
        if read_size < 1:
            raise ValueError(f"read_size must be >= 1, got {read_size}")
        self.device = SlcanDevice(
            hardware_version=hardware_version,
            software_version=software_version,
            serial_number=serial_number,
            timestamps=timestamps,
        )
        self.stats: dict[str, int] = dict.fromkeys(_STAT_KEYS, 0)
        self._poll_interval = poll_interval
        self._read_size = read_size
        self._splitter = LineSplitter()
        self._rx: queue.Queue[can.Message] = queue.Queue(maxsize=rx_queue_size)
        # The adapter's FIFO towards the host: whole lines, each (bytes, is_frame). The head
        # line may be partly written; its rest is in _tx_head and is always finished first,
        # so the host never sees a torn line.
        self._tx_lock = threading.Lock()
        self._tx: collections.deque[tuple[bytes, bool]] = collections.deque()
        self._tx_size = tx_queue_size
        self._tx_head = b""
        self._tx_head_is_frame = False
        self._stop = threading.Event()
        self._closed = False
        self._noise = 0.0
        self._noise_rng = random.Random(0)
        self._thread: threading.Thread | None = None
        fds: list[int] = []
        try:
            self._master, self._slave = os.openpty()
            fds += [self._master, self._slave]
            # Raw, no echo, no CR/LF translation, before any host opens it. pyserial sets
            # raw mode again on open; the termios settings belong to the tty, so they stay.
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.slave_path = os.ttyname(self._slave)
            self._wake_r, self._wake_w = os.pipe()
            fds += [self._wake_r, self._wake_w]
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
            self.channel_info = f"SLCAN adapter emulation on {self.slave_path}"
            super().__init__(channel=self.slave_path if channel is None else channel, **kwargs)
            self._thread = threading.Thread(
                target=self._run, name=f"slcan-pty {self.slave_path}", daemon=True
            )
            self._thread.start()
        except BaseException:
            self._closed = True
            for fd in fds:
                os.close(fd)
            raise

    # ------------------------------------------------------------------ python-can API
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # After shutdown, raise: BusABC.recv(None) would otherwise spin on (None, False).
        if self._closed:
            raise can.CanOperationError("recv() on a shut-down SlcanPtyBus")
        try:
            if timeout is None:
                # block, but wake up to notice a shutdown
                while not self._closed:  # bounded by shutdown
                    try:
                        return self._rx.get(timeout=self._poll_interval), False
                    except queue.Empty:
                        continue
                raise can.CanOperationError("SlcanPtyBus shut down during recv()")
            if timeout <= 0:
                return self._rx.get_nowait(), False
            return self._rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Forward ``msg`` (a frame the emulated node put on the CAN bus) to the host.

        Never blocks (``timeout`` is accepted for the BusABC signature and ignored): the
        line is written at once if the pty has room, else queued in the adapter's FIFO. It
        is dropped and counted while the channel is closed or when the FIFO is full.

        :raises can.CanOperationError: after shutdown.
        :raises ValueError: for a frame SLCAN cannot carry (FD, error frame, id or DLC out
            of range).
        """
        if self._closed:
            raise can.CanOperationError("send() on a shut-down SlcanPtyBus")
        with self._tx_lock:
            line = self.device.forward(msg)
            if line is not None and self._noise > 0 and self._noise_rng.random() < self._noise:
                line = garble_line(line, self._noise_rng.choice(GARBLE_KINDS), self._noise_rng)
                self.stats["garbled_lines"] += 1
            if line is None:
                self.stats["dropped_closed"] += 1
            elif not self._enqueue_locked(line, is_frame=True):
                self.stats["dropped_out"] += 1
                self.device.raise_flags(FLAG_RX_FIFO_FULL | FLAG_DATA_OVERRUN)

    def set_line_noise(self, fraction: float, seed: int = 0) -> None:
        """Garble ``fraction`` (0..1) of the frame lines sent to the host from now on, each
        as one of GARBLE_KINDS picked by a generator seeded with ``seed``; 0 stops it.
        Replies are never garbled. Counted in ``stats["garbled_lines"]``."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {fraction}")
        with self._tx_lock:
            self._noise = float(fraction)
            self._noise_rng = random.Random(seed)

    def shutdown(self) -> None:
        """Stop the I/O thread and close the pty. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():  # pragma: no cover - only if the thread hangs
                LOG.error("slcan I/O thread did not stop; leaving its fds open")
                return
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            os.close(fd)

    @property
    def is_open(self) -> bool:
        """Whether the host has opened the CAN channel (``O`` or ``L``)."""
        return self.device.is_open

    @property
    def tx_pending(self) -> int:
        """Lines waiting in the adapter's FIFO for the host to read."""
        with self._tx_lock:
            return len(self._tx) + (1 if self._tx_head else 0)

    # ------------------------------------------------------------------ internals
    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):  # full: the thread is woken anyway
            pass

    def _enqueue_locked(self, line: bytes, *, is_frame: bool) -> bool:
        """Write ``line`` now if nothing is waiting, else queue it; False if the FIFO is
        full. Call with ``_tx_lock`` held."""
        if not self._tx and not self._tx_head:
            rest = self._write_some(line)
            if not rest:
                if is_frame:
                    self.stats["frames_out"] += 1
                return True
            if len(rest) < len(line):  # partly written: finish it before anything else
                self._tx_head, self._tx_head_is_frame = rest, is_frame
                self._wake()
                return True
        if len(self._tx) >= self._tx_size:
            return False
        self._tx.append((line, is_frame))
        self._wake()
        return True

    def _write_some(self, data: bytes) -> bytes:
        """One non-blocking write; returns what did not fit."""
        try:
            written = os.write(self._master, data)
        except BlockingIOError:
            return data
        return data[written:]

    def _flush_locked(self) -> None:
        """Write queued lines until the pty is full or the FIFO empty (with ``_tx_lock``)."""
        for _ in range(len(self._tx) + 1):  # bounded: one pass per queued line
            if not self._tx_head:
                if not self._tx:
                    return
                self._tx_head, self._tx_head_is_frame = self._tx.popleft()
            self._tx_head = self._write_some(self._tx_head)
            if self._tx_head:
                return  # the pty is full: wait until it is writable
            if self._tx_head_is_frame:
                self.stats["frames_out"] += 1

    def _drop_queued_frames_locked(self) -> None:
        """On ``C``: the adapter resets its FIFO; queued frames (not replies) are lost."""
        kept = [entry for entry in self._tx if not entry[1]]
        self.stats["dropped_closed"] += len(self._tx) - len(kept)
        self._tx.clear()
        self._tx.extend(kept)

    def _run(self) -> None:
        error_count = 0
        while not self._stop.is_set():  # bounded by shutdown
            try:
                with self._tx_lock:
                    want_write = bool(self._tx or self._tx_head)
                readable, writable, _ = select.select(
                    [self._master, self._wake_r],
                    [self._master] if want_write else [],
                    [],
                    self._poll_interval,
                )
                if self._wake_r in readable:
                    try:
                        os.read(self._wake_r, 4096)
                    except BlockingIOError:
                        pass
                if self._master in readable:
                    self._read_and_handle()
                if writable:
                    with self._tx_lock:
                        self._flush_locked()
            except Exception:
                error_count += 1
                self.stats["errors"] += 1
                if error_count <= 3 or error_count % 1000 == 0:  # rate-limited log
                    LOG.exception("slcan I/O thread error #%d (going on)", error_count)
                self._stop.wait(self._poll_interval)

    def _read_and_handle(self) -> None:
        try:
            data = os.read(self._master, self._read_size)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            data = b""
        if not data:  # hung up; cannot happen while we hold the slave fd: idle a little
            self._stop.wait(self._poll_interval)
            return
        stats = self.stats
        stats["bytes_in"] += len(data)
        discarded_before = self._splitter.discarded_bytes
        replies = bytearray()
        now = time.time()
        for line in self._splitter.feed(data):
            stats["lines_in"] += 1
            was_open = self.device.is_open
            reply = self.device.handle_line(line)
            if not reply.ok:
                stats["bel_replies"] += 1
                if line is None:
                    stats["overlong_lines"] += 1
                else:
                    stats["garbage_bytes"] += len(line) + 1
            elif reply.data:
                stats["cr_replies"] += 1
            if was_open and not self.device.is_open:
                with self._tx_lock:
                    self._drop_queued_frames_locked()
            if reply.frame is not None:
                try:
                    self._rx.put_nowait(reply.frame.to_message(now, self.slave_path))
                    stats["frames_in"] += 1
                except queue.Full:
                    stats["dropped_in"] += 1
                    self.device.raise_flags(FLAG_TX_FIFO_FULL | FLAG_DATA_OVERRUN)
            replies += reply.data
        stats["garbage_bytes"] += self._splitter.discarded_bytes - discarded_before
        if replies:
            with self._tx_lock:
                if not self._enqueue_locked(bytes(replies), is_frame=False):
                    stats["dropped_replies"] += 1
