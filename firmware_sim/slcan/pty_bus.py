"""The I/O side: :class:`SlcanPtyBus`, the adapter on the master side of a pty, exposed to the
emulator as a python-can bus. The host's lines go into
:class:`~firmware_sim.slcan.device.SlcanDevice`, whose replies and the forwarded frames go back
through the adapter's FIFO; ``stats`` counts what happened. By default an I/O thread does the
reading and the writing; with ``io_thread=False`` the caller's ``recv()`` does it itself (no
thread hand-off on the receive path)."""

from __future__ import annotations

import collections
import errno
import logging
import os
import queue
import random
import select
import threading
import time
import tty
from typing import Any

import can

from firmware_sim.slcan.device import (
    FLAG_DATA_OVERRUN,
    FLAG_RX_FIFO_FULL,
    FLAG_TX_FIFO_FULL,
    SlcanDevice,
)
from firmware_sim.slcan.lines import LineSplitter
from firmware_sim.slcan.noise import GARBLE_KINDS, garble_line

# One logger for the whole adapter package (its public name, firmware_sim.slcan).
LOG = logging.getLogger("firmware_sim.slcan")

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
    :param io_thread: True (default): an I/O thread reads the pty, answers the host's
        commands and flushes the FIFO at any time; ``recv()`` takes frames off a queue.
        False: no thread; ``recv()`` itself waits on the pty (and the wake pipe), reads what
        is there, answers the host's lines at once, flushes the FIFO and returns the first
        frame, keeping the rest for the next calls. The host's commands (``O``, ``V``, ...)
        are then answered only while someone is in ``recv()``: meant for a node whose loop
        always is (``firmware-sim serve``), it saves the hand-off from the I/O thread to the
        receiver (some 0.1-0.3 ms per frame on a small machine). ``send()`` is the same in
        both modes (thread-safe, never blocks). The replies to a read that brought frames
        (their ``z`` / ``Z`` acknowledgements) are held until the receiver has had the frame:
        they go out just before the next line ``send()`` writes (the node's answer) or at
        the next ``recv()``, whichever comes first, still in order and ahead of that line,
        so that the answer is not delayed by their write (nor by the host waking up for
        them).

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
        io_thread: bool = True,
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
        # io_thread=False: the frames read but not yet returned by recv(), and the lock that
        # recv() holds while it uses the fds (shutdown() waits for it before closing them).
        self._io_thread = bool(io_thread)
        self._inline: collections.deque[can.Message] = collections.deque()
        self._inline_size = rx_queue_size
        self._recv_lock = threading.Lock()
        self._held = b""  # io_thread=False: replies waiting for the receiver's next step
        self._error_count = 0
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
        self._noise_kinds: tuple[str, ...] = GARBLE_KINDS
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
            if self._io_thread:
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
        if not self._io_thread:
            with self._recv_lock:
                return self._recv_inline(timeout), False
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
                line = garble_line(line, self._noise_rng.choice(self._noise_kinds), self._noise_rng)
                self.stats["garbled_lines"] += 1
            if self._held:
                if line is not None and self._write_after_held_locked(line):
                    return
                self._release_held_locked()
            if line is None:
                self.stats["dropped_closed"] += 1
            elif not self._enqueue_locked(line, is_frame=True):
                self.stats["dropped_out"] += 1
                self.device.raise_flags(FLAG_RX_FIFO_FULL | FLAG_DATA_OVERRUN)

    def set_line_noise(
        self, fraction: float, seed: int = 0, kinds: tuple[str, ...] = GARBLE_KINDS
    ) -> None:
        """Garble ``fraction`` (0..1) of the frame lines sent to the host from now on, each
        as one of ``kinds`` (default every one of GARBLE_KINDS) picked by a generator seeded
        with ``seed``; 0 stops it. Replies are never garbled. Counted in
        ``stats["garbled_lines"]``."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {fraction}")
        unknown = [k for k in kinds if k not in GARBLE_KINDS]
        if unknown or not kinds:
            raise ValueError(f"kinds must be some of {', '.join(GARBLE_KINDS)}, got {kinds}")
        with self._tx_lock:
            self._noise = float(fraction)
            self._noise_rng = random.Random(seed)
            self._noise_kinds = tuple(kinds)

    def shutdown(self) -> None:
        """Stop the I/O thread (or wake a ``recv()`` in progress) and close the pty. Safe to
        call more than once."""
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
        if not self._io_thread:
            # a recv() in another thread is woken by the pipe and sees _closed: wait for it
            # to leave its select() before the fds it waits on are closed
            if not self._recv_lock.acquire(timeout=5.0):  # pragma: no cover - a hung recv
                LOG.error("slcan recv() did not return; leaving its fds open")
                return
            self._recv_lock.release()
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

    def _write_after_held_locked(self, line: bytes) -> bool:
        """The held replies and the frame ``line`` in one write, when nothing is queued
        (else False: nothing done). What does not fit is queued, replies first."""
        if self._tx or self._tx_head:
            return False
        held, self._held = self._held, b""
        data = held + line
        rest = self._write_some(data)
        if not rest:
            self.stats["frames_out"] += 1
            return True
        done = len(data) - len(rest)
        if done < len(held):  # the replies did not all fit: their rest first, then the line
            self._tx_head, self._tx_head_is_frame = held[done:], False
            self._tx.append((line, True))
        elif done > len(held):  # the line is torn: finish it before anything else
            self._tx_head, self._tx_head_is_frame = rest, True
        else:
            self._tx.append((line, True))
        self._wake()
        return True

    def _release_held_locked(self) -> None:
        """Write (or queue) the held replies (with ``_tx_lock``)."""
        held, self._held = self._held, b""
        if not self._enqueue_locked(held, is_frame=False):
            self.stats["dropped_replies"] += 1

    def _recv_inline(self, timeout: float | None) -> can.Message | None:
        """``recv()`` without the I/O thread (with ``_recv_lock`` held): wait on the pty and
        the wake pipe until a frame is there, ``timeout`` has passed or the bus shuts down;
        answer the host's lines and flush the FIFO on the way."""
        if self._held:
            with self._tx_lock:
                if self._held:
                    self._release_held_locked()
        if self._inline:
            return self._inline.popleft()
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:  # bounded by the deadline, or (timeout None) by a frame or shutdown
            if self._closed:
                raise can.CanOperationError("SlcanPtyBus shut down during recv()")
            wait = (
                self._poll_interval if deadline is None else max(0.0, deadline - time.monotonic())
            )
            try:
                self._poll_once(wait)
            except Exception:
                self._count_error()
            if self._inline:
                return self._inline.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _poll_once(self, wait: float) -> None:
        """One select() on the pty and the wake pipe (at most ``wait`` seconds), then read
        and answer what came, and write what is pending and fits."""
        with self._tx_lock:
            want_write = bool(self._tx or self._tx_head)
        readable, writable, _ = select.select(
            [self._master, self._wake_r], [self._master] if want_write else [], [], wait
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

    def _count_error(self) -> None:
        self._error_count += 1
        self.stats["errors"] += 1
        if self._error_count <= 3 or self._error_count % 1000 == 0:  # rate-limited log
            LOG.exception("slcan I/O error #%d (going on)", self._error_count)

    def _deliver(self, msg: can.Message) -> bool:
        """Hand a host frame to recv(); False when its queue is full."""
        if self._io_thread:
            try:
                self._rx.put_nowait(msg)
            except queue.Full:
                return False
            return True
        if len(self._inline) >= self._inline_size:
            return False
        self._inline.append(msg)
        return True

    def _run(self) -> None:
        while not self._stop.is_set():  # bounded by shutdown
            try:
                self._poll_once(self._poll_interval)
            except Exception:
                self._count_error()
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
            self._stop.wait(self._poll_interval if self._io_thread else 0.001)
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
                if self._deliver(reply.frame.to_message(now, self.slave_path)):
                    stats["frames_in"] += 1
                else:
                    stats["dropped_in"] += 1
                    self.device.raise_flags(FLAG_TX_FIFO_FULL | FLAG_DATA_OVERRUN)
            replies += reply.data
        stats["garbage_bytes"] += self._splitter.discarded_bytes - discarded_before
        if replies:
            with self._tx_lock:
                if self._held:  # not expected: recv() released them before reading
                    self._release_held_locked()
                if not self._io_thread and self._inline:
                    self._held = bytes(replies)  # until the receiver has had the frames
                elif not self._enqueue_locked(bytes(replies), is_frame=False):
                    stats["dropped_replies"] += 1
