"""The adapter's state machine, without I/O: it answers each host line as a LAWICEL adapter
does and formats the frames it forwards to the host (see :class:`SlcanDevice`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import can

from firmware_sim.slcan.lines import (
    _TIMESTAMP_WRAP_MS,
    BEL,
    CR,
    Command,
    Frame,
    Kind,
    format_frame,
    parse_line,
)

#: ``Sn`` index -> bit/s, as in the LAWICEL CANUSB manual.
BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)

# F status flag bits (LAWICEL CANUSB manual, "F" command).
FLAG_RX_FIFO_FULL = 0x01  # CAN -> host queue full: our send() path overflowed
FLAG_TX_FIFO_FULL = 0x02  # host -> CAN queue full: our recv() queue overflowed
FLAG_DATA_OVERRUN = 0x08


class Reply(NamedTuple):
    """What the adapter answers to one line, and the frame it puts on the CAN wire, if any."""

    data: bytes
    frame: Frame | None
    ok: bool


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
