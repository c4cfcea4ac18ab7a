"""Encoding and decoding of the contract's frames, with AUTOSAR-style E2E protection.

Every frame that carries ``crc`` is protected: byte 7 is CRC-8/SAE-J1850 over bytes 0-6,
``alive_counter`` rises by 1 (mod 256) per frame of that sender, and ``sync_counter``
echoes the ``Sync.counter`` the frame answers. :class:`E2ESender` fills those three in;
:class:`E2EReceiver` checks them and counts every kind of error, so that a receiver never
acts on a corrupt or stale frame without knowing it.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database.can import Database, Message

from hil.protocol.crc import crc8_sae_j1850

__all__ = [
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
    "load_database",
    "signal_bits",
    "signal_scale",
]

DBC_PATH = Path(__file__).with_name("crpi_hil.dbc")


class NodeState(enum.IntEnum):
    """``Heartbeat.state``."""

    BOOT = 0
    READY = 1
    ACTIVE = 2
    FAULT = 3


class FaultBits(enum.IntFlag):
    """``Heartbeat.faults``."""

    WATCHDOG = 1 << 0
    BAD_CRC = 1 << 1
    STALE_SYNC = 1 << 2
    TRACK_END = 1 << 3
    INJECTION = 1 << 4


class ProtocolError(ValueError):
    """A frame or a set of signal values that does not fit the contract."""


#: What a DBC must define to be this contract: the messages every task shares and their
#: signals (DESIGN.md section 3). ``SimControl``'s signals are the emulator's own and not
#: fixed. A task's own measurement and command messages are the task's (``hil.tasks``): any
#: message with the :data:`E2E_SIGNALS` is E2E-protected.
CONTRACT: dict[str, frozenset[str]] = {
    "Sync": frozenset({"counter"}),
    "Heartbeat": frozenset({"node_id", "state", "faults"}),
    "SimControl": frozenset({"command"}),
}

#: The signals of an E2E-protected message: ``crc`` is byte 7 (bits 56-63).
E2E_SIGNALS = frozenset({"sync_counter", "alive_counter", "crc"})


@functools.cache
def load_database(path: str | None = None) -> Database:
    """The contract's DBC, loaded once (cantools, strict).

    ``path`` names another DBC (a rig's own edit of the contract). It must define every
    message and signal of :data:`CONTRACT` as 8-byte standard frames, with the crc in the
    last byte of the E2E messages. Any failure, from a missing file to a DBC of another
    contract, is one :class:`ProtocolError` naming the file.
    """
    where = str(path or DBC_PATH)
    try:
        db = cantools.database.load_file(where, strict=True)
    except FileNotFoundError:
        raise ProtocolError(f"DBC file {where} does not exist") from None
    except (OSError, UnicodeError) as exc:
        raise ProtocolError(f"cannot read DBC file {where}: {exc}") from None
    except Exception as exc:  # cantools raises its ParseError, UnsupportedDatabaseFormatError...
        reason = " ".join(str(exc).split())[:300] or type(exc).__name__
        raise ProtocolError(f"{where} is not a valid DBC file ({reason})") from None
    if not isinstance(db, Database):  # pragma: no cover - a .dbc always gives a CAN database
        raise ProtocolError(f"{where} is not a CAN database")
    _check_contract(db, where)
    return db


def _check_contract(db: Database, where: str) -> None:
    by_name = {m.name: m for m in db.messages}
    missing = [name for name in CONTRACT if name not in by_name]
    if missing:
        raise ProtocolError(f"{where} is not this contract: it lacks {', '.join(missing)}")
    for name, signals in CONTRACT.items():
        msg = by_name[name]
        have = {s.name for s in msg.signals}
        if not signals <= have:
            lacking = ", ".join(sorted(signals - have))
            raise ProtocolError(f"{where}: message {name} lacks the signal(s) {lacking}")
    for msg in db.messages:
        name = msg.name
        if msg.length != 8 or msg.is_extended_frame:
            raise ProtocolError(f"{where}: message {name} must be an 8-byte standard frame")
        if E2E_SIGNALS <= {s.name for s in msg.signals}:
            crc = msg.get_signal_by_name("crc")
            if crc.start != 56 or crc.length != 8:
                raise ProtocolError(f"{where}: {name}.crc must be byte 7 (bits 56-63)")
    node_id = by_name["Heartbeat"].get_signal_by_name("node_id")
    if not node_id.choices:
        raise ProtocolError(
            f"{where}: Heartbeat.node_id needs a value table (VAL_) naming each task's node"
        )


def e2e_messages(db: Database) -> tuple[str, ...]:
    """The E2E-protected messages of ``db``: those with every signal of :data:`E2E_SIGNALS`."""
    return tuple(m.name for m in db.messages if E2E_SIGNALS <= {s.name for s in m.signals})


def node_ids(db: Database) -> dict[str, int]:
    """Task name -> node id, from the value table of ``Heartbeat.node_id`` in ``db``."""
    sig = db.get_message_by_name("Heartbeat").get_signal_by_name("node_id")
    return {str(name): int(value) for value, name in (sig.choices or {}).items()}


def signal_scale(message: str, signal: str) -> float:
    """The quantum of ``message.signal`` in the contract's DBC (its scale: one count, in
    physical units). The plants' encoders and the filters' measurement noise come from it."""
    return float(load_database().get_message_by_name(message).get_signal_by_name(signal).scale)


def counts_per_turn(message: str, signal: str) -> int:
    """For an angle signal: its counts per revolution (2 pi over its scale, a whole number)."""
    return round(2 * math.pi / signal_scale(message, signal))


def signal_bits(message: str, signal: str) -> int:
    """The length in bits of ``message.signal`` in the contract's DBC."""
    return int(load_database().get_message_by_name(message).get_signal_by_name(signal).length)


#: The E2E-protected messages of the contract's DBC, read from it.
E2E_MESSAGES: tuple[str, ...] = e2e_messages(load_database())

#: Task name -> node id (``Heartbeat.node_id``), read from the DBC's value table.
NODE_IDS: dict[str, int] = node_ids(load_database())


class Codec:
    """Name-based encode/decode over the DBC, returning and taking ``can.Message``."""

    def __init__(self, db: Database | None = None) -> None:
        self.db = db or load_database()
        self._by_name: dict[str, Message] = {m.name: m for m in self.db.messages}
        self._by_id: dict[int, Message] = {m.frame_id: m for m in self.db.messages}

    def message(self, name: str) -> Message:
        try:
            return self._by_name[name]
        except KeyError:
            raise ProtocolError(
                f"no message {name!r} in the contract; it has {', '.join(self._by_name)}"
            ) from None

    def frame_id(self, name: str) -> int:
        return int(self.message(name).frame_id)

    def name_of(self, frame_id: int) -> str | None:
        m = self._by_id.get(frame_id)
        return None if m is None else str(m.name)

    def encode(self, name: str, signals: Mapping[str, Any]) -> can.Message:
        """Encode ``signals`` (physical values) into a frame; range-checked by cantools.

        For an E2E message the ``crc`` signal is computed here (any given value is
        ignored); ``alive_counter`` and ``sync_counter`` must be given.
        """
        msg = self.message(name)
        values = dict(signals)
        e2e = name in E2E_MESSAGES
        if e2e:
            values["crc"] = 0
        try:
            data = bytearray(msg.encode(values, scaling=True, padding=False, strict=True))
        except (cantools.database.errors.EncodeError, KeyError, ValueError) as exc:
            raise ProtocolError(f"cannot encode {name}: {exc}") from None
        if e2e:
            data[7] = crc8_sae_j1850(data[:7])
        return can.Message(arbitration_id=msg.frame_id, data=bytes(data), is_extended_id=False)

    def decode(self, frame: can.Message) -> tuple[str, dict[str, Any]]:
        """(message name, physical signal values) of a frame; no E2E check here.

        Raises ProtocolError for an unknown id, an extended id, or a frame whose length
        does not match the contract.
        """
        if frame.is_extended_id:
            raise ProtocolError(f"extended id 0x{frame.arbitration_id:08X} is not in the contract")
        msg = self._by_id.get(frame.arbitration_id)
        if msg is None:
            raise ProtocolError(f"unknown frame id 0x{frame.arbitration_id:03X}")
        if len(frame.data) != msg.length:
            raise ProtocolError(
                f"{msg.name} must have {msg.length} data bytes, got {len(frame.data)}"
            )
        try:
            values = msg.decode(bytes(frame.data), decode_choices=False, scaling=True)
        except (cantools.database.errors.DecodeError, ValueError, KeyError) as exc:
            raise ProtocolError(f"cannot decode {msg.name}: {exc}") from None
        return str(msg.name), dict(values)  # type: ignore[arg-type]


class E2ESender:
    """Sends one E2E-protected message: owns its alive counter."""

    def __init__(self, codec: Codec, name: str) -> None:
        if name not in E2E_MESSAGES:
            raise ProtocolError(f"{name} carries no E2E protection")
        self.codec = codec
        self.name = name
        self.alive = 0

    def frame(self, signals: Mapping[str, Any], sync_counter: int) -> can.Message:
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
