"""The wire contract: the DBC file, and encode/decode with the E2E checks.

Imported by both the controller (:mod:`hil`) and the emulator (:mod:`firmware_sim`); it
imports nothing of ours but itself.

- :mod:`~hil.protocol.contract`: the DBC, loaded once and checked against the contract, and
  what is read from it (the E2E messages, the node ids, the signals' quanta, the value tables
  of ``Heartbeat.state`` and ``SimControl.command``);
- :mod:`~hil.protocol.codec`: :class:`Codec` (one :class:`MessageCodec` per message, built
  once) and the E2E sender and receiver;
- :mod:`~hil.protocol.crc`: CRC-8/SAE-J1850;
- :mod:`~hil.protocol.units`: the angle convention (``wrap_angle``).
"""

from hil.protocol.codec import Codec, E2EReceiver, E2ESender, E2EStatus, MessageCodec
from hil.protocol.contract import (
    DBC_PATH,
    E2E_MESSAGES,
    E2E_SIGNALS,
    NODE_IDS,
    FaultBits,
    NodeState,
    ProtocolError,
    SimCommand,
    counts_per_turn,
    load_database,
    node_ids,
    signal_bits,
    signal_scale,
)
from hil.protocol.crc import CHECK_VALUE, crc8_sae_j1850

__all__ = [
    "CHECK_VALUE",
    "DBC_PATH",
    "E2E_MESSAGES",
    "E2E_SIGNALS",
    "NODE_IDS",
    "Codec",
    "E2EReceiver",
    "E2ESender",
    "E2EStatus",
    "FaultBits",
    "MessageCodec",
    "NodeState",
    "ProtocolError",
    "SimCommand",
    "counts_per_turn",
    "crc8_sae_j1850",
    "load_database",
    "node_ids",
    "signal_bits",
    "signal_scale",
]
