"""When each cycle starts: absolute deadlines on ``time.monotonic_ns`` in realtime, as fast as
the node answers in lockstep; overruns counted and skipped, never caught up in a burst."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["Schedule", "sleep_until"]


def sleep_until(target_ns: int) -> None:
    """Sleep to ``target_ns`` on an absolute deadline: coarse sleep, then a short spin."""
    while True:
        left = target_ns - time.monotonic_ns()
        if left <= 0:
            return
        if left > 300_000:
            time.sleep((left - 200_000) / 1e9)


class Schedule:
    """The cycle clock of one run.

    ``wait()`` returns (now, deadline) of the next cycle: in realtime it sleeps to the cycle's
    start and the answer is waited for until ``deadline_fraction`` of the period; in lockstep
    the cycle starts at once and the answer is waited for ``lockstep_timeout``. ``advance()``
    moves to the following cycle and, in realtime, returns the whole periods missed when the
    cycle ran past the next start (an overrun): those cycles are skipped."""

    def __init__(
        self, period: float, realtime: bool, deadline_fraction: float, lockstep_timeout: float
    ) -> None:
        self.period_ns = round(period * 1e9)
        self.realtime = realtime
        self.deadline_ns = int(self.period_ns * deadline_fraction)
        self.lockstep_timeout_ns = int(lockstep_timeout * 1e9)
        self.start_ns = self.next_ns = time.monotonic_ns()
        self.lateness_ns = 0  # how late the last realtime cycle woke up

    def start(self) -> None:
        self.start_ns = self.next_ns = time.monotonic_ns()

    def elapsed_s(self) -> float:
        """Scheduled time since the start (what ``LoopConfig.duration`` limits)."""
        return (self.next_ns - self.start_ns) / 1e9

    def wait(self, idle: Callable[[int], None] = sleep_until) -> tuple[int, int]:
        """(now, deadline) of the next cycle; in realtime ``idle(start_ns)`` passes the time
        to its start (the controller reads the bus meanwhile)."""
        if self.realtime:
            idle(self.next_ns)
            now = time.monotonic_ns()
            self.lateness_ns = now - self.next_ns
            return now, self.next_ns + self.deadline_ns
        now = time.monotonic_ns()
        return now, now + self.lockstep_timeout_ns

    def rebase(self) -> None:
        """The next cycle at once, then on period (after a reset or a wait for a person)."""
        self.next_ns = time.monotonic_ns()

    def advance(self) -> tuple[int, int]:
        """(missed cycles, how late in ns) after moving to the next cycle; (0, 0) on time."""
        self.next_ns += self.period_ns
        if not self.realtime:
            return 0, 0
        late = time.monotonic_ns() - self.next_ns
        if late <= 0:
            return 0, 0
        missed = late // self.period_ns + 1
        self.next_ns += missed * self.period_ns
        return int(missed), int(late)
