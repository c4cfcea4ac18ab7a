"""The emulated SLCAN adapter: the pure parser and state machine, the raw pty, and a real
python-can ``slcan`` host talking to it."""

from __future__ import annotations

import os
import queue
import select
import threading
import time
from collections.abc import Callable, Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import slcan_frames

from firmware_sim.slcan import (
    BEL,
    CR,
    MAX_LINE_LENGTH,
    Command,
    Frame,
    Kind,
    LineSplitter,
    SlcanDevice,
    SlcanPtyBus,
    format_frame,
    parse_line,
)

HOST_TIMEOUT = 2.0  # upper bound for any single wait on the pty; tests normally take ms


# --------------------------------------------------------------------------- fixtures
def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Fail a test that leaves a thread running or a file descriptor open."""
    threads, fds = threading.active_count(), _open_fds()
    yield
    targets = {}
    for fd in _open_fds() - fds:
        try:
            targets[fd] = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # the fd listdir itself held, closed again by now
            continue
    assert not targets, f"leaked fds: {targets}"
    assert threading.active_count() == threads, [t.name for t in threading.enumerate()]


class InlinePump:
    """An ``io_thread=False`` adapter with a receiver that is always in ``recv()``, as the
    node's serve loop is: a thread calls ``recv()`` and keeps the frames for this object's
    ``recv()``; everything else is the bus itself."""

    def __init__(self, bus: SlcanPtyBus) -> None:
        self.bus = bus
        self.frames: queue.Queue[can.Message] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="inline-pump")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():  # bounded by close()
            msg = self.bus.recv(0.005)
            if msg is not None:
                self.frames.put(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        try:
            return self.frames.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=HOST_TIMEOUT)
        self.bus.shutdown()

    def __getattr__(self, name: str) -> object:
        return getattr(self.bus, name)


@pytest.fixture(params=["io-thread", "inline"])
def device(request: pytest.FixtureRequest) -> Iterator[SlcanPtyBus]:
    """The adapter in both modes: with its I/O thread, and with ``io_thread=False`` behind
    a receiver that is always in ``recv()`` (:class:`InlinePump`)."""
    if request.param == "io-thread":
        with SlcanPtyBus() as bus:
            yield bus
        return
    pump = InlinePump(SlcanPtyBus(io_thread=False))
    try:
        yield pump  # type: ignore[misc]
    finally:
        pump.close()


def open_host(path: str) -> can.BusABC:
    return can.Bus(interface="slcan", channel=path, sleep_after_open=0)


@pytest.fixture
def host(device: SlcanPtyBus) -> Iterator[can.BusABC]:
    bus = open_host(device.slave_path)
    try:
        yield bus
    finally:
        bus.shutdown()  # once only: python-can 4.6.1 slcan raises on a second shutdown


class RawHost:
    """The slave end opened directly: bytes in, bytes out, no python-can in between."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)

    def close(self) -> None:
        os.close(self.fd)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + HOST_TIMEOUT
        while view and time.monotonic() < deadline:
            try:
                view = view[os.write(self.fd, view) :]
            except BlockingIOError:
                select.select([], [self.fd], [], 0.01)
        assert not view, "the adapter stopped reading"

    def read(self, n: int, timeout: float = HOST_TIMEOUT) -> bytes:
        """Read exactly n bytes (fewer only if the timeout passes)."""
        out = bytearray()
        deadline = time.monotonic() + timeout
        while len(out) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            if select.select([self.fd], [], [], left)[0]:
                try:
                    out += os.read(self.fd, n - len(out))
                except BlockingIOError:
                    continue
        return bytes(out)

    def exchange(self, data: bytes, reply_len: int) -> bytes:
        self.write(data)
        reply = self.read(reply_len)
        extra = self.read(1, timeout=0.02)  # nothing more should follow
        return reply + extra


@pytest.fixture
def raw(device: SlcanPtyBus) -> Iterator[RawHost]:
    host = RawHost(device.slave_path)
    try:
        yield host
    finally:
        host.close()


def wait_for(predicate: Callable[[], bool], timeout: float = HOST_TIMEOUT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def recv_n(bus: can.BusABC, n: int, timeout: float = HOST_TIMEOUT) -> list[can.Message]:
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=max(0.001, deadline - time.monotonic()))
        if msg is not None:
            out.append(msg)
    return out


# --------------------------------------------------------------------------- parser
@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b"O", Command(Kind.OPEN)),
        (b"L", Command(Kind.LISTEN)),
        (b"C", Command(Kind.CLOSE)),
        (b"V", Command(Kind.VERSION)),
        (b"N", Command(Kind.SERIAL)),
        (b"F", Command(Kind.STATUS)),
        (b"", Command(Kind.EMPTY)),
        *[(b"S%d" % n, Command(Kind.BITRATE, n)) for n in range(9)],
        (b"S9", None),
        (b"S", None),
        (b"S10", None),
        (b"s031C", Command(Kind.BTR, 0x031C)),
        (b"s031c", Command(Kind.BTR, 0x031C)),
        (b"s03", None),
        (b"s03G1", None),
        (b"s 31C", None),
        (b"Z0", Command(Kind.TIMESTAMP, 0)),
        (b"Z1", Command(Kind.TIMESTAMP, 1)),
        (b"Z2", None),
        (b"OO", None),
        (b"o", None),
        (b"t1232AABB", Command(Kind.FRAME, frame=Frame(0x123, False, False, 2, b"\xaa\xbb"))),
        (b"t7ff0", Command(Kind.FRAME, frame=Frame(0x7FF, False, False, 0, b""))),
        (b"t8000", None),  # 11-bit id out of range
        (b"t1239001122334455667788", None),  # DLC 9
        (b"t1232AAB", None),  # odd data length
        (b"t1232AABBCC", None),  # more data than the DLC says
        (b"t1232AAGG", None),  # bad hex
        (b"t1232 AAB", None),  # int()/fromhex() would accept the space
        (b"t+122AABB", None),
        (b"t1_22AABB", None),
        (b"t123", None),
        (
            b"T1FFFFFFF8" + b"00" * 8,
            Command(Kind.FRAME, frame=Frame(0x1FFFFFFF, True, False, 8, bytes(8))),
        ),
        (b"T200000000", None),  # 29-bit id out of range
        (b"r1238", Command(Kind.FRAME, frame=Frame(0x123, False, True, 8, b""))),
        (b"r1232AA", None),  # remote frames carry no data
        (b"r1239", None),
        (b"R000001233", Command(Kind.FRAME, frame=Frame(0x123, True, True, 3, b""))),
        (b"R00000123", None),
        (b"\x00\xff", None),
    ],
    ids=repr,
)
def test_parse_line(line: bytes, expected: Command | None) -> None:
    assert parse_line(line) == expected


@settings(max_examples=300)
@given(st.binary(max_size=40))
def test_parse_line_never_raises_and_frames_reformat_to_the_same_line(line: bytes) -> None:
    cmd = parse_line(line)
    if cmd is not None and cmd.frame is not None:
        assert format_frame(cmd.frame) == line[:1] + line[1:].upper() + CR


@given(slcan_frames)
def test_format_then_parse_round_trips(frame: Frame) -> None:
    line = format_frame(frame)
    assert line.endswith(CR) and len(line) <= 27
    assert parse_line(line[:-1]) == Command(Kind.FRAME, frame=frame)


def test_format_frame_examples_and_timestamps() -> None:
    std = can.Message(arbitration_id=0x12, data=b"\x01\xab", is_extended_id=False)
    assert format_frame(std) == b"t0122" + b"01AB\r"
    assert format_frame(std, timestamp_ms=0x1234) == b"t012201AB1234\r"
    assert format_frame(std, timestamp_ms=60_000 + 5) == b"t012201AB0005\r"  # wraps each minute
    ext = can.Message(arbitration_id=0x1ABCDE, is_remote_frame=True, dlc=4)
    assert format_frame(ext) == b"R001ABCDE4\r"
    rtr = can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=0)
    assert format_frame(rtr) == b"r7FF0\r"


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=1, is_fd=True, data=bytes(12)),
        can.Message(arbitration_id=1, is_error_frame=True),
        can.Message(arbitration_id=0x800, is_extended_id=False),
        can.Message(arbitration_id=0x2000_0000, is_extended_id=True),
        can.Message(arbitration_id=1, dlc=9, data=bytes(9), check=False),
    ],
    ids=["fd", "error-frame", "std-id-too-big", "ext-id-too-big", "dlc-9"],
)
def test_format_frame_rejects_what_slcan_cannot_carry(msg: can.Message) -> None:
    with pytest.raises(ValueError):
        format_frame(msg)


# --------------------------------------------------------------------------- splitter
def _chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    return [data[a:b] for a, b in zip([0, *points], [*points, len(data)], strict=True)]


@settings(max_examples=300)
@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=12))
def test_splitter_is_chunking_invariant_and_never_raises(data: bytes, cuts: list[int]) -> None:
    whole = LineSplitter().feed(data)
    splitter, device = LineSplitter(), SlcanDevice()
    parts: list[bytes | None] = []
    for chunk in _chunked(data, cuts):
        parts += splitter.feed(chunk)
    assert parts == whole
    for line in parts:
        assert line is None or (len(line) <= MAX_LINE_LENGTH and b"\r" not in line)
        reply = device.handle_line(line)
        assert reply.data in (b"", BEL, CR, b"z\r", b"Z\r") or reply.data[:1] in b"VNF"
    assert splitter.pending <= MAX_LINE_LENGTH


@settings(max_examples=300)
@given(st.binary(max_size=300), slcan_frames, st.lists(st.integers(0, 400), max_size=12))
def test_a_frame_after_any_garbage_and_a_cr_is_parsed(
    garbage: bytes, frame: Frame, cuts: list[int]
) -> None:
    stream = garbage + b"\r" + format_frame(frame)
    splitter = LineSplitter()
    lines: list[bytes | None] = []
    for chunk in _chunked(stream, cuts):
        lines += splitter.feed(chunk)
    assert lines[-1] is not None
    assert parse_line(lines[-1]) == Command(Kind.FRAME, frame=frame)
    assert splitter.pending == 0


def test_splitter_overlong_line_is_reported_once_and_the_next_line_survives() -> None:
    splitter = LineSplitter(max_length=8)
    assert splitter.feed(b"A" * 5) == []
    assert splitter.feed(b"A" * 5) == []  # now 10 > 8: discarding
    assert splitter.feed(b"B" * 100) == []
    assert splitter.feed(b"\rV\n\r") == [None, b"V", b""]
    assert splitter.overlong_lines == 1 and splitter.discarded_bytes == 110
    assert splitter.feed(b"12345678\r") == [b"12345678"]  # exactly the cap is kept


# --------------------------------------------------------------------------- state machine
def test_device_replies_follow_lawicel() -> None:
    dev = SlcanDevice(hardware_version=1, software_version=2, serial_number="AB12")

    def reply(line: bytes | None) -> bytes:
        return dev.handle_line(line).data

    assert reply(b"t1230") == BEL  # frame while closed
    assert reply(b"F") == BEL  # status only while open
    assert reply(b"S9") == BEL
    assert reply(b"S6") == CR and dev.bitrate == 500_000
    assert reply(b"s031C") == CR and dev.btr == 0x031C and dev.bitrate is None
    assert reply(b"Z1") == CR and dev.timestamps
    assert reply(b"V") == b"V0102\r"
    assert reply(b"N") == b"NAB12\r"
    assert reply(b"O") == CR and dev.is_open and not dev.listen_only
    assert reply(b"O") == CR  # repeated O (python-can sends two)
    assert reply(b"S4") == BEL and dev.btr == 0x031C  # S/s/Z only while closed
    assert reply(b"s0014") == BEL
    assert reply(b"Z0") == BEL and dev.timestamps
    accepted = dev.handle_line(b"t1231FF")
    assert accepted == (b"z\r", Frame(0x123, False, False, 1, b"\xff"), True)
    assert reply(b"r1230") == b"z\r"
    assert reply(b"T000001230") == b"Z\r"
    assert reply(b"R000001230") == b"Z\r"
    assert reply(b"t1239" + b"00" * 9) == BEL  # DLC 9
    assert reply(None) == BEL  # an over-long line
    assert reply(b"") == b""  # a bare terminator: silent
    assert reply(b"F") == b"F00\r"
    dev.raise_flags(0x09)
    assert reply(b"F") == b"F09\r"
    assert reply(b"F") == b"F00\r"  # reading clears
    assert reply(b"C") == CR and not dev.is_open
    assert reply(b"C") == CR
    assert reply(b"L") == CR and dev.is_open and dev.listen_only
    assert dev.handle_line(b"t1230") == (BEL, None, False)  # listen-only cannot transmit
    assert dev.forward(can.Message(arbitration_id=1, is_extended_id=False)) is not None


def test_device_validates_its_identity() -> None:
    with pytest.raises(ValueError, match=r"0\.\.99"):
        SlcanDevice(software_version=100)
    with pytest.raises(ValueError, match="serial_number"):
        SlcanDevice(serial_number="ABC")


def test_device_timestamps_use_its_clock() -> None:
    now = [100.0]
    dev = SlcanDevice(timestamps=True, clock=lambda: now[0])
    dev.handle_line(b"O")
    now[0] += 61.5  # 61 500 ms after power-up: 1 500 = 0x05DC after the minute wrap
    line = dev.forward(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
    assert line == b"t010101" + b"05DC\r"


# --------------------------------------------------------------------------- raw pty
@pytest.mark.parametrize(
    ("sent", "reply"),
    [
        (b"V\r", b"V1013\r"),
        (b"N\r", b"NCRP1\r"),
        (b"O\rO\r", b"\r\r"),
        (b"L\r", b"\r"),
        (b"C\r", b"\r"),
        (b"S6\r", b"\r"),
        (b"S9\r", BEL),
        (b"s031C\r", b"\r"),
        (b"Z1\rZ0\r", b"\r\r"),
        (b"F\r", BEL),
        (b"O\rF\r", b"\rF00\r"),
        (b"t1230\r", BEL),  # closed
        (b"O\rt1232AABB\rT123456781AA\rr1230\rR000000010\r", b"\rz\rZ\rz\rZ\r"),
        (b"O\rt12391122334455667788AA\r", b"\r" + BEL),
        (b"O\rt12G0\r", b"\r" + BEL),
        (b"A" * 200 + b"\r", BEL),  # over-long: a single BEL
        (b"V\r\n", b"V1013\r"),  # CR LF: the empty line is silent
        (b"V\n", b"V1013\r"),
        (b"\x00\xff\x1b[2J\rV\r", BEL + b"V1013\r"),
    ],
    ids=repr,
)
def test_replies_through_the_pty(
    device: SlcanPtyBus, raw: RawHost, sent: bytes, reply: bytes
) -> None:
    assert raw.exchange(sent, len(reply)) == reply


def test_partial_lines_across_writes_and_frames_reach_recv(
    device: SlcanPtyBus, raw: RawHost
) -> None:
    assert raw.exchange(b"O\r", 1) == b"\r"
    for piece in (b"t1", b"2", b"32AA", b"BB", b"\rT000"):
        raw.write(piece)
        time.sleep(0.005)  # let the adapter read each piece on its own
    raw.write(b"00ABC0\r")
    assert raw.read(4) == b"z\rZ\r"
    first, second = device.recv(HOST_TIMEOUT), device.recv(HOST_TIMEOUT)
    assert first is not None and second is not None
    assert (first.arbitration_id, first.is_extended_id, bytes(first.data)) == (
        0x123,
        False,
        b"\xaa\xbb",
    )
    assert (second.arbitration_id, second.is_extended_id, second.dlc) == (0xABC, True, 0)
    assert abs(first.timestamp - time.time()) < 5
    assert device.stats["frames_in"] == 2


def test_timestamps_on_the_wire(device: SlcanPtyBus, raw: RawHost) -> None:
    assert raw.exchange(b"Z1\rO\r", 2) == b"\r\r"
    device.send(can.Message(arbitration_id=0x321, data=b"\x42", is_extended_id=False))
    line = raw.read(12)
    assert line[:7] == b"t321142" and line[-1:] == b"\r"
    assert int(line[7:11], 16) < 60_000
    assert raw.exchange(b"C\rZ0\rO\r", 3) == b"\r\r\r"
    device.send(can.Message(arbitration_id=0x321, data=b"\x42", is_extended_id=False))
    assert raw.read(8) == b"t321142\r"


def test_frames_sent_while_closed_are_dropped_and_counted(device: SlcanPtyBus) -> None:
    device.send(can.Message(arbitration_id=1, is_extended_id=False))  # no host at all
    assert device.stats["dropped_closed"] == 1 and device.stats["frames_out"] == 0
    with pytest.raises(ValueError):
        device.send(can.Message(arbitration_id=1, is_fd=True))


def test_a_host_that_does_not_read_costs_no_blocking_and_no_torn_lines() -> None:
    with SlcanPtyBus(tx_queue_size=50) as device:
        raw = RawHost(device.slave_path)
        try:
            assert raw.exchange(b"O\r", 1) == b"\r"
            n = 3000  # about 66 kB: more than the pty buffer plus 50 queued lines
            start = time.monotonic()
            for i in range(n):
                device.send(can.Message(arbitration_id=0x100, data=i.to_bytes(8, "big")))
            assert time.monotonic() - start < 2.0  # send() never waits for the host
            # the pty is full, and so is the FIFO (plus, maybe, the rest of a torn line)
            assert wait_for(lambda: device.tx_pending in (50, 51)), device.tx_pending
            stats = device.stats
            assert stats["dropped_out"] > 0
            assert stats["frames_out"] + device.tx_pending + stats["dropped_out"] == n
            # drain: every line the host sees is whole, and in order
            seen: list[int] = []
            splitter = LineSplitter()
            for _ in range(10_000):  # bounded
                data = raw.read(4096, timeout=0.1)
                if not data:
                    break
                for line in splitter.feed(data):
                    cmd = parse_line(line) if line is not None else None
                    assert cmd is not None and cmd.frame is not None, line
                    seen.append(int.from_bytes(cmd.frame.data, "big"))
            assert splitter.pending == 0
            assert seen == sorted(seen) and seen[0] == 0
            assert len(seen) == n - device.stats["dropped_out"]
            # the overrun shows in the F flags once, then clears
            assert raw.exchange(b"F\r", 4) == b"F09\r"
            assert raw.exchange(b"F\r", 4) == b"F00\r"
        finally:
            raw.close()


def test_close_drops_the_queued_frames(device: SlcanPtyBus, raw: RawHost) -> None:
    assert raw.exchange(b"O\r", 1) == b"\r"
    for _ in range(2000):  # fill the pty and queue the rest
        device.send(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))
    assert wait_for(lambda: device.tx_pending > 0)
    raw.write(b"C\r")
    assert wait_for(lambda: not device.is_open)
    stats = device.stats
    assert wait_for(lambda: device.tx_pending <= 2)  # only a torn-line rest and the reply
    assert stats["dropped_closed"] > 0
    assert stats["frames_out"] + stats["dropped_closed"] + device.tx_pending >= 2000


# --------------------------------------------------------------------------- python-can host
@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x000, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\xff" * 8, is_extended_id=True),
        can.Message(arbitration_id=0x055, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, is_remote_frame=True, dlc=8),
    ],
    ids=["std", "std-8", "std-empty", "ext", "std-remote", "ext-remote"],
)
def test_python_can_host_frames_arrive_at_the_device(
    device: SlcanPtyBus, host: can.BusABC, msg: can.Message
) -> None:
    host.send(msg)
    got = device.recv(HOST_TIMEOUT)
    assert got is not None
    assert got.equals(msg, timestamp_delta=None, check_channel=False)
    assert device.recv(0) is None


@pytest.mark.parametrize("timestamps", [False, True], ids=["no-timestamps", "timestamps"])
def test_device_frames_arrive_at_the_python_can_host(timestamps: bool) -> None:
    sent = [
        can.Message(arbitration_id=0x120, data=b"\x10\x20", is_extended_id=False),
        can.Message(arbitration_id=0x1234567, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=2),
        can.Message(arbitration_id=0x00ABCDEF, is_extended_id=True, is_remote_frame=True, dlc=0),
    ]
    with SlcanPtyBus(timestamps=timestamps) as device:
        host = open_host(device.slave_path)
        try:
            assert wait_for(lambda: device.is_open)
            for msg in sent:
                device.send(msg)
            got = recv_n(host, len(sent))
        finally:
            host.shutdown()
        assert wait_for(lambda: not device.is_open)  # python-can's shutdown sends C
    assert len(got) == len(sent)
    for a, b in zip(sent, got, strict=True):
        assert b.equals(a, timestamp_delta=None, check_channel=False), (a, b)


def test_version_and_serial_number_through_python_can(host: can.BusABC) -> None:
    assert host.get_version(HOST_TIMEOUT) == (10, 13)  # type: ignore[attr-defined]
    assert host.get_serial_number(HOST_TIMEOUT) == "CRP1"  # type: ignore[attr-defined]


def test_python_can_opens_with_a_bitrate_and_a_baud_rate(device: SlcanPtyBus) -> None:
    # "@250000" is a non-standard baud rate (pyserial's BOTHER path); a pty accepts any
    bus = can.Bus(
        interface="slcan",
        channel=device.slave_path + "@250000",
        sleep_after_open=0,
        bitrate=250_000,
    )
    try:
        assert wait_for(lambda: device.is_open and device.device.bitrate == 250_000)
        # C, S5, an empty line (no data bitrate), O, O: nothing answered with BEL
        assert wait_for(lambda: device.stats["lines_in"] == 5)
        assert device.stats["bel_replies"] == 0
    finally:
        bus.shutdown()


def test_a_thousand_frames_each_way_without_loss(device: SlcanPtyBus, host: can.BusABC) -> None:
    n = 1000
    start = time.monotonic()
    for i in range(n):
        host.send(can.Message(arbitration_id=i & 0x7FF, data=i.to_bytes(4, "big")))
    got_in = recv_n(device, n)
    for i in range(n):
        device.send(can.Message(arbitration_id=0x1000 + i, data=i.to_bytes(8, "big")))
    got_out = recv_n(host, n, timeout=10.0)
    elapsed = time.monotonic() - start
    assert [int.from_bytes(m.data, "big") for m in got_in] == list(range(n))
    assert [m.arbitration_id - 0x1000 for m in got_out] == list(range(n))
    assert elapsed < 10.0
    stats = device.stats
    assert stats["frames_in"] == n and stats["frames_out"] == n
    assert stats["bel_replies"] == stats["dropped_out"] == stats["dropped_replies"] == 0


def test_round_trip_echo(device: SlcanPtyBus, host: can.BusABC) -> None:
    for i in range(100):
        host.send(can.Message(arbitration_id=0x10, data=bytes([i]) * 8, is_extended_id=False))
        echoed = device.recv(HOST_TIMEOUT)
        assert echoed is not None
        device.send(echoed)
        back = host.recv(HOST_TIMEOUT)
        assert back is not None and bytes(back.data) == bytes([i]) * 8


def test_garbage_mid_stream_does_not_stop_the_adapter(
    device: SlcanPtyBus, host: can.BusABC
) -> None:
    other = RawHost(device.slave_path)  # a second writer on the same tty
    try:
        for i in range(30):
            host.send(can.Message(arbitration_id=0x200 + i, data=b"\x01", is_extended_id=False))
            if i % 10 == 5:
                other.write(b"\rgarbage\x00\xff" + b"X" * 300 + b"\rt12\r")
    finally:
        other.close()
    got = recv_n(device, 30)
    assert [m.arbitration_id for m in got] == [0x200 + i for i in range(30)]
    assert device.stats["bel_replies"] >= 6 and device.stats["overlong_lines"] >= 3
    device.send(can.Message(arbitration_id=0x33, data=b"\x33", is_extended_id=False))
    back = host.recv(HOST_TIMEOUT)  # the host skips the BEL replies
    assert back is not None and back.arbitration_id == 0x33


def test_shutdown_twice_and_send_after_shutdown() -> None:
    device = SlcanPtyBus()
    host = open_host(device.slave_path)
    host.shutdown()
    device.shutdown()
    device.shutdown()
    with pytest.raises(can.CanOperationError):
        device.send(can.Message(arbitration_id=1))
    for timeout in (0, 0.01, None):  # recv(None) must not block or spin after shutdown
        with pytest.raises(can.CanOperationError):
            device.recv(timeout)


def test_shutdown_wakes_a_blocked_recv() -> None:
    device = SlcanPtyBus(poll_interval=0.01)
    errors: list[BaseException] = []

    def blocked() -> None:
        try:
            device.recv(None)
        except can.CanOperationError as exc:
            errors.append(exc)

    reader = threading.Thread(target=blocked)
    reader.start()
    time.sleep(0.05)
    device.shutdown()
    reader.join(timeout=HOST_TIMEOUT)
    assert not reader.is_alive() and len(errors) == 1


def test_host_close_and_reopen(device: SlcanPtyBus) -> None:
    first = open_host(device.slave_path)
    try:
        first.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        assert device.recv(HOST_TIMEOUT) is not None
    finally:
        first.shutdown()
    assert wait_for(lambda: not device.is_open)
    device.send(can.Message(arbitration_id=0x2, is_extended_id=False))  # nobody listens
    assert device.stats["dropped_closed"] == 1
    second = open_host(device.slave_path)
    try:
        assert wait_for(lambda: device.is_open)
        second.send(can.Message(arbitration_id=0x3, is_extended_id=False))
        got = device.recv(HOST_TIMEOUT)
        assert got is not None and got.arbitration_id == 0x3
        device.send(can.Message(arbitration_id=0x4, is_extended_id=False))
        back = second.recv(HOST_TIMEOUT)
        assert back is not None and back.arbitration_id == 0x4
    finally:
        second.shutdown()


def test_a_host_that_vanishes_without_c_leaves_nothing_stale(device: SlcanPtyBus) -> None:
    crashed = RawHost(device.slave_path)
    try:
        assert crashed.exchange(b"O\r", 1) == b"\r"
        for i in range(5):
            device.send(can.Message(arbitration_id=0x500 + i, is_extended_id=False))
    finally:
        crashed.close()  # no C: the channel stays open, 5 frames wait in the pty
    assert device.is_open
    host = open_host(device.slave_path)  # pyserial's open flushes the pty input
    try:
        device.send(can.Message(arbitration_id=0x600, is_extended_id=False))
        got = host.recv(HOST_TIMEOUT)
        assert got is not None and got.arbitration_id == 0x600
    finally:
        host.shutdown()


def test_python_can_recv_timeout_zero_returns_none_on_an_ack(
    device: SlcanPtyBus, host: can.BusABC
) -> None:
    """Characterises python-can 4.6.1 (DESIGN.md pitfall): each reply line (here the ``z``
    acknowledging the host's own frame) costs one ``recv(timeout=0)`` that returns None,
    although a frame is queued behind it. Drains must loop with a positive timeout."""
    assert host.recv(timeout=0.05) is None  # eats the CR answering the host's O
    host.send(can.Message(arbitration_id=0x1, is_extended_id=False))
    assert device.recv(HOST_TIMEOUT) is not None
    device.send(can.Message(arbitration_id=0x2, is_extended_id=False))
    time.sleep(0.05)  # both the z ack and the frame are now waiting at the host
    assert host.recv(timeout=0) is None  # the z line
    got = host.recv(timeout=0)
    assert got is not None and got.arbitration_id == 0x2


# --------------------------------------------------------------------------- io_thread=False
def test_inline_mode_answers_the_host_only_inside_recv() -> None:
    """No thread: a host line waits in the pty until recv() runs, which answers it at once
    and returns the frames, the first now and the rest on the next calls."""
    threads = threading.active_count()
    with SlcanPtyBus(io_thread=False) as device:
        assert threading.active_count() == threads
        raw = RawHost(device.slave_path)
        try:
            raw.write(b"V\rN\rO\r")
            time.sleep(0.05)
            assert raw.read(1, timeout=0.05) == b""  # nobody read it yet
            assert device.recv(0) is None
            assert raw.read(len(b"V1013\rNCRP1\r\r")) == b"V1013\rNCRP1\r\r"
            raw.write(b"t1232AABB\rt7FF0\rT1ABCDEF01FF\rgarbage\r" + b"X" * 300 + b"\r")
            got = recv_n(device, 3)
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
                (0x123, b"\xaa\xbb"),
                (0x7FF, b""),
                (0x1ABCDEF0, b"\xff"),
            ]
            assert all(abs(m.timestamp - time.time()) < 5 for m in got)
            assert raw.read(9, timeout=0.5) == b"z\rz\rZ\r" + BEL + BEL
            stats = device.stats
            assert stats["frames_in"] == 3 and stats["bel_replies"] == 2
            assert stats["overlong_lines"] == 1 and stats["cr_replies"] == 6
            assert stats["errors"] == 0
        finally:
            raw.close()


def test_inline_mode_flushes_the_fifo_in_recv() -> None:
    """Lines queued for a host that did not read go out when recv() runs, whole and in
    order; without a recv() nothing moves."""
    with SlcanPtyBus(io_thread=False, tx_queue_size=100) as device:
        raw = RawHost(device.slave_path)
        try:
            raw.write(b"O\r")
            assert device.recv(0.05) is None and raw.read(1) == b"\r"
            n = 800  # more than the pty buffer (some 750 frame lines): the rest is queued
            for i in range(n):
                device.send(can.Message(arbitration_id=0x100, data=i.to_bytes(8, "big")))
            pending = device.tx_pending
            assert pending > 0
            seen: list[int] = []
            splitter = LineSplitter()
            for _ in range(1000):  # bounded
                data = raw.read(4096, timeout=0.02)
                if not data and device.tx_pending == pending and pending:
                    device.recv(0.01)  # the host made room: recv() writes what waits
                pending = device.tx_pending
                for line in splitter.feed(data):
                    cmd = parse_line(line) if line is not None else None
                    assert cmd is not None and cmd.frame is not None, line
                    seen.append(int.from_bytes(cmd.frame.data, "big"))
                if len(seen) == n:
                    break
            assert seen == list(range(n))
            assert device.stats["frames_out"] == n and device.tx_pending == 0
        finally:
            raw.close()


def test_inline_mode_host_close_and_reopen_with_python_can() -> None:
    with SlcanPtyBus(io_thread=False) as device:
        for k in range(2):
            host = open_host(device.slave_path)
            try:
                host.send(can.Message(arbitration_id=0x10 + k, is_extended_id=False))
                got = device.recv(HOST_TIMEOUT)
                assert got is not None and got.arbitration_id == 0x10 + k
                assert device.is_open
                device.send(can.Message(arbitration_id=0x20 + k, is_extended_id=False))
                back = host.recv(HOST_TIMEOUT)
                while back is not None and back.arbitration_id != 0x20 + k:
                    back = host.recv(HOST_TIMEOUT)
                assert back is not None
            finally:
                host.shutdown()  # C
            device.recv(0.05)  # reads the C
            assert not device.is_open
            device.send(can.Message(arbitration_id=0x2, is_extended_id=False))  # closed
        assert device.stats["dropped_closed"] == 2


def test_inline_mode_shutdown_wakes_a_blocked_recv_and_later_calls_raise() -> None:
    device = SlcanPtyBus(io_thread=False, poll_interval=5.0)
    errors: list[BaseException] = []

    def blocked() -> None:
        try:
            device.recv(None)
        except can.CanOperationError as exc:
            errors.append(exc)

    reader = threading.Thread(target=blocked)
    reader.start()
    time.sleep(0.05)
    start = time.monotonic()
    device.shutdown()
    reader.join(timeout=HOST_TIMEOUT)
    assert not reader.is_alive() and len(errors) == 1
    assert time.monotonic() - start < 1.0  # woken by the pipe, not by the 5 s poll
    device.shutdown()
    for timeout in (0, 0.01, None):
        with pytest.raises(can.CanOperationError):
            device.recv(timeout)
    with pytest.raises(can.CanOperationError):
        device.send(can.Message(arbitration_id=1))
