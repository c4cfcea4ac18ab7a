"""Shared fixtures: small pendulum data sets and policies trained once per session."""

from __future__ import annotations

import gc
import logging
import os
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # so the suite also runs without PYTHONPATH=.
    sys.path.insert(0, str(REPO_ROOT))

from hosts import REQUIRE_VCAN, has_vcan0  # noqa: E402

import crpi  # noqa: E402
from firmware_sim.plants.pendulum import collect_random_episodes  # noqa: E402


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Tests marked ``vcan`` need vcan0: skipped with the reason where the kernel has no CAN
    (this machine's), failed instead when ``CRPI_REQUIRE_VCAN=1`` (the VM stage of CI)."""
    if item.get_closest_marker("vcan") is None or has_vcan0():
        return
    if REQUIRE_VCAN:
        pytest.fail("CRPI_REQUIRE_VCAN=1 but there is no vcan0 (AF_CAN and /sys/class/net/vcan0)")
    pytest.skip("no vcan0 on this host (the kernel has no CAN); scripts/vcan_ci.sh runs it in a VM")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def cli_env() -> dict[str, str]:
    """The environment for ``python -m crpi.cli`` subprocesses: the repo on PYTHONPATH."""
    env = dict(os.environ)
    old = env.get("PYTHONPATH")
    env["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + old if old else "")
    return env


@pytest.fixture(scope="session")
def pendulum_samples() -> crpi.Samples:
    """30 random-policy pendulum episodes (about 250 transitions)."""
    return crpi.Samples(**collect_random_episodes(30, np.random.default_rng(0)))


@pytest.fixture(scope="session")
def trained_policies(pendulum_samples: crpi.Samples) -> dict[str, tuple[crpi.Policy, dict]]:
    """One small policy per training method, trained once for the whole session.

    LSPI rarely converges on 250 samples and FCM may hit its limit; those warnings are
    expected here and silenced.
    """
    out = {}
    for method in crpi.METHODS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", crpi.ConvergenceWarning)
            out[method] = crpi.train(pendulum_samples, method, seed=0)
    return out


class _LeakedBuses(logging.Handler):
    """Collects python-can's own leak report: ``BusABC.__del__`` logs "... was not properly
    shut down" for a bus collected before its ``shutdown()``."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.leaks: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if "was not properly shut down" in text:
            self.leaks.append(text)


_buses_opened = [0]  # python-can buses made in this process so far


def _count_buses() -> None:
    import can

    init = can.BusABC.__init__

    def counting_init(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        _buses_opened[0] += 1
        init(self, *args, **kwargs)

    can.BusABC.__init__ = counting_init  # type: ignore[method-assign]


_count_buses()


@pytest.fixture(autouse=True)
def no_leaked_bus() -> Iterator[None]:
    """Every python-can bus a test opens is shut down by the end of it (python-can's leak
    check, made a failure): collected at the end of the test, a bus that was not shut down
    reports itself. The full collection (some 0.1 s) runs only after a test that opened a
    bus in this process."""
    handler = _LeakedBuses()
    logger = logging.getLogger("can")
    logger.addHandler(handler)
    opened = _buses_opened[0]
    try:
        yield
        if _buses_opened[0] != opened:
            gc.collect()
    finally:
        logger.removeHandler(handler)
    assert not handler.leaks, f"python-can buses not shut down: {handler.leaks}"
