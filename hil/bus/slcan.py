"""A fast SLCAN host: python-can's ``slcan`` bus with a buffered reader.

python-can's :class:`can.interfaces.slcan.slcanBus` reads the serial line one byte per call
(``serial.read(1)``), about 0.1 ms of CPU per 8-byte frame on this machine; at 4,000 frames/s
that is 40 % of a core before the loop has done anything. :class:`FastSlcanBus` keeps
everything of python-can's bus (opening, bitrates, ``V``/``N`` queries, ``send``, shutdown,
the channel syntax ``/dev/ttyACM0@115200``) and replaces the read path only:

* one ``select`` + ``os.read`` takes every byte the port has (up to 64 KiB), and the bytes are
  split into lines at CR or BEL, as python-can splits them; a partial line waits for the rest;
* each line is parsed as python-can parses it (the same frames, the same ``ValueError`` /
  ``IndexError`` on a frame line that does not parse, the same ``CanOperationError`` caused by
  a ``UnicodeDecodeError`` on a line that is not text) but the bad line is dropped, never
  kept to fail again (python-can 4.6 keeps it: ``hil.loop.readers`` has the workaround);
* lines that are no frame (the adapter's CR / BEL acks, ``z`` replies) are skipped within the
  same ``recv`` call, so ``recv(0)`` returns a frame queued behind an ack;
* of a line longer than :data:`MAX_LINE` bytes only its head is kept (python-can's parser
  reads no further than a frame's length) and the rest is only checked for being text, so
  an endless line of noise cannot grow the buffer without bound, and the frames are still
  python-can's;
* ``send`` writes its line with one ``os.write`` and no ``tcdrain``.

Ports without a file descriptor (pyserial URLs such as ``socket://``) fall back to
python-can's own reader.

It is registered with python-can under the interface name ``fast_slcan`` (the
``can.interface`` entry point in ``pyproject.toml``), so ``can.Bus(interface="fast_slcan",
channel=...)``, ``can_logger -i fast_slcan`` and ``can_viewer -i fast_slcan`` use it. The
``hil`` commands open ``--interface slcan`` with it too (:func:`hil.bus.open_bus`).
"""

from __future__ import annotations

import codecs
import collections
import errno
import os
import select
import time
from typing import Any

import can
from can.interfaces.slcan import slcanBus
from can.util import CAN_FD_DLC

__all__ = ["INTERFACE_NAME", "MAX_LINE", "FastSlcanBus", "parse_line"]

#: The name python-can knows this bus by.
INTERFACE_NAME = "fast_slcan"
#: Bytes of a line kept before its terminator; the rest is checked, not kept. The longest
#: SLCAN frame line (an extended CAN FD frame of 64 bytes with a timestamp) is 143 bytes.
MAX_LINE = 4096
_READ_SIZE = 65536
# How a received line was kept: whole; over MAX_LINE bytes (head kept) and valid UTF-8;
# over MAX_LINE bytes and not UTF-8.
_WHOLE, _LONG, _LONG_BAD = 0, 1, 2

# First character -> (id digits, is extended, is remote, is FD, bitrate switch, dlc base).
_KINDS: dict[str, tuple[int, bool, bool, bool, bool, int]] = {
    "t": (3, False, False, False, False, 10),
    "T": (8, True, False, False, False, 10),
    "x": (8, True, False, False, False, 10),  # CANDapter's extended frame
    "r": (3, False, True, False, False, 10),
    "R": (8, True, True, False, False, 10),
    "d": (3, False, False, True, False, 16),
    "D": (8, True, False, True, False, 16),
    "b": (3, False, False, True, True, 16),
    "B": (8, True, False, True, True, 16),
}


def parse_line(line: str, timestamp: float) -> can.Message | None:
    """The frame of one SLCAN line (terminator included), as python-can's ``slcan`` parses
    it; None for a line that is no frame. Raises ValueError / IndexError where python-can's
    parser raises them."""
    kind = _KINDS.get(line[:1])
    if kind is None:
        return None
    digits, extended, remote, fd, brs, base = kind
    can_id = int(line[1 : 1 + digits], 16)
    dlc = int(line[1 + digits], base)
    data = None
    if not remote:
        start = 2 + digits
        data = bytearray.fromhex(line[start : start + CAN_FD_DLC[dlc] * 2])
    return can.Message(
        arbitration_id=can_id,
        is_extended_id=extended,
        timestamp=timestamp,
        is_remote_frame=remote,
        is_fd=fd,
        bitrate_switch=brs,
        dlc=CAN_FD_DLC[dlc],
        data=data,
    )


class FastSlcanBus(slcanBus):
    """python-can's ``slcan`` bus with a buffered reader (see the module doc).

    Takes python-can's ``slcan`` arguments (``channel``, ``tty_baudrate``, ``bitrate``,
    ``timing``, ``sleep_after_open``, ``rtscts``, ``listen_only``, ``timeout``).
    """

    def __init__(self, channel: Any, *args: Any, **kwargs: Any) -> None:
        # Set before python-can's __init__, which already reads and writes (bitrate, O).
        self._lines: collections.deque[tuple[bytes, float, int]] = collections.deque()
        self._partial = bytearray()
        self._overflow: codecs.IncrementalDecoder | None = None
        self._overflow_bad = False
        self._fd: int | None = None
        super().__init__(channel, *args, **kwargs)
        try:
            fd = self.serialPortOrig.fileno()
        except Exception:  # a pyserial URL without a descriptor: python-can's reader
            fd = None
        self._fd = fd if isinstance(fd, int) and fd >= 0 else None
        self.channel_info = f"fast SLCAN host on {channel}"

    # ------------------------------------------------------------------ reading
    def _fill(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` (None: forever) for bytes and split what came into lines.
        False when nothing came."""
        assert self._fd is not None
        if timeout is None or timeout > 0:
            ready, _, _ = select.select([self._fd], [], [], timeout)
            if not ready:
                return False
        try:
            data = os.read(self._fd, _READ_SIZE)
        except BlockingIOError:
            return False
        except OSError as exc:
            if exc.errno == errno.EAGAIN:
                return False
            raise can.CanOperationError(f"Could not read from serial device: {exc}") from exc
        if not data:
            if timeout is None or timeout > 0:
                # select said readable and read gave nothing: the port hung up.
                raise can.CanOperationError("Could not read from serial device: hung up")
            return False
        self._split(data, time.time())
        return True

    def _split(self, data: bytes, now: float) -> None:
        start = 0
        n = len(data)
        while start < n:
            cr = data.find(b"\r", start)
            bel = data.find(b"\x07", start)
            if cr < 0 and bel < 0:
                self._grow(data[start:])
                return
            end = (bel if cr < 0 else cr if bel < 0 else min(cr, bel)) + 1
            if self._partial or self._overflow is not None:
                self._grow(data[start:end], final=True)
                self._lines.append((bytes(self._partial), now, self._overflow_state()))
                self._partial.clear()
                self._overflow = None
            else:
                self._lines.append((data[start:end], now, _WHOLE))
            start = end

    def _grow(self, piece: bytes, final: bool = False) -> None:
        """Add ``piece`` to the line being received. Past :data:`MAX_LINE` bytes only the
        line's head is kept (python-can's parser reads no further) and the rest is only
        checked for being UTF-8 text, as python-can's decode of the whole line would."""
        if self._overflow is None:
            self._partial += piece
            if len(self._partial) <= MAX_LINE:
                return
            self._overflow = codecs.getincrementaldecoder("utf-8")()
            self._overflow_bad = False
            piece = bytes(self._partial)
            del self._partial[MAX_LINE:]
        if not self._overflow_bad:
            try:
                self._overflow.decode(piece, final=final)
            except UnicodeDecodeError:
                self._overflow_bad = True

    def _overflow_state(self) -> int:
        if self._overflow is None:
            return _WHOLE
        return _LONG_BAD if self._overflow_bad else _LONG

    def _next_line(self, timeout: float | None) -> tuple[bytes, float, int] | None:
        if self._lines:
            return self._lines.popleft()
        if not self._fill(timeout):
            return None
        return self._lines.popleft() if self._lines else None

    def _read(self, timeout: float | None) -> str | None:
        """One line as text (python-can's ``get_version`` and ``get_serial_number`` read
        their replies through this)."""
        if self._fd is None:
            return super()._read(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            got = self._next_line(left)
            if got is not None:
                return self._text(got[0], got[2])
            if deadline is not None and time.monotonic() >= deadline:
                return None

    @staticmethod
    def _text(line: bytes, state: int) -> str:
        try:
            if state == _LONG_BAD:  # the bytes past the kept head were not UTF-8
                raise UnicodeDecodeError("utf-8", line, len(line), len(line), "in the line's tail")
            # A head cut inside a multi-byte character is no decoding error of the line.
            return line.decode("utf-8", errors="ignore" if state == _LONG else "strict")
        except UnicodeDecodeError as exc:
            raise can.CanOperationError("Could not read from serial device") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._fd is None:
            return super()._recv_internal(timeout)
        if self._queue.qsize():  # lines that get_version / get_serial_number put back
            msg = parse_line(self._queue.get_nowait(), time.time())
            if msg is not None:
                return msg, False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._lines:
                line, stamp, state = self._lines.popleft()
            else:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                if not self._fill(left):
                    return None, False
                continue
            msg = parse_line(self._text(line, state), stamp)
            if msg is not None:
                return msg, False
            if deadline is not None and time.monotonic() >= deadline and not self._lines:
                return None, False

    def flush(self) -> None:
        self._lines.clear()
        self._partial.clear()
        self._overflow = None
        super().flush()

    # ------------------------------------------------------------------ writing
    def _write(self, string: str) -> None:
        fd = getattr(self, "_fd", None)
        if fd is None:
            super()._write(string)
            return
        data = string.encode() + self.LINE_TERMINATOR
        try:
            written = os.write(fd, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            raise can.CanOperationError(f"Could not write to serial device: {exc}") from exc
        if written < len(data):  # the port's buffer is full: pyserial waits (write_timeout)
            try:
                self.serialPortOrig.write(data[written:])
            except Exception as exc:
                raise can.CanOperationError(f"Could not write to serial device: {exc}") from exc
