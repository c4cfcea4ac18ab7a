"""Property tests (Hypothesis) of what parses bytes on the controller side: the codec and its
E2E checks, and the CAN log reader. Each property names the only outcome allowed: a result, a
counted damage, or the one documented error; never another exception."""

from __future__ import annotations

import gzip
import itertools
import math
import tempfile
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from strategies import (
    FAST,
    can_ids,
    can_messages,
    contract_ids,
    dbc_message_values,
    e2e_heads,
    e2e_message_names,
    e2e_payloads,
    frame_bits,
)

from hil.logs import LogError, extract, replay_frames
from hil.protocol import (
    E2E_MESSAGES,
    Codec,
    E2EReceiver,
    E2EStatus,
    ProtocolError,
    crc8_sae_j1850,
    load_database,
)
from hil.tasks import get_task

CODEC = Codec()
DB = load_database()
CONTRACT_IDS = sorted(m.frame_id for m in DB.messages)
EXAMPLE_LOG = Path(__file__).resolve().parents[2] / "logs" / "examples" / "cartpole-explore"


# ---------------------------------------------------------------------------- codec
@FAST
@given(dbc_message_values())
def test_encode_decode_encode_gives_the_same_bytes(case: tuple[str, dict[str, float]]) -> None:
    name, values = case
    frame = CODEC.encode(name, values)
    decoded_name, decoded = CODEC.decode(frame)
    assert decoded_name == name
    again = CODEC.encode(name, decoded)
    assert bytes(again.data) == bytes(frame.data)
    assert again.arbitration_id == frame.arbitration_id and not again.is_extended_id


def _cantools_bytes(name: str, values: dict[str, Any]) -> bytes | type[Exception]:
    """What cantools' strict encoding makes of ``values`` (the crc computed as the contract
    says), or the kind of error it raises."""
    msg = DB.get_message_by_name(name)
    e2e = name in E2E_MESSAGES
    try:
        data = bytearray(
            msg.encode({**values, **({"crc": 0} if e2e else {})}, scaling=True, strict=True)
        )
    except (cantools.database.errors.EncodeError, KeyError, ValueError, OverflowError, TypeError):
        return ProtocolError
    if e2e:
        data[7] = crc8_sae_j1850(bytes(data[:7]))
    return bytes(data)


def _beyond(value: float, signal: Any, how: int) -> Any:
    """``value`` moved out of the signal's range, to a float that is not a number, or to a
    non-number (``how``: 0 just above the maximum, 1 just below the minimum, 2 far out, 3
    nan, 4 inf, 5 a string, 6 None)."""
    step = abs(signal.scale)
    if how == 0:
        return (signal.maximum if signal.maximum is not None else value) + 2 * step
    if how == 1:
        return (signal.minimum if signal.minimum is not None else value) - 2 * step
    return [value * 1e12 + 1e12, math.nan, math.inf, "x", None][how - 2]


@settings(FAST, max_examples=400)
@given(dbc_message_values(), st.integers(0, 7), st.integers(0, 6), st.booleans())
def test_the_codecs_fast_path_is_cantools_strict_encoding(
    case: tuple[str, dict[str, float]], which: int, how: int, spoil: bool
) -> None:
    """``Codec.encode`` packs most messages without cantools (``MessageCodec.pack``): the same
    bytes as cantools' strict encoding for any values a message can carry, and for values out
    of range, not numbers, missing or unknown the same refusal (ProtocolError). ``decode``
    gives cantools' values, in its order."""
    name, values = case
    if spoil:
        msg = DB.get_message_by_name(name)
        names = [s for s in msg.signals if s.name in values]
        if names:
            sig = names[which % len(names)]
            if how == 6 and which % 2:
                del values[sig.name]  # a signal missing
            else:
                values[sig.name] = _beyond(float(values[sig.name]), sig, how)
        if which == 7:
            values["no_such_signal"] = 1.0
    expected = _cantools_bytes(name, values)
    if expected is ProtocolError:
        with pytest.raises(ProtocolError):
            CODEC.encode(name, values)
        return
    frame = CODEC.encode(name, values)
    assert bytes(frame.data) == expected
    decoded_name, decoded = CODEC.decode(frame)
    reference = DB.get_message_by_name(name).decode(expected, decode_choices=False)
    assert decoded_name == name
    assert list(decoded.items()) == list(reference.items())  # type: ignore[union-attr]


def test_the_fast_path_covers_the_cycles_messages() -> None:
    """Every message of the 20 Hz cycle (the Sync, each task's measurement and command) and
    the Heartbeat takes the fast path; SimControl (multiplexed) takes cantools'."""
    from hil.tasks import TASKS

    cycle = {"Sync", "Heartbeat"} | {
        n for t in TASKS.values() for n in (t.measurement_message, t.command_message)
    }
    assert {n for n in cycle if not CODEC.codec(n).fast} == set()
    assert not CODEC.codec("SimControl").fast


@FAST
@given(e2e_message_names, e2e_heads, frame_bits)
def test_every_single_bit_flip_is_caught_by_the_receiver(name: str, head: bytes, bit: int) -> None:
    """Any frame with a valid crc, one bit flipped anywhere (crc byte included): BAD_CRC."""
    data = bytearray(head + bytes([crc8_sae_j1850(head)]))
    frame_id = CODEC.frame_id(name)
    rx = E2EReceiver(CODEC, name)
    good = can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=False)
    assert rx.check(good)[0] is not E2EStatus.BAD_CRC
    rx.reset()
    data[bit // 8] ^= 1 << (bit % 8)
    bad = can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=False)
    status, values = rx.check(bad)
    assert status is E2EStatus.BAD_CRC and values is None


def test_every_one_and_two_bit_error_is_caught_and_three_bit_errors_mostly() -> None:
    """Exhaustive over the 64 bits of a frame (the CRC is linear, so one data word stands
    for all): all 64 single and 2016 double flips are caught; of the 41,664 triple flips 198
    pass (0.48 %). docs/safety.md quotes these numbers."""
    head = bytes(range(1, 8))
    frame = head + bytes([crc8_sae_j1850(head)])

    def caught(bits: tuple[int, ...]) -> bool:
        f = bytearray(frame)
        for b in bits:
            f[b // 8] ^= 1 << (b % 8)
        return crc8_sae_j1850(bytes(f[:7])) != f[7]

    missed = {
        k: sum(not caught(c) for c in itertools.combinations(range(64), k)) for k in (1, 2, 3)
    }
    assert missed == {1: 0, 2: 0, 3: 198}


@FAST
@given(
    can_ids,
    st.binary(min_size=0, max_size=64),  # up to CAN FD's 64 bytes
    st.booleans(),
)
def test_decode_of_any_frame_gives_values_or_protocol_error(
    frame_id: int, data: bytes, extended: bool
) -> None:
    msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended)
    try:
        name, values = CODEC.decode(msg)
    except ProtocolError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    assert not extended and frame_id in CONTRACT_IDS and len(data) == 8
    assert name == CODEC.name_of(frame_id) and isinstance(values, dict)


@FAST
@given(contract_ids, st.binary(min_size=8, max_size=8))
def test_decode_of_any_8_byte_payload_of_a_contract_id_never_raises_else(
    frame_id: int, data: bytes
) -> None:
    """Every contract id with any 8 bytes: decoded, or (a multiplexer value the DBC does not
    define) ProtocolError."""
    msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
    try:
        CODEC.decode(msg)
    except ProtocolError:
        assert CODEC.name_of(frame_id) == "SimControl", "only a multiplexed message may fail"


@FAST
@given(e2e_message_names, e2e_payloads, st.integers(0, 255), st.booleans())
def test_the_receiver_classifies_any_payload(name: str, data: bytes, sync: int, fd: bool) -> None:
    """Arbitrary bytes under an E2E id, classic or CAN FD: a status, never an exception; OK
    only for 8 bytes with a good crc and the expected sync counter."""
    rx = E2EReceiver(CODEC, name)
    msg = can.Message(
        arbitration_id=CODEC.frame_id(name), data=data, is_extended_id=False, is_fd=fd
    )
    status, values = rx.check(msg, expected_sync=sync)
    if status is E2EStatus.OK:
        assert len(data) == 8 and crc8_sae_j1850(data[:7]) == data[7]
        assert values is not None and int(values["sync_counter"]) == sync
    assert sum(rx.counts.values()) == 1


# ---------------------------------------------------------------------------- log reader
@pytest.fixture(scope="module")
def log_lines() -> list[str]:
    """The first 30 episodes or so of the shipped cart-pole exploration log."""
    with gzip.open(EXAMPLE_LOG / "can.log.gz", "rt") as fh:
        return fh.read().splitlines()[:1500]


# Text that is one line whatever str.splitlines() thinks (no controls, no line separators).
text_line = st.text(
    alphabet=st.characters(blacklist_categories=("Cs", "Cc", "Zl", "Zp")), max_size=60
)
# Lines that look like canutils frames, with any id, any hex (or not) and any direction.
frame_like_line = st.from_regex(
    r"\(\d{1,10}\.\d{1,6}\) can0 [0-9A-F]{3}#[0-9A-Fa-fXR]{0,20}( [RT])?", fullmatch=True
)


@settings(FAST, max_examples=25, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(st.tuples(st.integers(0, 1400), st.one_of(text_line, frame_like_line)), max_size=12),
    st.integers(0, 200),
)
def test_garbled_log_lines_are_counted_or_give_one_log_error(
    log_lines: list[str], inserts: list[tuple[int, str]], cut: int
) -> None:
    """Lines inserted anywhere (any text, or lines that look like frames with any id, data or
    length) and the file cut anywhere in its last lines: the reader gives samples with the
    damage counted, or one LogError; never another exception."""
    lines = list(log_lines)
    for pos, text in sorted(inserts, reverse=True):
        lines.insert(pos, text)
    raw = ("\n".join(lines) + "\n").encode("utf-8")
    raw = raw[: len(raw) - cut]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.log"
        path.write_bytes(raw)
        try:
            samples, report = extract([path])
        except LogError as exc:
            assert str(exc) and "\n" not in str(exc)
            return
    (file_report,) = report["files"]
    # A non-blank line that does not even open with "(timestamp)" cannot be a frame.
    not_frames = sum(1 for _, t in inserts if t.strip() and not t.strip().startswith("("))
    assert file_report["bad_lines"] >= not_frames
    assert file_report["cut_off"] == (cut > 0 and raw[-1:] != b"\n")
    assert len(samples["states"]) == report["samples"] > 0


@FAST
@given(st.lists(can_messages, max_size=60), st.sampled_from(["cartpole", "p3at"]))
def test_replay_of_arbitrary_frames_never_raises(msgs: list[can.Message], task: str) -> None:
    cycles = replay_frames(msgs, get_task(task))
    syncs = [
        m
        for m in msgs
        if m.arbitration_id == CODEC.frame_id("Sync")
        and not (m.is_extended_id or m.is_remote_frame or m.is_error_frame)
        and len(m.data) == 8
    ]
    assert len(cycles) <= len(syncs)
