"""The loop's safety rules, in one place (docs/safety.md lists each with the test that guards
it). Each check returns the reason for a FAULT, or None; the controller acts on the reason
(it sends the zero command with ``enable = 0`` and stays stopped).

- no valid frame for more than ``max_missing`` cycles in a row;
- more than ``max_e2e_errors`` crc, stale (sync) or wrong-length frames, or unreadable lines,
  in the last ``e2e_window`` cycles;
- more than ``max_missing`` failed sends in a row, or failed command sends in a row (the Syncs
  between them may go out);
- a state outside the task's safe range (``Task.safe_limits``), or not finite.

The node's own rules (reboot, FAULT heartbeat) and an unexpected error are the controller's:
they need its view of the node and of the run.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping, Sequence

import numpy as np

from hil.loop.config import LoopConfig

__all__ = ["SafetyRules"]


class SafetyRules:
    """The counting state of the rules above over one run."""

    def __init__(self, config: LoopConfig, limits: Mapping[str, float]) -> None:
        self.config = config
        self.limits = dict(limits)
        self.errors: collections.deque[int] = collections.deque(maxlen=config.e2e_window)
        self.missing_run = 0  # cycles in a row without a valid frame
        self.send_fail_run = 0  # failed sends of any frame in a row
        self.command_fail_run = 0  # failed command sends in a row (Syncs between them)

    # -- frames ---------------------------------------------------------------------------
    def frame_error(self) -> None:
        """A bad crc, a stale answer, a wrong length or an unreadable line."""
        self.errors.append(1)

    def frame_ok(self) -> None:
        self.missing_run = 0
        self.errors.append(0)

    def frame_missing(self) -> str | None:
        self.missing_run += 1
        if self.missing_run > self.config.max_missing:
            return f"no valid frame for {self.missing_run} cycles"
        return None

    def error_rate(self) -> str | None:
        n = sum(self.errors)
        if n > self.config.max_e2e_errors:
            return f"{n} crc/sync errors in the last {len(self.errors)}"
        return None

    # -- sends ----------------------------------------------------------------------------
    def sent(self, command: bool) -> None:
        self.send_fail_run = 0
        if command:
            self.command_fail_run = 0

    def send_failed(self, command: bool, exc: BaseException) -> str | None:
        self.send_fail_run += 1
        if command:
            self.command_fail_run += 1
        if self.send_fail_run > self.config.max_missing:
            return f"cannot send on the bus ({self.send_fail_run} times in a row): {exc}"
        if self.command_fail_run > self.config.max_missing:
            # Syncs go out and answers come back, but the node gets no command: its own
            # watchdog would stop the actuator; the loop stops first.
            return f"cannot send the command ({self.command_fail_run} cycles in a row): {exc}"
        return None

    # -- the state ------------------------------------------------------------------------
    def unsafe(self, state: np.ndarray, names: Sequence[str]) -> str | None:
        """Outside the task's safe range (wider than its reward region), or not finite."""
        if not np.all(np.isfinite(state)):
            return f"non-finite state {state}"
        names = list(names)
        for name, limit in self.limits.items():
            if name in names and abs(state[names.index(name)]) > limit:
                unit = _unit(name)
                value = state[names.index(name)]
                return f"{name} = {value:.3f} {unit} outside +-{_limit_text(limit, unit)}"
        return None


def _unit(name: str) -> str:
    """The unit of a state component, by its name: angles in rad, positions in m."""
    return "rad" if name.startswith("theta") else "m"


def _limit_text(limit: float, unit: str) -> str:
    """A limit as people read it: ``0.785 rad (45 deg)``, ``0.45 m``."""
    import math

    if unit == "rad":
        return f"{limit:.3f} rad ({math.degrees(limit):.0f} deg)"
    return f"{limit:g} {unit}"
