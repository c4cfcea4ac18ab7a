"""The loop on a busy bus: 2,000 unrelated frames/s beside the control traffic, 600 cycles,
no stale cycle, and every load frame recorded (the load frames carry a running counter, so a
gap in the recorded counters is a frame the loop did not take off the bus).

Two kinds of load: a separate python-can client on the same ``virtual`` bus (other ECUs; the
node does not produce it), and ``firmware-sim serve --bus-load`` behind the SLCAN pty, where the
pty's two ends leave only the emulator to play the other ECUs. Lockstep: on this shared
machine realtime timing is noisy; the realtime figures at 4,000 frames/s are benchmarks
(``python -m benchmarks.loop --bus-load 4000``, docs/RESULTS.md).
"""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import can
import pytest

from crpi import load_policy
from firmware_sim.busload import BUS_LOAD_IDS, BusLoad
from firmware_sim.node import NodeFirmware
from hil.emulator import ServeProcess
from hil.loop import Controller, LoopConfig
from hil.policies import shipped_policy_path
from hil.recording.canlog import read_can_log
from hil.run import execute
from hil.tasks import CARTPOLE

CYCLES = 600
RATE = 2000.0
_channels = itertools.count()


class Counting:
    """A RecorderLike that keeps the load frames the controller read."""

    def __init__(self) -> None:
        self.load: list[int] = []
        self.rx = 0

    def can_frame(self, msg: can.Message, *, rx: bool) -> None:
        if rx:
            self.rx += 1
            if msg.arbitration_id in BUS_LOAD_IDS and not msg.is_extended_id:
                self.load.append(int.from_bytes(bytes(msg.data[:4]), "little"))

    def cycle(self, *args: object) -> None:
        pass


def _contiguous(counters: list[int]) -> None:
    assert counters, "no load frame was read"
    assert counters == list(range(counters[0], counters[0] + len(counters))), (
        "a load frame was not read (or read out of order)"
    )


def test_a_separate_client_loads_the_virtual_bus_and_the_loop_keeps_up():
    channel = f"bus-load-{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    ctl_bus = can.Bus(interface="virtual", channel=channel)
    load_bus = can.Bus(interface="virtual", channel=channel)  # another ECU's controller
    node = NodeFirmware(node_bus, "cartpole", mode="lockstep", seed=3)
    served = threading.Thread(target=node.serve, kwargs={"max_seconds": 120})
    served.start()
    load = BusLoad(load_bus, RATE)
    recorder = Counting()
    try:
        load.start()
        time.sleep(0.1)
        controller = Controller(
            ctl_bus,
            CARTPOLE,
            load_policy(shipped_policy_path("cartpole")),
            CARTPOLE.make_estimator(CARTPOLE.period),
            config=LoopConfig(mode="lockstep", cycles=CYCLES, status_interval=0),
            recorder=recorder,
            log=lambda text: None,
        )
        s = controller.run()
    finally:
        stats = load.stop()
        node.stop()
        served.join(10)
        for bus in (node_bus, ctl_bus, load_bus):
            bus.shutdown()
    assert s["state"] == "stopped" and s["cycles"] == CYCLES
    assert s["stale_cycles"] == 0 and s["crc_errors"] == 0 and s["sync_errors"] == 0
    assert stats["errors"] == 0 and stats["sent"] > 0
    _contiguous(recorder.load)
    assert len(recorder.load) >= 0.5 * RATE * 0.1  # the load was on the bus during the run
    assert s["foreign_frames"] >= len(recorder.load)


@pytest.mark.parametrize("reader", ["direct", "thread"])
def test_serve_bus_load_over_the_slcan_pty_every_frame_recorded(reader, tmp_path: Path, cli_env):
    with ServeProcess.slcan("cartpole", mode="lockstep", seed=3, bus_load=RATE, env=cli_env) as n:
        s = execute(
            CARTPOLE,
            load_policy(shipped_policy_path("cartpole")),
            interface="slcan",
            channel=n.channel,
            config=LoopConfig(mode="lockstep", cycles=CYCLES, status_interval=0, reader=reader),
            record=tmp_path / "run",
            log=lambda text: None,
            signals=False,
        )
        _, stopped = n.stop()
    assert s["state"] == "stopped" and s["cycles"] == CYCLES, s
    assert s["stale_cycles"] == 0 and s["crc_errors"] == 0 and s["sync_errors"] == 0
    assert s["garbage_lines"] == 0
    frames, _ = read_can_log(tmp_path / "run" / "can.log")
    load = [
        int.from_bytes(bytes(m.data[:4]), "little")
        for m in frames
        if m.arbitration_id in BUS_LOAD_IDS and not m.is_extended_id
    ]
    _contiguous(load)
    assert stopped["bus_load"]["sent"] >= len(load) > 0
