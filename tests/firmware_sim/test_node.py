"""The node firmware over real python-can buses: Sync answers, watchdog, bad crc, faults."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest

from firmware_sim.node import NodeFirmware
from firmware_sim.slcan import SlcanPtyBus
from hil.protocol import Codec, E2EReceiver, E2ESender, E2EStatus, FaultBits, NodeState
from hil.tasks import CARTPOLE

CODEC = Codec()
_channels = itertools.count()


class Harness:
    """A node serving on a virtual bus in a thread, and the controller's end of that bus."""

    def __init__(self, plant: str = "cartpole", **kw: object) -> None:
        channel = f"node-test-{next(_channels)}"
        self.node_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = NodeFirmware(self.node_bus, plant, **kw)  # type: ignore[arg-type]
        self.thread = threading.Thread(target=self.node.serve, kwargs={"max_seconds": 60})
        self.thread.start()
        self.task = self.node.task
        self.cmd = E2ESender(CODEC, self.task.command_message)
        self.rx = E2EReceiver(CODEC, self.task.measurement_message)
        self.counter = 0
        self.heartbeats: list[dict] = []

    def close(self) -> None:
        self.node.stop()
        self.thread.join(timeout=5)
        assert not self.thread.is_alive()
        self.bus.shutdown()
        self.node_bus.shutdown()

    def frames(self, timeout: float) -> Iterator[tuple[str, can.Message, dict]]:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is None:
                return
            try:
                name, values = CODEC.decode(msg)
            except ValueError:
                yield "?", msg, {}
                continue
            if name == "Heartbeat":
                self.heartbeats.append(values)
            yield name, msg, values

    def sync(self, timeout: float = 1.0) -> tuple[E2EStatus, dict | None]:
        """Send Sync, return the E2E status and values of the answer (or (None, None))."""
        c = self.counter
        self.counter = (self.counter + 1) % 256
        self.bus.send(CODEC.encode("Sync", {"counter": c}))
        for name, msg, _ in self.frames(timeout):
            if name == self.task.measurement_message:
                return self.rx.check(msg, expected_sync=c)
        return None, None  # type: ignore[return-value]

    def command(self, signals: dict, enable: int = 1, sync: int | None = None) -> can.Message:
        s = (self.counter - 1) % 256 if sync is None else sync
        msg = self.cmd.frame({**signals, "enable": enable}, s)
        self.bus.send(msg)
        return msg

    def sim_control(self, **signals: float) -> None:
        self.bus.send(CODEC.encode("SimControl", signals))
        time.sleep(0.05)

    def last_heartbeat(self) -> dict:
        """A Heartbeat sent after this call: in lockstep they come every second Sync, so
        Syncs are sent (at most 4) until one arrives."""
        n = len(self.heartbeats)
        for _ in range(4):
            self.sync(timeout=0.3)
            for _ in self.frames(0.05):
                pass
            if len(self.heartbeats) > n:
                return self.heartbeats[-1]
        raise AssertionError("no Heartbeat within 4 Syncs")


@pytest.fixture
def cartpole() -> Iterator[Harness]:
    h = Harness("cartpole", mode="lockstep", seed=0)
    yield h
    h.close()


def test_every_sync_is_answered_with_its_counter(cartpole: Harness):
    for i in range(300):
        status, values = cartpole.sync()
        assert status is E2EStatus.OK, f"cycle {i}: {status}"
        assert values["sync_counter"] == i % 256
        cartpole.command({"force": 0.0})
    cartpole.sync()  # the node handles frames in order: after this answer, all were seen
    assert cartpole.rx.lost == 0
    assert cartpole.node.stats.commands_ok == 300


def test_lockstep_advances_exactly_one_period_per_sync(cartpole: Harness):
    cartpole.sim_control(command=2, state_0=0.0, state_1=0.5)  # x, x_dot
    cartpole.sim_control(command=3, state_2=0.0, state_3=0.0)  # theta, theta_dot -> reset
    _, v0 = cartpole.sync()
    assert v0["cart_position"] == pytest.approx(0.0, abs=1e-4)
    time.sleep(0.2)  # wall time must not matter in lockstep
    _, v1 = cartpole.sync()
    # 0.5 m/s for one 0.05 s period (friction slows it a little).
    assert 0.018 < v1["cart_position"] < 0.026


def test_watchdog_zeroes_the_actuator_and_reports_a_fault(cartpole: Harness):
    for _ in range(5):
        cartpole.sync()
        cartpole.command({"force": 5.0})
    assert cartpole.node.state is NodeState.ACTIVE
    assert cartpole.node.adapter.command == (5.0,)
    for k in range(1, 6):
        cartpole.sync()  # no more commands
        tripped = cartpole.node.state is NodeState.FAULT
        assert tripped == (k > 3), f"after {k} periods without a command"
    assert cartpole.node.adapter.command == (0.0,)
    hb = cartpole.last_heartbeat()
    assert hb["state"] == NodeState.FAULT and hb["faults"] & FaultBits.WATCHDOG
    # Latched: a new enabled command does not restart the actuator ...
    cartpole.sync()
    cartpole.command({"force": 5.0})
    cartpole.sync()
    assert cartpole.node.adapter.command == (0.0,)
    # ... until SimControl clears the fault.
    cartpole.sim_control(command=1, target_node=1)
    assert cartpole.node.state is NodeState.READY


def test_realtime_watchdog_trips_three_periods_after_the_last_command():
    """The wall-clock watchdog (the one docs/safety.md relies on when the controller or its
    adapter disappears): enabled commands every period, then silence. FAULT and a zero
    actuator 3 periods (150 ms) after the last command, not before, within a stated tolerance
    of one period (the node checks every 10 ms; a loaded host delays its thread); then a
    FAULT heartbeat with the watchdog bit."""
    h = Harness("cartpole", mode="realtime", seed=0, noise=False)
    try:
        h.sim_control(command=3, state_2=0.0, state_3=0.0)  # upright, at rest
        for _ in range(10):
            h.sync(timeout=0.2)
            h.command({"force": 2.0})
            last = time.monotonic()
            time.sleep(0.05)
        assert h.node.state is NodeState.ACTIVE and h.node.adapter.command == (2.0,)
        tripped = None
        while time.monotonic() - last < 1.0:
            if h.node.state is NodeState.FAULT:
                tripped = time.monotonic() - last
                break
            time.sleep(0.001)
        period = h.node.period
        assert tripped is not None, "no FAULT within 1 s of silence"
        assert 3 * period - 0.005 <= tripped <= 4 * period, f"tripped after {tripped:.3f} s"
        assert h.node.adapter.command == (0.0,)
        assert h.node.stats.watchdog_trips == 1
        for _ in h.frames(0.3):  # read what queued, then 3 heartbeat periods more
            pass
        hb = h.heartbeats[-1]
        assert hb["state"] == NodeState.FAULT and hb["faults"] & FaultBits.WATCHDOG
    finally:
        h.close()


def test_frames_queued_before_the_stop_are_handled_not_lost():
    """A Sync and its command reach the node's queue, and the stop comes before the node took
    them (the host closed its adapter and sent SIGTERM right after its last command): serve()
    still answers the Sync and counts the command before it returns."""
    channel = f"node-test-{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        node = NodeFirmware(node_bus, "cartpole", seed=0)
        host.send(CODEC.encode("Sync", {"counter": 7}))
        host.send(E2ESender(CODEC, CARTPOLE.command_message).frame({"force": 0.0, "enable": 1}, 7))
        node.stop()
        stats = node.serve(max_seconds=5)
        assert stats.syncs == 1 and stats.answers == 1
        assert stats.commands_ok == 1
    finally:
        host.shutdown()
        node_bus.shutdown()


def test_bad_crc_and_stale_sync_commands_are_ignored_and_counted(cartpole: Harness):
    cartpole.sync()
    cartpole.command({"force": 2.0})
    cartpole.sync()
    good = cartpole.cmd.frame({"force": 7.0, "enable": 1}, (cartpole.counter - 1) % 256)
    data = bytearray(good.data)
    data[1] ^= 0x10
    cartpole.bus.send(
        can.Message(arbitration_id=good.arbitration_id, data=bytes(data), is_extended_id=False)
    )
    cartpole.command({"force": 9.0}, sync=(cartpole.counter + 100) % 256)  # stale
    cartpole.sync()
    assert cartpole.node.stats.bad_crc == 1
    assert cartpole.node.stats.stale_sync == 1
    assert cartpole.node.adapter.command == (2.0,)  # still the last valid command
    hb = cartpole.last_heartbeat()
    assert hb["faults"] & FaultBits.BAD_CRC and hb["faults"] & FaultBits.STALE_SYNC


def test_fault_injection_drop_corrupt_delay_silent_and_clear(cartpole: Harness):
    cartpole.sim_control(command=5, drop_percent=100, corrupt_percent=0, delay_ms=0, silent=0)
    assert all(cartpole.sync(timeout=0.2)[0] is None for _ in range(5))
    cartpole.sim_control(command=5, drop_percent=0, corrupt_percent=100, delay_ms=0, silent=0)
    statuses = [cartpole.sync(timeout=0.3)[0] for _ in range(20)]
    # A corrupted byte is caught by the crc, or (in the crc byte itself) makes it wrong too;
    # either way the controller never gets an OK frame.
    assert E2EStatus.OK not in statuses and None not in statuses
    cartpole.sim_control(command=5, drop_percent=0, corrupt_percent=0, delay_ms=40, silent=0)
    t = time.monotonic()
    assert cartpole.sync()[0] is not None
    assert time.monotonic() - t >= 0.04
    cartpole.sim_control(command=5, drop_percent=0, corrupt_percent=0, delay_ms=0, silent=1)
    n_hb = cartpole.node.stats.heartbeats
    assert all(cartpole.sync(timeout=0.2)[0] is None for _ in range(4))
    assert cartpole.node.stats.heartbeats == n_hb
    cartpole.sim_control(command=6, target_node=0)
    assert cartpole.sync()[0] is E2EStatus.OK


def test_reset_random_uses_the_exploration_distribution_and_seed():
    starts = []
    for _ in range(2):
        h = Harness("cartpole", mode="lockstep", seed=0, noise=False)
        try:
            h.sim_control(command=4, seed=1234)
            h.sim_control(command=0, target_node=1)
            starts.append(h.node.true_state())
        finally:
            h.close()
    np.testing.assert_array_equal(starts[0], starts[1])
    assert np.all(np.abs(starts[0]) <= np.asarray(CARTPOLE.start_spread))
    assert not np.array_equal(starts[0], np.zeros(4))


def test_p3at_odometry_answers_and_drives():
    h = Harness("p3at", mode="lockstep", seed=0)
    try:
        h.sim_control(command=2, state_0=0.0, state_1=0.0)
        h.sim_control(command=3, state_2=0.0, state_3=0.0)
        for _ in range(60):
            status, values = h.sync()
            assert status is E2EStatus.OK
            h.command({"v": 0.2, "omega": 0.0})
        # About 3 s at 0.2 m/s after the wheel lag: 0.5-0.6 m straight ahead.
        assert 0.4 < values["x"] < 0.62 and abs(values["y"]) < 0.05
    finally:
        h.close()


def test_realtime_mode_integrates_on_the_wall_clock():
    h = Harness("cartpole", mode="realtime", seed=0, noise=False)
    h.node.adapter.plant = type(h.node.adapter.plant)(friction=False, noise=False)
    try:
        h.sim_control(command=2, state_0=0.0, state_1=0.3)
        h.sim_control(command=3, state_2=0.0, state_3=0.0)
        _, v0 = h.sync()
        time.sleep(0.3)
        _, v1 = h.sync()
        assert v1["cart_position"] - v0["cart_position"] > 0.03  # moved during the sleep
        hb = [x for x in h.heartbeats]
        assert len(hb) >= 2  # 10 Hz on the wall clock
    finally:
        h.close()


def test_the_wire_carries_the_encoder_counts_exactly():
    """The DBC's scalings are the encoders' resolutions: no second quantisation on the wire."""
    from firmware_sim.plants.cartpole import CartPoleParams

    p = CartPoleParams()
    msg = CODEC.message("CartPoleEncoders")
    assert msg.get_signal_by_name("pole_angle").scale == pytest.approx(p.pole_rad_per_count, 1e-12)
    assert msg.get_signal_by_name("cart_position").scale == pytest.approx(p.cart_m_per_count, 1e-12)
    h = Harness("cartpole", mode="lockstep", seed=3)
    try:
        h.sim_control(command=2, state_0=0.123456, state_1=0.0)
        h.sim_control(command=3, state_2=0.0345, state_3=0.0)
        _, values = h.sync()
        x_meas, th_meas = h.node.adapter.plant.measure()
        assert values["cart_position"] == pytest.approx(x_meas, abs=1e-12)
        assert values["pole_angle"] == pytest.approx(th_meas, abs=1e-12)
    finally:
        h.close()


@pytest.mark.parametrize(
    "pose",
    [(100.0, 0.5, 3.1414), (-90.0, -0.5, -3.1415), (0.0, 9.0, 7.0)],
    ids=["x-beyond-range-theta-near-pi", "negative-wrap", "y-clipped-theta-unwrapped"],
)
def test_p3at_odometry_frames_hold_any_pose(pose):
    h = Harness("p3at", mode="lockstep", seed=0, noise=False)
    try:
        h.node.adapter.plant.reset(np.array(pose))
        h.node._fresh = True
        status, values = h.sync()
        assert status is E2EStatus.OK
        assert -81.92 <= values["x"] < 81.92 and -8.192 <= values["y"] <= 8.191
        assert -np.pi <= values["theta"] < np.pi
        assert np.cos(values["theta"]) == pytest.approx(np.cos(pose[2]), abs=2e-3)
        assert h.node.stats.extra.get("encode_errors", 0) == 0
    finally:
        h.close()


# --------------------------------------------------------------------------- answer first
def test_lockstep_trajectory_is_the_plant_advanced_one_period_per_sync():
    """The node integrates a cycle's period when its command arrives (ahead of the Sync),
    and undoes that when a second command or a SimControl comes first: the answers are
    still exactly those of the plant driven directly, one ``advance(period)`` per Sync after
    the last command of the cycle, the first Sync after a reset sampling the reset state."""
    from firmware_sim.plants import get_plant

    seed = 5
    h = Harness("cartpole", mode="lockstep", seed=seed)
    ref = get_plant("cartpole").node_plant(np.random.default_rng(seed), noise=True)
    period = h.node.period
    try:
        start = [0.01, 0.05, 0.02, 0.0]
        h.sim_control(command=2, state_0=start[0], state_1=start[1])
        h.sim_control(command=3, state_2=start[2], state_3=start[3])
        ref.reset(np.asarray(start))
        fresh = True
        for k in range(60):
            status, values = h.sync()
            if not fresh:
                ref.advance(period)
            fresh = False
            assert status is E2EStatus.OK and values is not None, k
            expected = ref.sample()
            for name, value in expected.items():
                assert values[name] == pytest.approx(value, abs=1e-9), (k, name)
            force = round(3.0 * np.sin(0.7 * k), 2)
            h.command({"force": force})
            ref.apply({"force": force, "enable": 1})
            if k % 7 == 3:  # a second valid command in the cycle: the one that counts
                h.command({"force": -force})
                ref.apply({"force": -force, "enable": 1})
            elif k == 20:  # a reset right after the command
                h.sim_control(command=2, state_0=-0.02, state_1=0.0)
                h.sim_control(command=3, state_2=-0.01, state_3=0.1)
                ref.reset(np.asarray([-0.02, 0.0, -0.01, 0.1]))
                fresh = True
            elif k == 40:  # a reseed right after the command: a new plant, new noise
                h.sim_control(command=4, seed=77)
                ref.rng = np.random.default_rng(77)
                ref.make()
        stats = h.node.stats
        assert stats.advanced_at_command >= 45  # most periods integrated ahead of the Sync
        assert stats.ahead_undone >= 10  # the second commands, the reset and the reseed
        assert stats.advanced_at_sync <= 3  # the cycles whose early advance was undone
    finally:
        h.close()


def _slcan_node(plant: str, **kw: object) -> tuple[SlcanPtyBus, NodeFirmware, threading.Thread]:
    bus = SlcanPtyBus(io_thread=False)
    node = NodeFirmware(bus, plant, **kw)  # type: ignore[arg-type]
    thread = threading.Thread(target=node.serve, kwargs={"max_seconds": 60})
    thread.start()
    return bus, node, thread


def _realtime_answers_over_the_slcan_pty(seed: int, n: int = 40) -> tuple[Any, np.ndarray]:
    """``n`` Syncs to a realtime node behind the SLCAN pty, each answered before the next
    goes out after a random 5-30 ms: its stats, and how long it integrated per answer (us)."""
    bus, node, thread = _slcan_node("cartpole", mode="realtime", seed=seed)
    host = can.Bus(interface="slcan", channel=bus.slave_path, sleep_after_open=0)
    rx = E2EReceiver(CODEC, CARTPOLE.measurement_message)
    rng = np.random.default_rng(seed)
    try:
        for c in range(n):
            host.send(CODEC.encode("Sync", {"counter": c}))
            deadline = time.monotonic() + 1.0
            status = None
            while status is None and time.monotonic() < deadline:
                msg = host.recv(0.1)
                if msg is not None and msg.arbitration_id == rx.frame_id:
                    status, _ = rx.check(msg, expected_sync=c)
            assert status is E2EStatus.OK, c
            time.sleep(float(rng.uniform(0.005, 0.03)))
    finally:
        host.shutdown()
        node.stop()
        thread.join(timeout=5)
        bus.shutdown()
    stats = node.stats.summarize()
    assert stats.answers == n and len(stats.answer_times_us()) == n
    integrated = np.asarray(stats.integrated_times_us())
    assert integrated.max() == stats.sync_integrated_us_max > 0
    assert 0 < stats.answer_us_p50 <= stats.answer_us_p99 <= stats.answer_us_max < 50_000
    return stats, integrated


def test_realtime_answers_over_the_slcan_pty_integrate_at_most_a_tick_before_answering():
    """Realtime behind the SLCAN pty (``io_thread=False``, as ``firmware-sim serve`` runs
    it), a python-can ``slcan`` host: the node keeps the plant integrated near the wall
    clock, so between a Sync's arrival and its answer it integrates only the rest of a tick
    (REALTIME_TICK, 1 ms; a 10 ms idle wait would leave up to 10 ms, its median near 5 ms),
    and it measures its answer times.

    The 75th percentile, not the maximum, and up to 3 runs of 40 Syncs, one of which must
    hold: on a loaded host the node's thread is now and then not scheduled for some ms,
    which a run of 40 can catch more than 10 times. A node that idles longer than a tick
    fails all three."""
    from firmware_sim.node import REALTIME_TICK

    limit_us = 1.5 * REALTIME_TICK * 1e6
    runs = []
    for seed in range(3):
        _, integrated = _realtime_answers_over_the_slcan_pty(seed)
        runs.append(float(np.percentile(integrated, 75)))
        if runs[-1] <= limit_us:
            return
    raise AssertionError(f"75th percentile of the integration per answer, 3 runs: {runs} us")


@pytest.mark.parametrize("transport", ["virtual", "slcan-pty"])
def test_realtime_answer_carries_the_state_at_the_syncs_arrival(transport: str):
    """A cart coasting at 0.3 m/s (no friction, no noise, no force, pole upright): the
    positions answered differ by 0.3 m/s times the time between the Syncs' sends, within
    one integration substep (1 ms) and the encoder's quantum: the node samples the plant at
    each Sync's arrival, not whenever it gets round to it. (The send time is bracketed by a
    clock read before and after the send: a host thread descheduled in between widens it.)

    Up to 3 runs of 15 Syncs, one of which must hold: on a loaded host the node's read of
    the line now and then comes some ms after the send. A node that samples late fails all
    three."""
    runs = []
    for _ in range(3):
        ok, why = _coasting_answers(transport)
        if ok:
            return
        runs.append(why)
    raise AssertionError(f"3 runs, each with an answer off the state at its Sync: {runs}")


def _coasting_answers(transport: str) -> tuple[bool, Any]:
    """One run of the test above: whether every answer was within the tolerance, and the
    offsets from the ideal and the send brackets."""
    from firmware_sim.plants.cartpole import CartPole

    v = 0.3
    if transport == "virtual":
        h = Harness("cartpole", mode="realtime", seed=0, noise=False)
        node, send, recv, close = h.node, h.bus.send, h.bus.recv, h.close
    else:
        bus, node, thread = _slcan_node("cartpole", mode="realtime", seed=0, noise=False)
        host = can.Bus(interface="slcan", channel=bus.slave_path, sleep_after_open=0)

        def close() -> None:
            host.shutdown()
            node.stop()
            thread.join(timeout=5)
            bus.shutdown()

        send, recv = host.send, host.recv
    try:
        node.adapter.plant = CartPole(friction=False, noise=False)
        send(CODEC.encode("SimControl", {"command": 2, "state_0": -0.1, "state_1": v}))
        send(CODEC.encode("SimControl", {"command": 3, "state_2": 0.0, "state_3": 0.0}))
        time.sleep(0.05)
        rx = E2EReceiver(CODEC, CARTPOLE.measurement_message)
        before, after, xs = [], [], []
        for c in range(15):
            sync = CODEC.encode("Sync", {"counter": c})
            before.append(time.time())
            send(sync)
            after.append(time.time())
            values = None
            deadline = time.monotonic() + 1.0
            while values is None and time.monotonic() < deadline:
                msg = recv(0.1)
                if msg is not None and msg.arbitration_id == rx.frame_id:
                    _, values = rx.check(msg, expected_sync=c)
            assert values is not None, c
            xs.append(values["cart_position"])
            time.sleep(0.02)
    finally:
        close()
    quantum = CODEC.message("CartPoleEncoders").get_signal_by_name("cart_position").scale
    moved = np.asarray(xs) - xs[0]
    tb, ta = np.asarray(before), np.asarray(after)
    # One substep; over the pty also the node's read of the line, which a busy host (CI)
    # delays by a millisecond or two after the host's send.
    tol = v * (1e-3 if transport == "virtual" else 3e-3) + 2 * quantum
    assert moved[-1] > 0.05
    low, high = v * (tb - ta[0]) - tol, v * (ta - tb[0]) + tol
    ok = bool(np.all((low <= moved) & (moved <= high)))
    return ok, (moved - v * (tb - tb[0]), ta - tb)


@pytest.mark.parametrize("plant", ["cartpole", "p3at", "pendulum"])
def test_the_node_answers_through_the_codec_with_its_sender(plant: str):
    """The node's answer is ``E2ESender.frame`` of its plant's sample: the bytes of a sender
    of the same message with the same alive counter, the counter rising once per answer."""
    channel = f"node-test-{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=channel)
    host = can.Bus(interface="virtual", channel=channel)
    try:
        node = NodeFirmware(bus, plant, seed=0)
        reference = E2ESender(CODEC, node.task.measurement_message)
        for counter in (0, 1, 255, 7):
            before = node.sender.alive
            node.handle(CODEC.encode("Sync", {"counter": counter}))
            got = host.recv(1.0)
            while got is not None and got.arbitration_id != reference.codec.frame_id(
                node.task.measurement_message
            ):
                got = host.recv(1.0)  # a heartbeat (every second Sync in lockstep)
            assert got is not None and node.sender.alive == (before + 1) & 0xFF
            reference.alive = before
            expected = reference.frame(node.adapter.sample(), counter)
            assert bytes(got.data) == bytes(expected.data)
    finally:
        host.shutdown()
        bus.shutdown()
