"""Property tests (Hypothesis) of the emulated SLCAN adapter's parsing, beyond the per-line
ones in test_slcan.py: the state machine under any sequence of lines, whole streams of frames
mixed with garbage and cut anywhere, and the real pty's I/O thread under arbitrary bytes."""

from __future__ import annotations

import os
import select
import time
from collections.abc import Iterator

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from strategies import FAST, slcan_frames

from firmware_sim.slcan import (
    BEL,
    CR,
    Frame,
    LineSplitter,
    SlcanDevice,
    SlcanPtyBus,
    format_frame,
)

# Lines the host may send: real commands, frames, near-misses and noise (no terminators).
commands = st.sampled_from(
    [b"O", b"L", b"C", b"V", b"N", b"F", b"Z0", b"Z1", b"S6", b"S9", b"s031C", b"", b"X"]
)
near_frames = slcan_frames.map(lambda f: format_frame(f)[:-1]).flatmap(
    lambda line: st.integers(0, len(line)).map(lambda k: line[:k])  # cut anywhere
)
noise = st.binary(max_size=80).map(lambda b: b.replace(b"\r", b"").replace(b"\n", b""))
any_line = st.one_of(commands, near_frames, noise, slcan_frames.map(lambda f: format_frame(f)[:-1]))


@settings(FAST, max_examples=80)
@given(st.lists(any_line, max_size=40))
def test_the_state_machine_never_raises_and_forwards_only_while_open(lines: list[bytes]) -> None:
    device = SlcanDevice()
    for line in lines:
        was_open, listen = device.is_open, device.listen_only
        reply = device.handle_line(line)
        if reply.frame is not None:
            # A frame reaches the CAN side only from an open, transmitting channel, and the
            # host hears z / Z for it.
            assert was_open and not listen and reply.ok
            assert reply.data == (b"Z\r" if reply.frame.is_extended_id else b"z\r")
        if not reply.ok:
            assert reply.data == BEL and reply.frame is None
        else:
            assert reply.data in (b"", CR, b"z\r", b"Z\r") or reply.data[:1] in b"VNF"
            assert reply.data == b"" or reply.data.endswith(CR)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    return [data[a:b] for a, b in zip([0, *points], [*points, len(data)], strict=True)]


# Garbage lines that cannot be taken for a frame: they never start with t, T, r or R.
garbage = noise.filter(lambda b: b[:1] not in (b"t", b"T", b"r", b"R"))


@settings(FAST, max_examples=80)
@given(
    st.lists(st.tuples(st.lists(garbage, max_size=3), slcan_frames), max_size=25),
    st.lists(st.integers(0, 4000), max_size=20),
)
def test_a_stream_of_frames_and_garbage_cut_anywhere_gives_back_the_frames(
    items: list[tuple[list[bytes], Frame]], cuts: list[int]
) -> None:
    """Every valid frame in the stream comes out, in order, exactly; garbage lines are
    answered with BEL (or CR when they happen to be a command) and never become a frame."""
    stream = b"O\r"
    for junk, frame in items:
        stream += b"".join(j + b"\r" for j in junk) + format_frame(frame)
    splitter, device = LineSplitter(), SlcanDevice()
    out: list[Frame] = []
    replies = 0
    for chunk in _chunks(stream, cuts):
        for line in splitter.feed(chunk):
            reply = device.handle_line(line)
            replies += 1
            if reply.frame is not None:
                out.append(reply.frame)
            elif not device.is_open or device.listen_only:
                device.handle_line(b"O")  # a garbage "C" or "L" line: the host reopens
    assert out == [frame for _, frame in items]
    assert replies == stream.count(b"\r") and splitter.pending == 0


# ---------------------------------------------------------------------------- the real pty
@pytest.fixture(scope="module")
def device() -> Iterator[SlcanPtyBus]:
    with SlcanPtyBus() as bus:
        yield bus


@pytest.fixture(scope="module")
def host_fd(device: SlcanPtyBus) -> Iterator[int]:
    fd = os.open(device.slave_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        yield fd
    finally:
        os.close(fd)


def _write(fd: int, data: bytes) -> None:
    view = memoryview(data)
    deadline = time.monotonic() + 2.0
    while view and time.monotonic() < deadline:
        try:
            view = view[os.write(fd, view) :]
        except BlockingIOError:
            select.select([], [fd], [], 0.01)
    assert not view, "the adapter stopped reading"


def _drain(fd: int) -> None:
    while select.select([fd], [], [], 0.01)[0]:
        try:
            if not os.read(fd, 65536):
                return
        except BlockingIOError:
            return


@settings(FAST, max_examples=30, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=600), slcan_frames)
def test_the_pty_adapter_survives_any_bytes_and_still_forwards_the_next_frame(
    device: SlcanPtyBus, host_fd: int, data: bytes, frame: Frame
) -> None:
    """Arbitrary bytes from the host (any length, NULs, over-long lines, half frames), then a
    terminator, an open and one frame: the I/O thread raised nothing and the frame arrives."""
    while device.recv(timeout=0) is not None:  # what earlier garbage put on the CAN side
        pass
    _write(host_fd, data + b"\rO\r" + format_frame(frame))
    want = (frame.arbitration_id, frame.is_extended_id, frame.is_remote_frame, frame.dlc)
    got = None
    deadline = time.monotonic() + 2.0
    while got is None and time.monotonic() < deadline:
        msg = device.recv(timeout=0.2)
        if msg is None:
            continue
        seen = (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc)
        if seen == want and (frame.is_remote_frame or bytes(msg.data) == frame.data):
            got = msg
    _drain(host_fd)
    assert device.stats["errors"] == 0
    assert isinstance(got, can.Message), (data, frame)
