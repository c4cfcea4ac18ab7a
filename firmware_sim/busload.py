"""Unrelated traffic on the node's bus: ``firmware-sim serve --bus-load HZ``.

A real CAN bus carries other nodes' frames beside the control traffic. Over the SLCAN pty the
emulator is the only other party, so it can play them: :class:`BusLoad` sends frames at a set
rate from its own thread, with ids outside the contract (``BUS_LOAD_IDS``, 0x300-0x30F: no
message of ``hil/protocol/crpi_hil.dbc`` uses them), 8 data bytes each (a frame counter,
little-endian, then 0x55), so that they are easy to tell apart in a log.

Timing: a 1 ms tick on absolute deadlines (as a USB-CAN adapter delivers frames once per USB
frame); each tick sends the frames that are due. After a stall the backlog is sent, up to 50 ms
of frames at once, and the rest is skipped and counted (``skipped``), so the rate stays the
one asked for and never bursts without bound.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import can

__all__ = ["BUS_LOAD_IDS", "BusLoad"]

BUS_LOAD_IDS = tuple(range(0x300, 0x310))
TICK = 0.001
MAX_BACKLOG = 0.05  # seconds of frames sent at once after a stall


class BusLoad:
    """Send ``rate`` frames/s of unrelated traffic on ``bus`` until :meth:`stop`."""

    def __init__(self, bus: can.BusABC, rate: float) -> None:
        if not 0 < rate <= 20_000:
            raise ValueError(f"--bus-load must be in (0, 20000] frames/s, got {rate:g}")
        self.bus = bus
        self.rate = float(rate)
        self.sent = 0
        self.errors = 0
        self.skipped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-load", daemon=True)

    def start(self) -> BusLoad:
        self._thread.start()
        return self

    def stop(self) -> dict[str, Any]:
        """Stop the thread; returns ``{"rate", "sent", "skipped", "errors"}``."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        return {
            "rate": self.rate,
            "sent": self.sent,
            "skipped": self.skipped,
            "errors": self.errors,
        }

    def _frame(self, n: int) -> can.Message:
        data = (n & 0xFFFFFFFF).to_bytes(4, "little") + b"\x55\x55\x55\x55"
        return can.Message(
            arbitration_id=BUS_LOAD_IDS[n % len(BUS_LOAD_IDS)], data=data, is_extended_id=False
        )

    def _run(self) -> None:
        t0 = time.monotonic()
        due_total = 0  # frames due since t0, sent or skipped
        max_batch = max(1, round(self.rate * MAX_BACKLOG))
        tick = 0
        while not self._stop.is_set():  # bounded by stop()
            tick += 1
            due = int((time.monotonic() - t0) * self.rate) - due_total
            if due > max_batch:
                self.skipped += due - max_batch
                due_total += due - max_batch
                due = max_batch
            for _ in range(max(0, due)):
                try:
                    self.bus.send(self._frame(self.sent))
                    self.sent += 1
                except (can.CanError, ValueError):
                    self.errors += 1
                due_total += 1
            left = t0 + tick * TICK - time.monotonic()
            if left > 0:
                self._stop.wait(left)
            elif left < -MAX_BACKLOG:
                tick = int((time.monotonic() - t0) / TICK)  # re-anchor after a stall
