"""``fast_slcan`` (hil.bus.slcan.FastSlcanBus) against python-can's own ``slcan`` on the
same byte streams, each written in random chunks to the master side of a real pty: the same
frames, and the same unreadable lines, in the same order."""

from __future__ import annotations

import os
import random
import select
import threading
import time
import tty

import can
import pytest

from hil.bus.slcan import MAX_LINE, FastSlcanBus
from hil.loop.readers import DirectReader, Garbage

END_ID = 0x7FE  # the stream's last frame: the reader stops there


def _frame_lines(rng: random.Random) -> list[bytes]:
    """A valid line of every kind python-can parses."""
    lines = []
    for _ in range(rng.randint(3, 8)):
        n = rng.randint(0, 8)
        data = bytes(rng.randrange(256) for _ in range(n)).hex().upper()
        kind = rng.choice("tTxrRdDbB")
        ident = f"{rng.randrange(0x800):03X}" if kind in "trdb" else f"{rng.randrange(1 << 29):08X}"
        if kind in "rR":
            lines.append(f"{kind}{ident}{n}\r".encode())
        elif kind in "dDbB":
            fd_len = rng.choice([0, 1, 8, 12, 16, 20, 24, 32, 48, 64])
            dlc = {0: 0, 1: 1, 8: 8, 12: 9, 16: 10, 20: 11, 24: 12, 32: 13, 48: 14, 64: 15}[fd_len]
            payload = bytes(rng.randrange(256) for _ in range(fd_len)).hex().upper()
            lines.append(f"{kind}{ident}{dlc:X}{payload}\r".encode())
        else:
            lines.append(f"{kind}{ident}{n}{data}\r".encode())
    return lines


def _noise_lines(rng: random.Random) -> list[bytes]:
    """Acks, replies and lines that do not parse: each is something python-can meets."""
    return [
        rng.choice(
            [
                b"\r",  # an ack
                b"\x07",  # a BEL (error) reply
                b"z\r",
                b"V1013\r",
                b"tZZZ8\r",  # ValueError (id)
                b"t12\r",  # IndexError (no dlc)
                b"t1238AABBCCDDEEFFGGHH\r",  # ValueError (data)
                b"\xff\xfe\x80\r",  # not text: python-can's UnicodeDecodeError
                b"t123" + bytes([0xC3]) + b"\r",  # a cut UTF-8 sequence
                b"garbage line\r",
                b"t1232AA",  # a partial line ended by the next line's first byte
                b"t1238" + b"11" * 8 + b"x" * (MAX_LINE + rng.randrange(3000)) + b"\r",
                b"Q" * (MAX_LINE * 2) + b"\xff" + b"\r",  # long and not text in its tail
                b"t3FF4" + "é".encode() * (MAX_LINE // 2 + 1) + b"\r",  # long, valid UTF-8
            ]
        )
        for _ in range(rng.randint(1, 3))
    ]


def _stream(seed: int) -> tuple[bytes, int]:
    rng = random.Random(seed)
    out = bytearray()
    good = 0
    for _ in range(12):
        lines = _frame_lines(rng)
        good += len(lines)
        out += b"".join(lines)
        out += b"".join(_noise_lines(rng))
    out += b"\rt%03X4454E4400\r" % END_ID  # the CR ends a partial line before it
    return bytes(out), good


def _events(interface: str, stream: bytes, seed: int) -> list[tuple]:
    """Write ``stream`` in random chunks to a new pty; what the bus on its slave reads."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    bus = can.Bus(interface=interface, channel=path, sleep_after_open=0)
    rng = random.Random(seed + 1)
    chunks = []
    i = 0
    while i < len(stream):
        n = rng.choice([1, 2, 3, 7, 20, 64, 500, 4096])
        chunks.append(stream[i : i + n])
        i += n

    failed: list[BaseException] = []

    def write() -> None:
        try:
            for chunk in chunks:
                view = memoryview(chunk)
                while view:
                    select.select([], [master], [], 1.0)
                    try:
                        view = view[os.write(master, view) :]
                    except BlockingIOError:
                        continue
                if rng.random() < 0.05:
                    time.sleep(0.002)  # let the reader see a partial line
        except BaseException as exc:  # reported by the assertion below
            failed.append(exc)

    def drain_host_writes() -> None:
        while select.select([master], [], [], 0)[0]:
            os.read(master, 4096)

    drain_host_writes()  # python-can's O on open
    writer = threading.Thread(target=write)
    writer.start()
    reader = DirectReader(bus)
    events: list[tuple] = []
    deadline = time.monotonic() + 30
    try:
        while time.monotonic() < deadline:
            try:
                msg = reader.get(0.2)
            except Garbage:
                events.append(("garbage",))
                continue
            if msg is None:
                continue
            key = (
                msg.arbitration_id,
                msg.is_extended_id,
                msg.is_remote_frame,
                msg.is_fd,
                msg.bitrate_switch,
                msg.dlc,
                bytes(msg.data),
            )
            events.append(("frame", *key))
            if msg.arbitration_id == END_ID and not msg.is_extended_id:
                break
    finally:
        writer.join(10)
        bus.shutdown()
        os.close(master)
        os.close(slave)
    assert not failed, f"the writer failed: {failed}"
    assert events and events[-1][:2] == ("frame", END_ID), f"no end marker: {events[-5:]}"
    return events


@pytest.mark.parametrize("seed", range(6))
def test_the_same_frames_and_unreadable_lines_as_python_cans_slcan(seed):
    stream, good = _stream(seed)
    theirs = _events("slcan", stream, seed)
    ours = _events("fast_slcan", stream, seed)
    assert ours == theirs
    # And not two readers broken alike: every valid frame line came through.
    assert sum(1 for e in ours if e[0] == "frame") >= good + 1
    assert any(e[0] == "garbage" for e in ours)


def test_recv_0_returns_a_frame_queued_behind_an_ack():
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = can.Bus(interface="fast_slcan", channel=os.ttyname(slave), sleep_after_open=0)
    try:
        assert isinstance(bus, FastSlcanBus)
        os.write(master, b"\r\rt1231AB\r")
        time.sleep(0.05)
        msg = bus.recv(0)
        assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\xab"
        assert bus.recv(0) is None
    finally:
        bus.shutdown()
        os.close(master)
        os.close(slave)


def test_send_writes_python_cans_lines():
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = can.Bus(interface="fast_slcan", channel=os.ttyname(slave), sleep_after_open=0)
    try:
        assert os.read(master, 100) == b"O\r"
        bus.send(can.Message(arbitration_id=0x80, data=b"\x01\x02", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x1ABCDEF, data=b"", is_extended_id=True))
        time.sleep(0.05)
        assert os.read(master, 100) == b"t08020102\rT01ABCDEF0\r"
    finally:
        bus.shutdown()
        os.close(master)
        os.close(slave)
