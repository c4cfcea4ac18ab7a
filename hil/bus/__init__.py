"""The bus: opening the python-can bus a command names, the guard that keeps a network
transport local, and the fast SLCAN host.

- :mod:`~hil.bus.open`: :func:`open_bus` / :func:`close_bus` (every command and the emulator's
  CLI open their bus here), ``--interface``/``--channel``/``--allow-network``
  (:func:`add_bus_options`), and what to check when a bus does not open;
- :mod:`~hil.bus.guard`: the transports that reach a network and :func:`check_transport`;
- :mod:`~hil.bus.slcan`: :class:`~hil.bus.slcan.FastSlcanBus`, python-can interface
  ``fast_slcan`` (imported by python-can through its entry point, not from here).

It imports nothing of ours: the emulator (``firmware_sim``) opens its buses here too.
"""

from hil.bus.guard import (
    NETWORK_INTERFACES,
    TransportError,
    check_transport,
    configured_interface,
    non_loopback_interfaces,
)
from hil.bus.open import (
    BusNameError,
    add_bus_options,
    bus_error_detail,
    check_bus_name,
    close_bus,
    open_bus,
)

__all__ = [
    "NETWORK_INTERFACES",
    "BusNameError",
    "TransportError",
    "add_bus_options",
    "bus_error_detail",
    "check_bus_name",
    "check_transport",
    "close_bus",
    "configured_interface",
    "non_loopback_interfaces",
    "open_bus",
]
