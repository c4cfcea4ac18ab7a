"""Hypothesis strategies shared by more than one test module, one per concept.

The tests import them as ``from strategies import ...``: this folder is on ``sys.path`` once
pytest has loaded ``tests/conftest.py`` (its default ``prepend`` import mode), for the whole
suite as for a single test file. A strategy used by one module only stays in that module.
"""

from __future__ import annotations

from typing import Any

import can
from hypothesis import settings
from hypothesis import strategies as st

from firmware_sim.slcan import Frame
from hil.protocol import E2E_MESSAGES, crc8_sae_j1850, load_database

__all__ = [
    "FAST",
    "can_ids",
    "can_messages",
    "contract_ids",
    "dbc_message_values",
    "dbc_signal_values",
    "e2e_heads",
    "e2e_message_names",
    "e2e_payloads",
    "frame_bits",
    "slcan_frames",
]

_DB = load_database()
_CONTRACT_IDS = sorted(m.frame_id for m in _DB.messages)

# ---------------------------------------------------------------------------- settings
FAST = settings(max_examples=60, deadline=None)
"""The property tests' profile: 60 examples and no deadline (a run's timing on shared cores
says nothing about the code). A test that wants another number of examples derives from it:
``@settings(FAST, max_examples=150)``."""


# ---------------------------------------------------------------------------- the DBC
def _raw_range(signal: Any) -> tuple[int, int]:
    """The raw integers the signal's bits and its declared [min, max] allow."""
    bits = signal.length
    lo, hi = (
        (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signal.is_signed else (0, (1 << bits) - 1)
    )
    if signal.minimum is not None:
        lo = max(lo, round((signal.minimum - signal.offset) / signal.scale))
    if signal.maximum is not None:
        hi = min(hi, round((signal.maximum - signal.offset) / signal.scale))
    return lo, hi


@st.composite
def dbc_signal_values(draw: st.DrawFn, message: Any) -> dict[str, float]:
    """Signal values the cantools ``message`` can carry: a multiplexer value the DBC defines,
    then every other signal (those of the drawn multiplexer value only; not the crc, which
    the codec computes) as a raw integer in its bits and [min, max], scaled to a physical
    value."""
    values: dict[str, float] = {}
    for sig in message.signals:
        if sig.is_multiplexer:
            ids = sorted({v for s in message.signals for v in (s.multiplexer_ids or [])})
            values[sig.name] = draw(st.sampled_from(ids))
    for sig in message.signals:
        if sig.is_multiplexer or sig.name == "crc":
            continue
        if sig.multiplexer_ids and values.get(sig.multiplexer_signal) not in sig.multiplexer_ids:
            continue
        lo, hi = _raw_range(sig)
        value = draw(st.integers(lo, hi)) * sig.scale + sig.offset
        # raw * scale can land one ulp outside the declared decimal bound; clamp to it.
        if sig.minimum is not None:
            value = max(value, sig.minimum)
        if sig.maximum is not None:
            value = min(value, sig.maximum)
        values[sig.name] = value
    return values


@st.composite
def dbc_message_values(draw: st.DrawFn) -> tuple[str, dict[str, float]]:
    """A message of the contract's DBC (any, multiplexed ones included) and signal values it
    can carry (:func:`dbc_signal_values`), as ``(name, values)``."""
    message = draw(st.sampled_from(_DB.messages))
    return str(message.name), draw(dbc_signal_values(message))


# ---------------------------------------------------------------------------- CAN frames
contract_ids = st.sampled_from(_CONTRACT_IDS)
"""The arbitration id of one of the contract's messages."""

can_ids = st.one_of(contract_ids, st.integers(0, 0x7FF))
"""An arbitration id: one of the contract's, or any 11-bit id (so that the contract's ids,
a few among 2048, come up often)."""

can_messages = st.builds(
    can.Message,
    arbitration_id=can_ids,
    data=st.binary(max_size=8),
    is_extended_id=st.booleans(),
    is_remote_frame=st.booleans(),
    is_error_frame=st.booleans(),
    timestamp=st.floats(0, 1e9),
)
"""A python-can ``Message`` as a bus or a log may hand it over: an id of :data:`can_ids`,
0 to 8 data bytes, and any combination of the extended, remote and error flags (also the
ones no real frame has), at any timestamp in [0, 1e9] s."""


# ---------------------------------------------------------------------------- E2E
e2e_message_names = st.sampled_from(E2E_MESSAGES)
"""The name of one of the contract's E2E-protected messages."""

e2e_heads = st.binary(min_size=7, max_size=7)
"""The first 7 bytes of an 8-byte E2E frame: what its crc (byte 7) covers."""

frame_bits = st.integers(0, 63)
"""One bit of an 8-byte frame (``data[bit // 8]``, mask ``1 << (bit % 8)``), crc included."""


def _with_good_crc(data: bytes) -> bytes:
    head = bytearray(data[:8])
    head[7] = crc8_sae_j1850(bytes(head[:7]))
    return bytes(head) + data[8:]


e2e_payloads = st.one_of(
    st.binary(min_size=0, max_size=64),
    st.binary(min_size=8, max_size=64).map(_with_good_crc),
)
"""Payloads for an E2E receiver: any bytes up to CAN FD's 64, or 8 to 64 bytes whose first 8
carry a good crc (a receiver that checks only the first 8 would take the longer ones)."""


# ---------------------------------------------------------------------------- SLCAN
def _slcan_frame(extended: bool, can_id: int, remote: bool, dlc: int, data: bytes) -> Frame:
    can_id = can_id if extended else can_id & 0x7FF
    if remote:
        return Frame(can_id, extended, True, dlc, b"")
    return Frame(can_id, extended, False, len(data), data)


slcan_frames = st.builds(
    _slcan_frame,
    st.booleans(),
    st.integers(0, 0x1FFFFFFF),
    st.booleans(),
    st.integers(0, 8),
    st.binary(max_size=8),
)
"""Any frame SLCAN can carry (``firmware_sim.slcan.Frame``): a standard (11-bit) or extended
(29-bit) id; a data frame with 0 to 8 bytes, or a remote frame with a DLC of 0 to 8."""
