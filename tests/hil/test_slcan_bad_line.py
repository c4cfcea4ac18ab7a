"""The workaround for python-can's ``slcan`` on a line that is not ASCII, and its version
guard (``hil.loop.readers``): python-can 4.4-4.6 keep such a line in their private buffer and
fail on every later read, so the loop drops it there; on any other release it leaves
python-can's private state alone.

A real ``slcan`` bus on a pty whose other end writes a non-ASCII line, then a good frame."""

from __future__ import annotations

import os
import tty
from collections.abc import Iterator

import can
import pytest

from hil.loop.readers import KEEPS_BAD_LINE, Garbage, _recv


@pytest.fixture
def bus_and_wire() -> Iterator[tuple[can.BusABC, int]]:
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = can.Bus(interface="slcan", channel=os.ttyname(slave), sleep_after_open=0)
    try:
        yield bus, master
    finally:
        bus.shutdown()
        os.close(master)
        os.close(slave)


def _send_bad_then_good(master: int) -> None:
    os.write(master, b"t12\xff1AB\r" + b"t3212BEEF\r")


def test_a_non_ascii_line_is_dropped_and_the_next_frame_read(bus_and_wire):
    bus, master = bus_and_wire
    assert KEEPS_BAD_LINE[0] <= tuple(int(p) for p in can.__version__.split(".")[:2])
    _send_bad_then_good(master)
    with pytest.raises(Garbage):
        _recv(bus, 1.0)
    msg = _recv(bus, 1.0)
    assert msg is not None and msg.arbitration_id == 0x321 and bytes(msg.data) == b"\xbe\xef"


def test_on_an_unknown_release_python_cans_buffer_is_left_alone(bus_and_wire, monkeypatch):
    bus, master = bus_and_wire
    monkeypatch.setattr(can, "__version__", "4.7.0")
    _send_bad_then_good(master)
    # The kept line spoils the next line too: the good frame is lost, every read that ends a
    # line fails (the error-rate rule's to stop), and nothing valid comes out.
    for _ in range(2):
        with pytest.raises(Garbage):
            _recv(bus, 1.0)
    assert _recv(bus, 0.2) is None
