"""Opening and closing the bus every command uses, and the options that name it.

Any python-can interface works through ``--interface``/``--channel`` (or python-can's own
configuration: ``can.rc``, ``CAN_INTERFACE``/``CAN_CHANNEL``, ``~/can.conf``). ``slcan`` is
opened as :class:`hil.bus.slcan.FastSlcanBus` (python-can's bus with a buffered reader, the
same frames); an emulated adapter on a pty gets no settle time after opening. A bus that cannot
be opened is one ``ConnectionError`` that says what to check (:func:`bus_error_detail`).
"""

from __future__ import annotations

import sys
from typing import Any

from hil.bus.guard import NETWORK_INTERFACES

__all__ = [
    "ALLOW_NETWORK_HELP",
    "SOCKETCAN_RECEIVE_BUFFER",
    "BusNameError",
    "add_bus_options",
    "bus_error_detail",
    "check_bus_name",
    "close_bus",
    "deepen_receive_queue",
    "open_bus",
]


#: socketcan: the receive queue asked of the kernel for the controller's socket (its
#: default, 208 KiB, holds some 250 frames: 60 ms of a bus at 4,000 frames/s). 4 MiB hold
#: about 5,000, so a loop that was not scheduled for a moment loses no frame of a busy bus.
SOCKETCAN_RECEIVE_BUFFER = 4 << 20


def deepen_receive_queue(bus: Any, size: int = SOCKETCAN_RECEIVE_BUFFER) -> int:
    """Ask the kernel for a receive queue of ``size`` bytes on a socketcan bus's socket
    (``SO_RCVBUFFORCE`` where the process may, else ``SO_RCVBUF``, which the kernel caps at
    ``net.core.rmem_max``); returns the size the kernel reports (it doubles what it grants,
    for its own bookkeeping). Best effort: 0 when the bus has no socket."""
    import socket

    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return 0
    # Python's socket module does not name SO_RCVBUFFORCE; Linux's value is 33.
    force = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)
    try:
        if force is None:
            raise PermissionError
        sock.setsockopt(socket.SOL_SOCKET, force, size)
    except PermissionError:  # no CAP_NET_ADMIN: as much as net.core.rmem_max allows
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


class BusNameError(ConnectionError):
    """The bus named cannot be opened because of what was typed: an interface python-can
    does not know, no interface at all, no ``--channel`` where one is needed, or a channel
    that does not exist. Bad input (exit code 2), not a lost link."""


#: The interfaces whose channel is a serial port (a pty of the emulator's adapter included).
SERIAL_INTERFACES = frozenset({"slcan", "fast_slcan", "serial", "seeedstudio", "robotell"})


def check_bus_name(interface: str | None, channel: str | None) -> None:
    """Before anything starts: :class:`BusNameError` for a bus that what was typed cannot
    name (an unknown interface, none given and none configured, a serial port or pty that
    does not exist). What only opening can tell is left to :func:`open_bus`."""
    import os

    import can

    from hil.bus.guard import configured_interface

    resolved = configured_interface(interface, channel)
    if interface is None and resolved is None:
        exc: BaseException = can.CanInterfaceNotImplementedError("no interface")
        raise BusNameError(f"cannot open the CAN bus: {bus_error_detail(None, channel, exc)}")
    where = f" (interface {interface}, channel {channel})"
    if interface is not None and interface not in can.interfaces.VALID_INTERFACES:
        exc = ValueError(f"Unknown interface type {interface!r}")
        raise BusNameError(f"cannot open the CAN bus{where}: "
                           f"{bus_error_detail(interface, channel, exc)}")  # fmt: skip
    port = (channel or "").split("@", 1)[0]
    if resolved in SERIAL_INTERFACES and port.startswith("/dev/") and not os.path.exists(port):
        exc = FileNotFoundError(2, f"could not open port {port}: No such file or directory")
        raise BusNameError(f"cannot open the CAN bus{where}: "
                           f"{bus_error_detail(interface, channel, exc)}")  # fmt: skip


def open_bus(interface: str | None, channel: str | None, **options: Any) -> Any:
    """``can.Bus`` for ``--interface``/``--channel`` (python-can's own configuration when
    neither is given), ``options`` passed on (e.g. ``can_filters``); ConnectionError with what
    went wrong and what to check. A socketcan bus gets a deep receive queue
    (:func:`deepen_receive_queue`)."""
    import can

    kwargs: dict[str, Any] = dict(options)
    asked = interface
    if interface == "slcan":
        interface = "fast_slcan"  # the same frames, a tenth of the CPU per frame
    if interface == "fast_slcan" and channel and channel.startswith("/dev/pts/"):
        kwargs["sleep_after_open"] = 0  # an emulated adapter on a pty needs no settle time
    try:
        if interface is None and channel is None:
            bus = can.Bus(**kwargs)  # python-can's own configuration (can.rc, env, can.conf)
        else:
            bus = can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, ValueError, ImportError, OSError, NotImplementedError, TypeError) as exc:
        detail = bus_error_detail(asked, channel, exc)
        where = f" (interface {asked}, channel {channel})"
        if asked is None and channel is None:
            where = ""
        kind = BusNameError if _is_bad_input(asked, channel, exc) else ConnectionError
        raise kind(f"cannot open the CAN bus{where}: {detail}") from None
    if type(bus).__name__ == "SocketcanBus":  # python-can's socketcan (Linux only)
        deepen_receive_queue(bus)
    return bus


def close_bus(bus: Any, log: Any = None) -> None:
    """``bus.shutdown()``; a bus already gone (the adapter's pty closed by a dead emulator:
    python-can's slcan writes ``C`` on shutdown and fails) is reported, never raised, so the
    run still writes its summary and exits with its code."""
    import can

    try:
        bus.shutdown()
    except (can.CanError, OSError) as exc:
        text = f"the bus did not close cleanly: {exc}"
        if log is not None:
            log(text)
        else:
            print(text, file=sys.stderr, flush=True)


ALLOW_NETWORK_HELP = (
    "allow an interface that carries CAN frames over IP "
    f"({', '.join(sorted(NETWORK_INTERFACES))}) although this machine has a network besides "
    "loopback; CAN has no authentication, so any host there could then put frames on this "
    "bus (docs/safety.md)"
)


def add_bus_options(parser: Any, *, interface_group: Any = None) -> None:
    """The bus options every command that opens a bus takes (``hil run``, ``collect``,
    ``learn``, ``firmware-sim serve``): ``--interface``, ``--channel`` and
    ``--allow-network``, checked by :func:`check_transport`. ``interface_group`` puts
    ``--interface`` into a mutually exclusive group (``serve``'s ``--slcan-pty``)."""
    (interface_group or parser).add_argument(
        "--interface", help="python-can interface, e.g. slcan, virtual, socketcan "
        "[python-can's configuration]",
    )  # fmt: skip
    parser.add_argument("--channel", help="python-can channel, e.g. the pty firmware-sim printed")
    parser.add_argument("--allow-network", action="store_true", help=ALLOW_NETWORK_HELP)


def _no_such_file(exc: BaseException) -> bool:
    """Whether opening failed because the channel's file does not exist (a serial port or
    pty: pyserial's error, kept as the cause or context of python-can's)."""
    import errno

    seen: BaseException | None = exc
    for _ in range(4):
        if seen is None:
            break
        if isinstance(seen, FileNotFoundError) or getattr(seen, "errno", None) == errno.ENOENT:
            return True
        seen = seen.__cause__ or seen.__context__
    return "No such file or directory" in str(exc)


def _is_bad_input(interface: str | None, channel: str | None, exc: BaseException) -> bool:
    """What was typed cannot name a bus (:class:`BusNameError`); anything else (no kernel
    CAN, a port that exists but will not open) is no link."""
    import errno

    import can

    if interface is None and isinstance(exc, can.CanInterfaceNotImplementedError):
        return True  # nothing named, and python-can has no configuration
    if interface is not None and interface not in can.interfaces.VALID_INTERFACES:
        return True
    if isinstance(exc, TypeError) and channel is None:
        return True
    if interface == "socketcan" and getattr(exc, "errno", None) == errno.ENODEV:
        return True
    return channel is not None and _no_such_file(exc)


def bus_error_detail(interface: str | None, channel: str | None, exc: BaseException) -> str:
    """What went wrong when ``can.Bus(interface, channel)`` raised ``exc``, and what to do
    about it, in one sentence: python-can's own messages name neither the interfaces it
    knows nor what ``[Errno 97]`` means."""
    import errno

    import can

    text = " ".join(str(exc).split()) or type(exc).__name__
    if interface is None and isinstance(exc, can.CanInterfaceNotImplementedError):
        return (
            "no bus was named: give --interface and --channel (the emulator: --interface "
            "slcan --channel <the pty firmware-sim serve printed>), or configure python-can "
            "(CAN_INTERFACE and CAN_CHANNEL, can.rc, ~/can.conf)"
        )
    known = sorted(can.interfaces.VALID_INTERFACES)
    if interface is not None and interface not in known:
        import difflib

        near = difflib.get_close_matches(interface, known, n=1)
        hint = f" (did you mean {near[0]}?)" if near else ""
        return f"unknown interface {interface!r}{hint}; python-can knows {', '.join(known)}"
    code = getattr(exc, "errno", None)
    if interface == "socketcan" and code == errno.EAFNOSUPPORT:
        return (
            f"this kernel has no SocketCAN ({text}): on Linux load it with modprobe can "
            "(and vcan for a virtual bus, docs/protocol.md); without kernel CAN use the "
            "emulator's SLCAN pty (firmware-sim serve --slcan-pty, then --interface slcan "
            "--channel <the pty it printed>)"
        )
    if interface == "socketcan" and code == errno.ENODEV:
        return f"no CAN network device {channel!r} ({text}); ip -details link show lists them"
    if isinstance(exc, TypeError) and channel is None and "channel" in text:
        return f"interface {interface} needs --channel ({text})"
    if channel is not None and channel.startswith("/dev/pts/") and _no_such_file(exc):
        return (
            f"no pty {channel} ({text}): give the channel of the emulator's ready line "
            '({"ready": true, ..., "channel": "/dev/pts/N"} on firmware-sim serve\'s stdout), '
            "and check that it still runs"
        )
    if channel is not None and _no_such_file(exc):
        return f"no device {channel} ({text}): is the adapter plugged in, under that name?"
    return text
