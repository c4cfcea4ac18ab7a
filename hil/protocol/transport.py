"""Which python-can transports can reach a network, and the guard that keeps them local.

CAN has no authentication (``docs/safety.md``): whoever can put a frame on the bus can
command the actuator. A real CAN bus is a wire in the rig; the transports below carry the
frames over IP instead, so a bus opened on them is reachable from the machine's network:

* ``udp_multicast``: python-can binds its socket to the port on every interface and joins the
  group on the default interface, so the frames leave on the LAN (TTL 1) and any host there
  can inject frames;
* ``socketcand``: a TCP client of a socketcand daemon, wherever its configuration points.

Neither is ever a default here. The CLIs open one only when the user names it
(``--interface`` or python-can's own configuration) **and** either gives ``--allow-network``
or the process has no network but loopback (a loopback-only network namespace,
``unshare -n``, which is how the tests confine ``udp_multicast``). Every other transport
(``slcan`` on a pty, ``virtual``, ``socketcan``) opens nothing on IP.
"""

from __future__ import annotations

import fcntl
import socket
import struct
from collections.abc import Callable
from typing import Any

__all__ = [
    "NETWORK_INTERFACES",
    "TransportError",
    "add_bus_options",
    "bus_error_detail",
    "check_transport",
    "configured_interface",
    "non_loopback_interfaces",
]

#: python-can interfaces whose frames travel over IP.
NETWORK_INTERFACES = frozenset({"udp_multicast", "socketcand"})

_SIOCGIFFLAGS = 0x8913  # linux/sockios.h
_IFF_UP = 0x1
_IFF_LOOPBACK = 0x8


class TransportError(ValueError):
    """A transport that would reach the network without the user's consent."""


def non_loopback_interfaces() -> list[str]:
    """The network interfaces of this process's network namespace that are up and are not
    loopback. Where the flags cannot be read (not Linux), every interface but ``lo`` counts."""
    names = [name for _, name in socket.if_nameindex()]
    up: list[str] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for name in names:
            try:
                raw = fcntl.ioctl(sock, _SIOCGIFFLAGS, struct.pack("256s", name.encode()[:15]))
                flags = struct.unpack_from("H", raw, 16)[0]
            except OSError:
                if name != "lo":
                    up.append(name)
                continue
            if flags & _IFF_UP and not flags & _IFF_LOOPBACK:
                up.append(name)
    return up


def check_transport(
    interface: str | None,
    *,
    allow_network: bool,
    interfaces: Callable[[], list[str]] = non_loopback_interfaces,
) -> None:
    """Refuse a network transport unless the user allowed it or only loopback exists.

    :param interface: the python-can interface that will be opened (the one named on the
        command line, else the one python-can's configuration resolves to), or None.
    :raises TransportError: for ``udp_multicast``/``socketcand`` with a non-loopback
        interface up and no ``allow_network``.
    """
    if interface not in NETWORK_INTERFACES or allow_network:
        return
    reachable = interfaces()
    if not reachable:
        return  # a loopback-only namespace: the frames cannot leave the machine
    raise TransportError(
        f"interface {interface!r} carries CAN frames over IP and would reach the network "
        f"({', '.join(reachable)}); CAN has no authentication, so give --allow-network to "
        "accept that, or run inside a loopback-only network namespace (unshare -n)"
    )


def configured_interface(interface: str | None, channel: str | None) -> str | None:
    """The interface python-can will open for ``can.Bus(interface, channel)``: the one given,
    else the one its configuration (``can.rc``, ``CAN_INTERFACE``, ``~/can.conf``) names."""
    if interface is not None:
        return interface
    import configparser

    import can

    try:
        config = can.util.load_config(config={"channel": channel} if channel else None)
    except configparser.Error as exc:
        raise ValueError(f"python-can's configuration cannot be read: {exc}") from None
    except (can.CanInterfaceNotImplementedError, ValueError, KeyError, OSError):
        return None  # opening the bus fails the same way and says so
    found = config.get("interface")
    return str(found) if found is not None else None


ALLOW_NETWORK_HELP = (
    "allow an interface that carries CAN frames over IP (udp_multicast, socketcand) although "
    "this machine has a network besides loopback; CAN has no authentication, so any host "
    "there could then put frames on this bus (docs/safety.md)"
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
    return text
