"""The contract's DBC, loaded once and checked, and what is read from it: the E2E messages,
the node ids, each signal's quantum, and the value tables the code names (``Heartbeat.state``,
``SimControl.command``)."""

from __future__ import annotations

import enum
import functools
import math
from pathlib import Path

import cantools
from cantools.database.can import Database

__all__ = [
    "DBC_PATH",
    "E2E_MESSAGES",
    "E2E_SIGNALS",
    "NODE_IDS",
    "FaultBits",
    "NodeState",
    "ProtocolError",
    "SimCommand",
    "counts_per_turn",
    "e2e_messages",
    "load_database",
    "node_ids",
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


class SimCommand(enum.IntEnum):
    """``SimControl.command``: each member is the DBC's value table entry of the same name
    (checked when the DBC is loaded)."""

    RESET_RANDOM = 0  # reset to a start drawn from the task's exploration distribution
    CLEAR_FAULTS = 1
    STAGE_STATE_01 = 2  # stage state_0 and state_1
    RESET_TO_STATE = 3  # stage state_2 and state_3, then reset to the staged state
    SEED = 4
    FAULTS = 5  # set fault injection
    CLEAR_FAULT_INJECTION = 6
    REBOOT = 7
    LINE_NOISE = 8  # garble the SLCAN serial line to the host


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
    for message, signal, names in (
        ("Heartbeat", "state", NodeState),
        ("SimControl", "command", SimCommand),
    ):
        table = {
            str(n): int(v)
            for v, n in (by_name[message].get_signal_by_name(signal).choices or {}).items()
        }
        wanted = {m.name.lower(): int(m) for m in names}
        if table != wanted:
            raise ProtocolError(
                f"{where}: the value table of {message}.{signal} must be "
                + ", ".join(f"{v} {n!r}" for n, v in wanted.items())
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
