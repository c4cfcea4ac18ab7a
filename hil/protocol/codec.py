"""Encoding and decoding of the contract's frames, with AUTOSAR-style E2E protection.

Every frame that carries ``crc`` is protected: byte 7 is CRC-8/SAE-J1850 over bytes 0-6,
``alive_counter`` rises by 1 (mod 256) per frame of that sender, and ``sync_counter``
echoes the ``Sync.counter`` the frame answers. :class:`E2ESender` fills those three in;
:class:`E2EReceiver` checks them and counts every kind of error, so that a receiver never
acts on a corrupt or stale frame without knowing it.

:class:`Codec` builds one :class:`MessageCodec` per message of the DBC, once, as cantools
builds its own codecs: the layout of each signal (start bit, mask, sign, conversion, range)
is read from the DBC then, so that encoding a frame is a few integer operations per signal.
That fast path covers what it can do exactly (8-byte frames without multiplexing, little-endian
integer signals, numeric values); anything else, and every value it refuses, goes through
cantools' strict encoding, which raises the :class:`ProtocolError` that names the signal. Both
the controller and the emulator's node encode and decode through it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import can
import cantools
from cantools.database.can import Database, Message

from hil.protocol.contract import E2E_MESSAGES, ProtocolError, load_database
from hil.protocol.crc import crc8_sae_j1850

__all__ = ["Codec", "E2EReceiver", "E2ESender", "E2EStatus", "MessageCodec"]


class MessageCodec:
    """One message of the contract, its layout read once from the DBC.

    ``pack`` gives the frame's 8 bytes (the crc in byte 7 for an E2E message), or None where
    the fast path cannot say what cantools' strict encoding would (a layout it does not
    cover, a signal missing or unknown, a value that is not a number, out of its range or of
    its bits): the caller then encodes with cantools. ``unpack`` gives the physical values in
    the DBC's signal order, each converted by cantools' own conversion of that signal.
    Agreement with cantools, byte for byte and value for value, is a property test
    (tests/hil/test_properties.py)."""

    def __init__(self, msg: Message) -> None:
        self.message = msg
        self.name = str(msg.name)
        self.frame_id = int(msg.frame_id)
        self.length = int(msg.length)
        self.e2e = self.name in E2E_MESSAGES
        self.fast = (
            self.length == 8
            and not msg.is_container
            and not msg.is_multiplexed()
            and all(
                sig.byte_order == "little_endian"
                and not sig.is_float
                and sig.multiplexer_ids is None
                for sig in msg.signals
            )
        )
        # (name, start, mask, lowest raw, highest raw, scaled -> raw, lowest, highest, choices)
        self._encoders: list[
            tuple[str, int, int, int, int, Callable[[Any], Any], float, float, Any]
        ] = []
        # (name, start, mask, sign bit or 0, raw -> scaled)
        self._decoders: list[tuple[str, int, int, int, Callable[[Any, bool], Any]]] = []
        for sig in msg.signals:
            mask = (1 << sig.length) - 1
            sign = 1 << (sig.length - 1) if sig.is_signed else 0
            self._decoders.append((sig.name, sig.start, mask, sign, sig.conversion.raw_to_scaled))
            if self.e2e and sig.name == "crc":
                continue
            tol = abs(sig.conversion.scale) * 1e-6  # cantools' strict range check
            self._encoders.append(
                (
                    sig.name,
                    sig.start,
                    mask,
                    -sign if sig.is_signed else 0,
                    sign - 1 if sig.is_signed else mask,
                    sig.conversion.numeric_scaled_to_raw,
                    -math.inf if sig.minimum is None else sig.minimum - tol,
                    math.inf if sig.maximum is None else sig.maximum + tol,
                    sig.conversion.choices or None,
                )
            )
        self._n_values = len(self._encoders)

    def pack(self, values: Mapping[str, Any]) -> bytes | None:
        if not self.fast or len(values) != self._n_values:
            return None
        word = 0
        for name, start, mask, lo_raw, hi_raw, to_raw, lo, hi, choices in self._encoders:
            value = values.get(name)
            if not isinstance(value, int | float):
                return None
            if lo <= value <= hi:
                raw = to_raw(value)
            elif choices is not None and math.isfinite(value):
                raw = to_raw(value)  # a value of the table needs no range (as in cantools)
                if raw not in choices:
                    return None
            else:
                return None
            if not lo_raw <= raw <= hi_raw:
                return None
            word |= (raw & mask) << start
        data = bytearray(word.to_bytes(8, "little"))
        if self.e2e:
            data[7] = crc8_sae_j1850(data[:7])
        return bytes(data)

    def unpack(self, data: bytes | bytearray) -> dict[str, Any]:
        """The physical values of ``data``, which must be ``length`` bytes."""
        word = int.from_bytes(data, "little")
        out: dict[str, Any] = {}
        for name, start, mask, sign, to_scaled in self._decoders:
            raw = (word >> start) & mask
            if sign and raw & sign:
                raw -= sign << 1
            out[name] = to_scaled(raw, False)
        return out


class Codec:
    """Name-based encode/decode over the DBC, returning and taking ``can.Message``."""

    def __init__(self, db: Database | None = None) -> None:
        self.db = db or load_database()
        self._by_name: dict[str, MessageCodec] = {
            str(m.name): MessageCodec(m) for m in self.db.messages
        }
        self._by_id: dict[int, MessageCodec] = {c.frame_id: c for c in self._by_name.values()}

    def codec(self, name: str) -> MessageCodec:
        try:
            return self._by_name[name]
        except KeyError:
            raise ProtocolError(
                f"no message {name!r} in the contract; it has {', '.join(self._by_name)}"
            ) from None

    def message(self, name: str) -> Message:
        return self.codec(name).message

    def frame_id(self, name: str) -> int:
        return self.codec(name).frame_id

    def name_of(self, frame_id: int) -> str | None:
        c = self._by_id.get(frame_id)
        return None if c is None else c.name

    def encode(self, name: str, signals: Mapping[str, Any]) -> can.Message:
        """Encode ``signals`` (physical values) into a frame; range-checked as cantools'
        strict encoding does.

        For an E2E message the ``crc`` signal is computed here (any given value is
        ignored); ``alive_counter`` and ``sync_counter`` must be given.
        """
        mc = self.codec(name)
        values = dict(signals)
        if mc.e2e:
            values.pop("crc", None)
        data = mc.pack(values)
        if data is None:
            data = self._strict_encode(mc, values)
        return can.Message(arbitration_id=mc.frame_id, data=data, is_extended_id=False)

    @staticmethod
    def _strict_encode(mc: MessageCodec, values: dict[str, Any]) -> bytes:
        """cantools' strict encoding: what the fast path refused, encoded or refused with the
        error that names the signal."""
        if mc.e2e:
            values["crc"] = 0
        try:
            data = bytearray(mc.message.encode(values, scaling=True, padding=False, strict=True))
        except (
            cantools.database.errors.EncodeError,
            KeyError,
            ValueError,
            OverflowError,  # an infinite value
            TypeError,  # a value that is not a number
        ) as exc:
            raise ProtocolError(f"cannot encode {mc.name}: {exc}") from None
        if mc.e2e:
            data[7] = crc8_sae_j1850(data[:7])
        return bytes(data)

    def decode(self, frame: can.Message) -> tuple[str, dict[str, Any]]:
        """(message name, physical signal values) of a frame; no E2E check here.

        Raises ProtocolError for an unknown id, an extended id, or a frame whose length
        does not match the contract.
        """
        if frame.is_extended_id:
            raise ProtocolError(f"extended id 0x{frame.arbitration_id:08X} is not in the contract")
        mc = self._by_id.get(frame.arbitration_id)
        if mc is None:
            raise ProtocolError(f"unknown frame id 0x{frame.arbitration_id:03X}")
        if len(frame.data) != mc.length:
            raise ProtocolError(
                f"{mc.name} must have {mc.length} data bytes, got {len(frame.data)}"
            )
        if mc.fast:
            return mc.name, mc.unpack(frame.data)
        try:
            values = mc.message.decode(bytes(frame.data), decode_choices=False, scaling=True)
        except (cantools.database.errors.DecodeError, ValueError, KeyError) as exc:
            raise ProtocolError(f"cannot decode {mc.name}: {exc}") from None
        return mc.name, dict(values)  # type: ignore[arg-type]


class E2ESender:
    """Sends one E2E-protected message: owns its alive counter."""

    def __init__(self, codec: Codec, name: str) -> None:
        if name not in E2E_MESSAGES:
            raise ProtocolError(f"{name} carries no E2E protection")
        self.codec = codec
        self.name = name
        self.alive = 0

    def frame(self, signals: Mapping[str, Any], sync_counter: int) -> can.Message:
        """The next frame: ``signals`` with this sender's alive counter and ``sync_counter``.
        The alive counter rises only when the frame could be encoded."""
        values = dict(signals)
        values["sync_counter"] = int(sync_counter) & 0xFF
        values["alive_counter"] = self.alive
        msg = self.codec.encode(self.name, values)
        self.alive = (self.alive + 1) & 0xFF
        return msg

    def reset(self) -> None:
        """Start the alive counter again at 0 (as a node does when it reboots)."""
        self.alive = 0


class E2EStatus(enum.Enum):
    OK = "ok"
    BAD_CRC = "bad_crc"
    WRONG_SYNC = "wrong_sync"
    REPEATED = "repeated"  # same alive counter as the last accepted frame
    WRONG_LENGTH = "wrong_length"


@dataclass
class E2EReceiver:
    """Checks the E2E frames of one message and counts what it saw.

    ``check`` returns the status and, when OK, the decoded signals. A frame is OK when its
    crc matches, its alive counter differs from the last accepted one, and (when an
    expected sync counter is given) its sync_counter matches. Alive counter gaps (lost
    frames) are accepted but counted in ``lost``.
    """

    codec: Codec
    name: str
    last_alive: int | None = None
    counts: dict[str, int] = field(default_factory=dict)
    lost: int = 0

    def __post_init__(self) -> None:
        if self.name not in E2E_MESSAGES:
            raise ProtocolError(f"{self.name} carries no E2E protection")
        self.frame_id = self.codec.frame_id(self.name)
        self.counts = {s.value: 0 for s in E2EStatus}
        alive = self.codec.message(self.name).get_signal_by_name("alive_counter")
        if alive.start % 8 or alive.length != 8:
            raise ProtocolError(f"{self.name}.alive_counter must be one whole byte")
        self.alive_byte = alive.start // 8  # where the DBC puts it (Intel byte order)

    def alive_of(self, frame: can.Message) -> int | None:
        """The alive counter of an 8-byte frame of this message, without any check (None for
        another length)."""
        return frame.data[self.alive_byte] if len(frame.data) == 8 else None

    def check(
        self, frame: can.Message, expected_sync: int | None = None
    ) -> tuple[E2EStatus, dict[str, Any] | None]:
        data = bytes(frame.data)
        if len(data) != 8:
            return self._count(E2EStatus.WRONG_LENGTH), None
        if crc8_sae_j1850(data[:7]) != data[7]:
            return self._count(E2EStatus.BAD_CRC), None
        _, values = self.codec.decode(frame)
        alive = int(values["alive_counter"])
        if self.last_alive is not None and alive == self.last_alive:
            return self._count(E2EStatus.REPEATED), None
        if expected_sync is not None and int(values["sync_counter"]) != (expected_sync & 0xFF):
            return self._count(E2EStatus.WRONG_SYNC), None
        if self.last_alive is not None:
            self.lost += (alive - self.last_alive - 1) & 0xFF
        self.last_alive = alive
        return self._count(E2EStatus.OK), values

    def _count(self, status: E2EStatus) -> E2EStatus:
        self.counts[status.value] += 1
        return status

    def reset(self) -> None:
        """Forget the last alive counter (after the sender rebooted)."""
        self.last_alive = None
