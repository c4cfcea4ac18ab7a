"""The controller acts only on the frame ids the contract assigns to its node.

A third party on the same virtual bus answers every Sync with frames that are not the
cart-pole node's: the P3-AT's odometry (valid crc and counters, the right sync counter), the
other node's Heartbeat reporting FAULT, SimControl to the other node, the other task's
command, an id outside the contract, the node's own measurement id as an extended frame
carrying a valid but absurd encoder frame, and a remote frame. The run must be the same,
cycle by cycle, as a run without them, and every foreign frame is counted.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest

from firmware_sim.node import NodeFirmware
from hil.estimation import make_estimator
from hil.loop import Controller, ExitCode, LoopConfig
from hil.protocol import Codec, E2ESender, NodeState
from hil.tasks import CARTPOLE

CODEC = Codec()
CYCLES = 150
_channels = itertools.count()


class FeedbackPolicy:
    """A fixed linear state feedback on the three force levels (the loop is under test)."""

    def act(self, state: np.ndarray) -> int:
        u = float(np.array([1.0, 1.5, 18.0, 3.0]) @ state)
        return 2 if u > 0.3 else (0 if u < -0.3 else 1)


class Trace:
    """Observes what the controller did each cycle (the RecorderLike hooks)."""

    def __init__(self) -> None:
        self.cycles: list[tuple[Any, ...]] = []

    def can_frame(self, msg: can.Message, *, rx: bool) -> None:
        pass

    def cycle(self, step: int, t: float, state: Any, measured: Any, action: int | None) -> None:
        st = None if state is None else tuple(np.round(np.asarray(state, float), 12))
        self.cycles.append((step, st, None if measured is None else dict(measured), action))


class Intruder:
    """Answers each Sync with a burst of frames the cart-pole controller must not act on."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.odometry = E2ESender(CODEC, "P3atOdometry")
        self.command = E2ESender(CODEC, "P3atCommand")
        self.fake = E2ESender(CODEC, "CartPoleEncoders")
        self.sent = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def burst(self, sync: int) -> list[can.Message]:
        fake = self.fake.frame({"pole_angle": 1.2, "cart_position": 0.7}, sync)
        fake.is_extended_id = True  # our measurement id, but a 29-bit frame
        return [
            self.odometry.frame({"x": 3.0, "y": -2.0, "theta": 1.0}, sync),
            CODEC.encode("Heartbeat", {"node_id": 2, "state": int(NodeState.FAULT), "faults": 1}),
            CODEC.encode("SimControl", {"command": 0, "target_node": 2}),
            self.command.frame({"v": 1.0, "omega": 1.0, "enable": 1}, sync),
            can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),
            fake,
            can.Message(
                arbitration_id=CODEC.frame_id("Heartbeat"), is_remote_frame=True, dlc=8,
                is_extended_id=False,
            ),
        ]  # fmt: skip

    def _run(self) -> None:
        sync_id = CODEC.frame_id("Sync")
        while not self._stop.is_set():  # bounded by stop()
            msg = self.bus.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == sync_id and not msg.is_extended_id:
                for frame in self.burst(msg.data[0]):
                    self.bus.send(frame)
                    self.sent += 1

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.bus.shutdown()


def run(intruder: bool) -> tuple[dict[str, Any], Trace, int]:
    channel = f"foreign-{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    node = NodeFirmware(node_bus, "cartpole", mode="lockstep", seed=3)
    t = threading.Thread(target=node.serve, kwargs={"max_seconds": 60})
    t.start()
    other = Intruder(channel) if intruder else None
    trace = Trace()
    try:
        if other is not None:
            other.start()
        controller = Controller(
            bus,
            CARTPOLE,
            FeedbackPolicy(),
            make_estimator("cartpole"),
            config=LoopConfig(mode="lockstep", cycles=CYCLES),
            recorder=trace,
            log=lambda s: None,
        )
        summary = controller.run()
    finally:
        if other is not None:
            other.stop()
        node.stop()
        t.join(5)
        bus.shutdown()
        node_bus.shutdown()
    return summary, trace, 0 if other is None else other.sent


@pytest.fixture(scope="module")
def runs() -> Iterator[tuple[tuple[Any, ...], tuple[Any, ...]]]:
    yield run(intruder=False), run(intruder=True)


def test_foreign_frames_change_nothing_the_controller_does(runs: Any) -> None:
    (clean, clean_trace, _), (attacked, attacked_trace, sent) = runs
    assert sent >= 7 * (CYCLES - 1)
    assert clean["exit_code"] == attacked["exit_code"] == ExitCode.OK
    assert attacked["fault_reason"] is None and attacked["state"] == "stopped"
    assert attacked["active_cycles"] == clean["active_cycles"] > CYCLES - 5
    assert attacked_trace.cycles == clean_trace.cycles  # state, measurement, action: all equal
    assert attacked["crc_errors"] == attacked["sync_errors"] == 0


def test_every_foreign_frame_is_counted(runs: Any) -> None:
    (clean, _, _), (attacked, _, sent) = runs
    assert clean["foreign_frames"] == 0
    # The burst answering the last Sync may still be on its way when the run ends.
    assert sent - 7 <= attacked["foreign_frames"] <= sent
