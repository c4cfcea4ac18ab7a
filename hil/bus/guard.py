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

__all__ = [
    "NETWORK_INTERFACES",
    "TransportError",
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
    interfaces: Callable[[], list[str]] | None = None,
) -> None:
    """Refuse a network transport unless the user allowed it or only loopback exists.

    :param interface: the python-can interface that will be opened (the one named on the
        command line, else the one python-can's configuration resolves to), or None.
    :raises TransportError: for ``udp_multicast``/``socketcand`` with a non-loopback
        interface up and no ``allow_network``.
    """
    if interface not in NETWORK_INTERFACES or allow_network:
        return
    # Looked up at each call (not bound as a default), so that a test can stand in a
    # machine with a network.
    reachable = (non_loopback_interfaces if interfaces is None else interfaces)()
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
