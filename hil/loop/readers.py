"""Taking frames off the bus: the two readers, and the workaround for python-can's ``slcan``.

Both readers give the loop the same thing, :meth:`FrameReader.get`: the next frame, or None
when nothing came within the timeout (or python-can's ``slcan`` returned None on an ack line,
which only means "read on"). An unreadable line raises :class:`Garbage` (counted, read on); a
bus that fails raises :class:`LinkError` (the adapter is gone: FAULT).

* :class:`DirectReader` (``LoopConfig.reader = "direct"``, the default): the loop's own thread
  calls ``bus.recv(timeout)`` with the time left to the deadline. No thread hand-off per frame.
* :class:`ThreadReader` (``"thread"``): python-can's :class:`can.Notifier` thread moves
  frames into a queue that the loop drains the same way.

Neither ever calls ``recv(0)``: python-can's ``slcan`` returns None from it on an ack line even
with frames queued behind it.
"""

from __future__ import annotations

import queue
import time
from typing import Protocol

import can

__all__ = ["READERS", "DirectReader", "FrameReader", "Garbage", "LinkError", "ThreadReader"]


class Garbage(Exception):
    """One line the interface could not parse (SLCAN line noise): counted, read on."""


class LinkError(Exception):
    """The bus itself failed on receive (e.g. the adapter's pty closed): a FAULT."""


def _is_line_garbage(exc: BaseException) -> bool:
    """Whether a ``recv`` error is one unreadable line, not a lost bus: python-can's ``slcan``
    raises ValueError / IndexError on a line it cannot parse, and CanOperationError from a
    UnicodeDecodeError on a line that is not ASCII."""
    if isinstance(exc, (ValueError, IndexError)):
        return True
    return isinstance(exc, can.CanError) and isinstance(exc.__cause__, UnicodeDecodeError)


def _release(version: str) -> tuple[int, ...]:
    """(major, minor) of a python-can version string ("4.6.1" -> (4, 6))."""
    parts = []
    for piece in version.split(".")[:2]:
        digits = "".join(c for c in piece if c.isdigit()) or "0"
        parts.append(int(digits))
    return tuple(parts)


#: The python-can releases whose ``slcan`` keeps a line that does not decode as text in its
#: private line buffer (``slcanBus._read`` decodes the buffer before it clears it), and so
#: fails again on every later read: 4.4 (the oldest this project admits) to 4.6, each read
#: in its source. A newer release's private state is not touched: if it kept the bad line,
#: every read would fail and the error-rate rule would FAULT the run (docs/safety.md).
KEEPS_BAD_LINE = ((4, 4), (4, 6))


def _drop_bad_line(bus: can.BusABC, version: str | None = None) -> bool:
    """Drop a line python-can's ``slcan`` kept in its buffer because it does not decode as
    text (up to its terminator, keeping what was read after it), on the releases of
    :data:`KEEPS_BAD_LINE` only (``version``: python-can's, by default the installed one).
    True when something was dropped."""
    low, high = KEEPS_BAD_LINE
    if not low <= _release(can.__version__ if version is None else version) <= high:
        return False
    buf = getattr(bus, "_buffer", None)
    if isinstance(buf, bytearray):
        ends = [i for i in (buf.find(b"\r"), buf.find(b"\x07")) if i >= 0]
        del buf[: min(ends) + 1 if ends else len(buf)]
        return True
    return False


def _recv(bus: can.BusABC, timeout: float) -> can.Message | None:
    """``bus.recv`` with its failures sorted into :class:`Garbage` and :class:`LinkError`."""
    try:
        return bus.recv(timeout=timeout)
    except (can.CanError, OSError, ValueError, IndexError) as exc:
        if _is_line_garbage(exc):
            if isinstance(exc.__cause__, UnicodeDecodeError):
                _drop_bad_line(bus)
            raise Garbage(str(exc)) from exc
        raise LinkError(str(exc)) from exc


class FrameReader(Protocol):
    def start(self) -> None: ...

    def get(self, timeout: float) -> can.Message | None: ...

    def stop(self) -> None: ...


class DirectReader:
    """Reads on the caller's thread."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def start(self) -> None:
        pass

    def get(self, timeout: float) -> can.Message | None:
        return _recv(self.bus, timeout)

    def stop(self) -> None:
        pass


# What the notifier's thread puts in the queue for a failed read: an error frame on this
# channel (real error frames from the bus carry the bus's channel), data b"garbage" for an
# unreadable line, else the error's text.
_READ_ERROR = "hil.loop: recv error"
_GARBAGE = b"garbage"


class _QueueListener(can.Listener):
    def __init__(self, q: queue.SimpleQueue[can.Message], bus: can.BusABC | None = None) -> None:
        self.q = q
        self.bus = bus

    def on_message_received(self, msg: can.Message) -> None:
        self.q.put(msg)

    def on_error(self, exc: Exception) -> None:
        if _is_line_garbage(exc):
            if self.bus is not None:
                _drop_bad_line(self.bus)  # in the notifier's thread, the one that reads
            self.q.put(can.Message(is_error_frame=True, channel=_READ_ERROR, data=_GARBAGE))
            return
        data = str(exc).encode()[:8]
        self.q.put(can.Message(is_error_frame=True, channel=_READ_ERROR, data=data))
        time.sleep(0.005)  # a bus that is gone raises at once: do not spin


class ThreadReader:
    """python-can's :class:`can.Notifier` reads in its own thread into a queue."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.queue: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._notifier: can.Notifier | None = None

    def start(self) -> None:
        self._notifier = can.Notifier(
            self.bus, [_QueueListener(self.queue, self.bus)], timeout=0.005
        )

    def get(self, timeout: float) -> can.Message | None:
        try:
            msg = self.queue.get(timeout=timeout)
        except queue.Empty:
            return None
        if msg.is_error_frame and msg.channel == _READ_ERROR:
            if bytes(msg.data) == _GARBAGE:
                raise Garbage("unreadable line")
            raise LinkError(repr(bytes(msg.data)))
        return msg

    def stop(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None


#: ``LoopConfig.reader`` -> the reader.
READERS: dict[str, type[DirectReader] | type[ThreadReader]] = {
    "direct": DirectReader,
    "thread": ThreadReader,
}
