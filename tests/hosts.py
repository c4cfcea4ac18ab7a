"""What this host has for CAN: helpers for the tests' skips.

A module of its own, not conftest.py: the suite has more than one conftest.py, and
``from conftest import ...`` gets whichever of them pytest imported last.
"""

from __future__ import annotations

import os


def kernel_has_can() -> bool:
    """Whether this kernel has SocketCAN (AF_CAN opens); other errors are raised."""
    import errno
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            return False
        raise
    return True


def has_vcan0() -> bool:
    """A socketcan interface named vcan0 on this host (the kernel has CAN and it is up)."""
    import socket

    return hasattr(socket, "AF_CAN") and os.path.exists("/sys/class/net/vcan0")


#: Set by scripts/vcan_ci.sh inside its VM: there, a missing vcan0 is a failure, not a skip.
REQUIRE_VCAN = os.environ.get("CRPI_REQUIRE_VCAN") == "1"
