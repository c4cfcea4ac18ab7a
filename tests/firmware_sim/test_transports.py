"""The node on the other python-can transports the emulator supports.

udp_multicast is not tested here: it reaches the LAN unless confined to a loopback-only network
namespace, and this workplace allows loopback traffic only (docs/architecture.md)."""

from __future__ import annotations

import threading

import can
import pytest

from firmware_sim.node import NodeFirmware
from hil.protocol import Codec, E2EReceiver, E2EStatus

CODEC = Codec()


@pytest.mark.vcan
def test_node_answers_sync_over_socketcan_vcan0():
    node_bus = can.Bus(interface="socketcan", channel="vcan0")
    bus = can.Bus(interface="socketcan", channel="vcan0")
    node = NodeFirmware(node_bus, "cartpole", mode="lockstep", seed=0)
    t = threading.Thread(target=node.serve, kwargs={"max_seconds": 20})
    t.start()
    rx = E2EReceiver(CODEC, "CartPoleEncoders")
    try:
        for i in range(50):
            bus.send(CODEC.encode("Sync", {"counter": i}))
            msg = None
            for _ in range(20):
                msg = bus.recv(timeout=0.5)
                if msg is not None and msg.arbitration_id == 0x180:
                    break
            assert msg is not None
            assert rx.check(msg, expected_sync=i)[0] is E2EStatus.OK
    finally:
        node.stop()
        t.join(5)
        bus.shutdown()
        node_bus.shutdown()
