"""An emulated LAWICEL/SLCAN USB-CAN adapter on the master side of a pty.

The emulator (the device firmware under test) sees the adapter as a python-can bus,
:class:`SlcanPtyBus`: ``send()`` puts a frame "on the CAN wire", which the adapter forwards to
the host as an SLCAN line; frames the host transmits arrive through ``recv()``. The host (the
HIL controller) opens the pty's slave path with python-can's own ``slcan`` interface::

    device = SlcanPtyBus()                      # in the emulator process
    host = can.Bus(interface="slcan", channel=device.slave_path, sleep_after_open=0)

Layout, from the bytes up; each module imports only those listed before it. The first three
are pure and free of I/O, so that the codec and the state machine can be fuzzed without a pty:

- :mod:`~firmware_sim.slcan.lines`, the line codec: :class:`LineSplitter` cuts the host's
  byte stream into lines, :func:`parse_line` turns one into a :class:`Command` (or ``None``),
  :func:`format_frame` turns a frame into the line for the host;
- :mod:`~firmware_sim.slcan.device`, the adapter's state machine :class:`SlcanDevice` (open /
  listen-only / closed, bitrate, timestamps, status flags): it answers each line with a
  :class:`Reply` and formats forwarded frames;
- :mod:`~firmware_sim.slcan.noise`, :func:`garble_line` and :data:`GARBLE_KINDS`: frame lines
  corrupted on purpose (fault injection);
- :mod:`~firmware_sim.slcan.pty_bus`, :class:`SlcanPtyBus`: the pty, its I/O thread, the FIFO
  to the host and the counters, as a python-can bus.

Everything public is re-exported here; import it from ``firmware_sim.slcan``. See
``docs/slcan.md`` for the command set, the replies and the python-can behaviours.
"""

from firmware_sim.slcan.device import (
    BITRATES,
    FLAG_DATA_OVERRUN,
    FLAG_RX_FIFO_FULL,
    FLAG_TX_FIFO_FULL,
    Reply,
    SlcanDevice,
)
from firmware_sim.slcan.lines import (
    BEL,
    CR,
    MAX_LINE_LENGTH,
    Command,
    Frame,
    Kind,
    LineSplitter,
    format_frame,
    parse_line,
)
from firmware_sim.slcan.noise import GARBLE_KINDS, garble_line
from firmware_sim.slcan.pty_bus import SlcanPtyBus

__all__ = [
    "BEL",
    "BITRATES",
    "CR",
    "FLAG_DATA_OVERRUN",
    "FLAG_RX_FIFO_FULL",
    "FLAG_TX_FIFO_FULL",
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
