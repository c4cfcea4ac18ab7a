"""BLAS on one thread for the many mid-sized products of LSTDQ and FCM.

``threadpoolctl.threadpool_limits`` scans the loaded libraries on every call (about 1-2 ms,
reading ``/proc/self/maps``), which is as long as a whole small LSPI. A
``ThreadpoolController`` made once does the scan once; the BLAS that numpy loaded at import is
the one it controls.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from threadpoolctl import ThreadpoolController


@lru_cache(maxsize=1)
def _controller() -> ThreadpoolController:
    return ThreadpoolController()


def one_blas_thread() -> Any:
    """A context manager: BLAS limited to one thread inside it; results do not change."""
    return _controller().limit(limits=1, user_api="blas")
