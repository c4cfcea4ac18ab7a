"""SIGINT and SIGTERM during ``hil learn``."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from hil.episodes import Stopped, say

__all__ = ["Signals"]


class Signals:
    """SIGINT and SIGTERM for the whole of ``hil learn``, in one handler.

    During an episode the running controller is asked to stop (it finishes its cycle and
    sends the stop command); at the operator's prompt :class:`Stopped` is raised at once.
    Between episodes it is raised at the next safe point: when the training in progress ends
    (an exception raised inside joblib's worker management or a thread's start leaves
    them half made: seen as "cannot join thread before it is started" and as a Stopped that
    escaped every handler), at the next episode's start, and when a :meth:`bookkeeping`
    block ends, so that ``learn.json`` and ``best.npz`` are always written together."""

    def __init__(self) -> None:
        self.previous: dict[int, Any] = {}
        self.code: int | None = None
        self.controller: Any = None  # the controller of the running episode
        self.prompting = False  # waiting for the operator's Enter
        self._critical = 0
        self._raised = False
        self._told = False  # the deferred stop was announced

    def handler(self, signum: int, frame: Any) -> None:
        from hil.loop import ExitCode

        code = 143 if signum == signal.SIGTERM else 130
        if self.code is None:
            self.code = code
        if self.controller is not None and not self.prompting:
            self.controller.request_stop(ExitCode(code))
            return
        if self.prompting and self._critical == 0 and not self._raised:
            self._raised = True
            raise Stopped(code, "interrupted")  # the operator's prompt: nothing else runs
        if not self._told and not self._raised:
            self._told = True
            # above the progress bar (tqdm's lock is re-entrant: safe in this handler)
            say(
                "hil learn: stopping once the work in progress (a training, or writing the "
                "run folder) ends"
            )

    def check(self) -> None:
        """Raise :class:`Stopped` if a signal came (once: the stop is then under way)."""
        if self.code is not None and not self._raised:
            self._raised = True
            raise Stopped(self.code, "interrupted")

    @contextmanager
    def bookkeeping(self) -> Iterator[None]:
        self._critical += 1
        try:
            yield
        finally:
            self._critical -= 1
        if self._critical == 0:
            self.check()

    def install(self) -> None:
        for s in (signal.SIGINT, signal.SIGTERM):
            self.previous.setdefault(s, signal.getsignal(s))
            signal.signal(s, self.handler)

    def restore(self) -> None:
        for s, h in self.previous.items():
            signal.signal(s, h)
