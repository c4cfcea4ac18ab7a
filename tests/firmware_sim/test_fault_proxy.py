"""The fault-injecting proxy, the node's reboot and the SLCAN line noise, over real buses."""

from __future__ import annotations

import itertools
import random
import threading
import time
from collections.abc import Iterator

import can
import pytest

from firmware_sim.faults import FaultProxy, FaultSettings, parse_settings
from firmware_sim.node import NodeFirmware
from firmware_sim.slcan import GARBLE_KINDS, SlcanPtyBus, format_frame, garble_line, parse_line
from hil.protocol import Codec, E2EReceiver, NodeState, crc8_sae_j1850

CODEC = Codec()
_channels = itertools.count()


class Ends:
    """Two ``virtual`` channels joined by a proxy: ``left`` and ``right`` are the users' ends."""

    def __init__(self, **kw: object) -> None:
        n = next(_channels)
        a, b = f"proxy-a-{n}", f"proxy-b-{n}"
        self.left = can.Bus(interface="virtual", channel=a)
        self.right = can.Bus(interface="virtual", channel=b)
        self.proxy = FaultProxy(
            can.Bus(interface="virtual", channel=a),
            can.Bus(interface="virtual", channel=b),
            own_buses=True,
            **kw,  # type: ignore[arg-type]
        ).start()

    def close(self) -> None:
        self.proxy.stop()
        self.left.shutdown()
        self.right.shutdown()


@pytest.fixture
def ends() -> Iterator[object]:
    made: list[Ends] = []

    def make(**kw: object) -> Ends:
        made.append(Ends(**kw))
        return made[-1]

    yield make
    for e in made:
        e.close()


def frames(n: int, can_id: int = 0x180) -> list[can.Message]:
    return [
        can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes([i & 0xFF] * 8))
        for i in range(n)
    ]


def collect(bus: can.BusABC, n: int, timeout: float = 3.0) -> list[can.Message]:
    out: list[can.Message] = []
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        msg = bus.recv(timeout=0.05)
        if msg is not None:
            out.append(msg)
    return out


def send_all(bus: can.BusABC, msgs: list[can.Message], gap: float = 0.0) -> None:
    for m in msgs:
        bus.send(m)
        if gap:
            time.sleep(gap)


def test_frames_pass_untouched_both_ways_in_order(ends):
    e = ends()
    send_all(e.left, frames(50))
    send_all(e.right, frames(30, 0x080))
    got_right, got_left = collect(e.right, 50), collect(e.left, 30)
    assert [m.data for m in got_right] == [m.data for m in frames(50)]
    assert [m.arbitration_id for m in got_left] == [0x080] * 30
    c = e.proxy.counters
    assert c["a_to_b"]["received"] == c["a_to_b"]["forwarded"] == 50
    assert c["b_to_a"]["forwarded"] == 30 and sum(c["a_to_b"].values()) == 100


def test_decisions_are_repeatable_from_the_seed(ends):
    settings = FaultSettings(drop=0.2, duplicate=0.2, flip=0.2)
    runs = []
    for seed in (7, 7, 8):
        e = ends(a_to_b=settings, seed=seed)
        send_all(e.left, frames(200))
        time.sleep(0.3)
        runs.append([(ev.actions, ev.sent) for ev in e.proxy.events("a_to_b")])
    assert len(runs[0]) == 200 and runs[0] == runs[1] and runs[0] != runs[2]


def test_drop_rate_bursts_ids_and_skip(ends):
    e = ends(a_to_b=FaultSettings(drop=0.25, ids={0x180}, skip=10), seed=1)
    send_all(e.left, frames(400) + frames(50, 0x700))
    time.sleep(0.3)
    events = e.proxy.events("a_to_b")
    dropped = [ev for ev in events if "dropped" in ev.actions]
    assert all(ev.arbitration_id == 0x180 and ev.seq >= 10 for ev in dropped)
    assert 60 <= len(dropped) <= 140  # 25% of 390
    assert len(collect(e.right, 1000, timeout=0.5)) == 450 - len(dropped)

    e = ends(a_to_b=FaultSettings(burst_rate=0.05, burst_length=3), seed=2)
    send_all(e.left, frames(300))
    time.sleep(0.3)
    flags = ["burst_dropped" in ev.actions for ev in e.proxy.events("a_to_b")]
    runs = [len(list(g)) for k, g in itertools.groupby(flags) if k]
    assert runs and all(r % 3 == 0 for r in runs)  # back-to-back bursts join up
    e.proxy.burst("a_to_b", 4)
    send_all(e.left, frames(10))
    assert len(collect(e.right, 300 - sum(flags) + 10, timeout=1.0)) == 300 - sum(flags) + 6


def test_latency_is_added_and_keeps_the_order(ends):
    e = ends(a_to_b=FaultSettings(latency=0.05))
    t0 = time.monotonic()
    send_all(e.left, frames(5))
    got = collect(e.right, 5)
    assert time.monotonic() - t0 >= 0.05 and [m.data[0] for m in got] == [0, 1, 2, 3, 4]
    assert e.proxy.counters["a_to_b"]["delayed"] == 5


def test_duplicates_and_reordering(ends):
    e = ends(a_to_b=FaultSettings(duplicate=1.0, ids={0x180}))
    send_all(e.left, frames(3) + frames(1, 0x700))
    assert [m.data[0] for m in collect(e.right, 7)] == [0, 0, 1, 1, 2, 2, 0]

    e = ends(a_to_b=FaultSettings(reorder=1.0, hold_timeout=0.1))
    send_all(e.left, frames(4), gap=0.005)
    assert [m.data[0] for m in collect(e.right, 4)] == [1, 0, 3, 2]  # swapped pairs
    send_all(e.left, frames(1))  # held, and no next frame: out after hold_timeout
    t0 = time.monotonic()
    assert len(collect(e.right, 1)) == 1 and time.monotonic() - t0 >= 0.05
    assert e.proxy.counters["a_to_b"]["hold_expired"] == 1


@pytest.mark.parametrize("bits", [1, 2, 5])
def test_flips_change_exactly_that_many_bits(ends, bits):
    e = ends(a_to_b=FaultSettings(flip=1.0, flip_bits=bits), seed=bits)
    send_all(e.left, frames(20))
    got = collect(e.right, 20)
    for orig, m in zip(frames(20), got, strict=True):
        diff = int.from_bytes(orig.data, "little") ^ int.from_bytes(m.data, "little")
        assert diff.bit_count() == bits


def test_flip_every_flips_every_nth_frame_after_skip(ends):
    e = ends(a_to_b=FaultSettings(flip_every=3, skip=4), seed=1)
    send_all(e.left, frames(20))
    got = collect(e.right, 20)
    changed = [i for i, (o, m) in enumerate(zip(frames(20), got, strict=True)) if o.data != m.data]
    assert changed == [6, 9, 12, 15, 18]  # frames 7, 10, ... : every 3rd after the 4 skipped
    assert e.proxy.counters["a_to_b"]["flipped"] == 5
    assert parse_settings("flip_every=3").flip_every == 3
    with pytest.raises(ValueError, match="flip_every"):
        FaultSettings(flip_every=-1)


def test_the_crc_catches_every_1_and_2_bit_error_and_most_3_bit_ones():
    """CRC-8/SAE-J1850 over the 8-byte frame: Hamming distance 3, so all 1- and 2-bit
    errors are caught; by linearity the missed 3-bit patterns are the same for every frame."""
    rng = random.Random(0)
    frame = bytes(rng.randrange(256) for _ in range(7))
    frame += bytes([crc8_sae_j1850(frame)])
    value = int.from_bytes(frame, "little")
    missed = {}
    for k in (1, 2, 3):
        missed[k] = 0
        for bits in itertools.combinations(range(64), k):
            bad = (value ^ sum(1 << b for b in bits)).to_bytes(8, "little")
            missed[k] += crc8_sae_j1850(bad[:7]) == bad[7]
    assert missed[1] == 0 and missed[2] == 0
    assert missed[3] == 198  # of 41 664: 0.48% (docs/safety.md)


def test_parse_settings():
    s = parse_settings("drop=0.1, latency=0.02,ids=0x180+0x700,burst-length=3,skip=5")
    assert s.drop == 0.1 and s.latency == 0.02 and s.ids == {0x180, 0x700}
    assert s.burst_length == 3 and s.skip == 5
    for bad in ("drop", "speed=1", "drop=x", "drop=2"):
        with pytest.raises(ValueError):
            parse_settings(bad)


# ---------------------------------------------------------------------- the node
def test_reboot_restarts_the_alive_counter_and_passes_boot():
    ch = f"reboot-{next(_channels)}"
    node_bus, bus = (
        can.Bus(interface="virtual", channel=ch),
        can.Bus(interface="virtual", channel=ch),
    )
    node = NodeFirmware(node_bus, "p3at", seed=0)
    t = threading.Thread(target=node.serve, kwargs={"max_seconds": 20})
    t.start()
    rx = E2EReceiver(CODEC, "P3atOdometry")
    try:
        alive, states = [], []
        for k in range(6):
            if k == 3:
                bus.send(CODEC.encode("SimControl", {"command": 7, "target_node": 2}))
            bus.send(CODEC.encode("Sync", {"counter": k}))
            for m in collect(bus, 10, timeout=0.1):
                name, v = CODEC.decode(m)
                if name == "Heartbeat":
                    states.append(int(v["state"]))
                else:
                    alive.append(int(v["alive_counter"]))
                    assert rx.check(m, expected_sync=k)[0].value == "ok"
        assert alive == [0, 1, 2, 0, 1, 2]
        assert NodeState.BOOT in states[states.index(NodeState.READY) + 1 :]
        assert node.stats.reboots == 1 and node.state is NodeState.READY
    finally:
        node.stop()
        t.join(5)
        bus.shutdown()
        node_bus.shutdown()


# ---------------------------------------------------------------------- SLCAN line noise
def test_every_garble_kind_breaks_the_frame_line():
    msg = can.Message(arbitration_id=0x182, is_extended_id=False, data=bytes(range(8)))
    line = format_frame(msg)
    rng = random.Random(0)
    for kind in GARBLE_KINDS:
        bad = garble_line(line, kind, rng)
        assert bad != line
        first = bad.split(b"\r")[0]
        cmd = parse_line(first)
        if kind == "digit":  # still a frame, but another one: the crc is wrong
            assert cmd is not None and cmd.frame is not None and cmd.frame.data != msg.data
        elif kind == "noise_line":
            assert cmd is None and bad.endswith(line)
        elif kind == "lost_cr":
            assert not bad.endswith(b"\r")
        else:
            assert cmd is None, kind


def test_line_noise_reaches_the_host_and_is_counted():
    dev = SlcanPtyBus()
    host = can.Bus(interface="slcan", channel=dev.slave_path, sleep_after_open=0)
    try:
        time.sleep(0.05)
        dev.set_line_noise(1.0, seed=3)
        msg = can.Message(arbitration_id=0x182, is_extended_id=False, data=bytes(8))
        for _ in range(20):
            dev.send(msg)
        errors, intact = 0, 0
        end = time.monotonic() + 2
        while time.monotonic() < end:
            try:
                got = host.recv(timeout=0.05)
            except (ValueError, IndexError, can.CanError):
                errors += 1
                host._buffer.clear()  # type: ignore[attr-defined]  # see hil/loop.py
                continue
            if got is None:
                if errors + intact and time.monotonic() > end - 1.5:
                    break
                continue
            intact += bytes(got.data) == bytes(8)
        assert dev.stats["garbled_lines"] == 20
        assert errors >= 5 and intact < 20
    finally:
        host.shutdown()
        dev.shutdown()
