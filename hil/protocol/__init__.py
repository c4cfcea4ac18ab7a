"""The wire contract: the DBC file, and encode/decode with the E2E checks.

Imported by both the controller (:mod:`hil`) and the emulator (:mod:`firmware_sim`); it
imports nothing of ours but itself.
"""

from hil.protocol.codec import (
    DBC_PATH,
    E2E_MESSAGES,
    NODE_IDS,
    Codec,
    E2EReceiver,
    E2ESender,
    E2EStatus,
    FaultBits,
    NodeState,
    ProtocolError,
    counts_per_turn,
    load_database,
    signal_bits,
    signal_scale,
)
from hil.protocol.crc import CHECK_VALUE, crc8_sae_j1850

__all__ = [
    "CHECK_VALUE",
    "DBC_PATH",
    "E2E_MESSAGES",
    "NODE_IDS",
    "Codec",
    "E2EReceiver",
    "E2ESender",
    "E2EStatus",
    "FaultBits",
    "NodeState",
    "ProtocolError",
    "counts_per_turn",
    "crc8_sae_j1850",
    "load_database",
    "signal_bits",
    "signal_scale",
]
