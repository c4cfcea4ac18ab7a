"""The episode hook of :class:`hil.loop.Controller` that ``hil collect`` and ``hil learn``
share: how an episode starts (a reset through SimControl, or the operator asked to set the
rig), when it ends, and the operator's start check.

Before each episode:

* on the emulator (``manual`` False) the start goes out through SimControl: the plant state
  ``start`` staged and set (commands 2 and 3, ``hil.run.stage_start``), or, with no
  ``start``, a reset to a state the node draws from ``Task.initial_state`` (command 0);
* on a real rig (``manual``) the stop command goes out (enable 0), one line on stderr says
  what to set and ends with "press Enter", and one line is read from stdin. With ``check``,
  the start the operator set is checked at the end of the warm-up (``Task.start_problems``):
  a refused start is asked for again within the same controller run, and the
  :data:`MAX_START_REFUSALS`-th refusal in a row stops the run.

An episode ends at an absorbing state or after ``max_steps`` actions.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np

from hil.protocol import SimCommand
from hil.tasks import Task

__all__ = ["ASK", "MAX_START_REFUSALS", "Episodes", "Stopped", "ask_operator", "say"]

#: The most starts the check refuses in a row before the run stops.
MAX_START_REFUSALS = 20

#: The operator's prompt after its header: the stop command has just gone out, and the loop
#: reads its warm-up frames as soon as Enter is pressed (it ends with "press Enter").
ASK = "the actuator is off; {what}; let go as the loop starts, when you press Enter"


class Stopped(BaseException):
    """The run must stop: a fault, a lost bus, a signal, or the operator (stdin closed, or
    too many refused starts). Like KeyboardInterrupt it is a stop, not an error: it passes
    through the controller's run (which sends the stop command on its way out) without
    being taken for an unexpected error there."""

    def __init__(self, exit_code: int, reason: str) -> None:
        super().__init__(reason)
        self.exit_code = exit_code


def say(text: str) -> None:
    """One line on stderr, on a line of its own: a progress bar (tqdm, on stderr too) is
    cleared for it and drawn again below it."""
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr)
    sys.stderr.flush()


def ask_operator(text: str, stdin: TextIO | None = None) -> None:
    """Say ``text`` and wait for the operator's Enter (one line of ``stdin``, default
    ``sys.stdin``); :class:`Stopped` (exit code 2) when stdin is closed."""
    say(text)
    line = (sys.stdin if stdin is None else stdin).readline()
    if line == "":
        raise Stopped(2, "stdin closed while waiting for the operator (--manual-reset)")


class Episodes:
    """``count`` episodes in one controller run (see the module doc).

    header : the first words of the operator's prompt for episode n (1 for the first)
    instructions : what the operator is asked to set; None: ``Task.reset_instructions``
        of ``start``
    start : the start of every episode: staged through SimControl on the emulator, asked
        for by ``Task.reset_instructions`` on a rig; None: a SimControl reset to a drawn
        exploration start (the emulator), whatever the operator sets (a rig)
    signals : ``hil learn``'s signal handler (``hil.learn.signals.Signals``): told which
        controller runs, and checked before each prompt
    on_end : called with the steps of each episode that ended

    A refused start gives no sample: the episode's CAN log holds the refused warm-ups, every
    command of them with enable = 0 (``hil.logs`` pairs cycles only after an enabled command,
    and starts its filter again at the stop command sent before each prompt, as the loop
    does). ``refusals`` counts the refused starts of the last episode; ``cycles_refused`` is
    how many cycles of the run came before its accepted start (not rig time of the episode).
    """

    def __init__(
        self,
        task: Task,
        count: int = 1,
        *,
        max_steps: int | None,
        header: Callable[[int], str],
        manual: bool = False,
        check: bool = False,
        instructions: str | None = None,
        start: np.ndarray | None = None,
        prompt: Callable[[str], None] = ask_operator,
        signals: Any = None,
        on_end: Callable[[int], None] | None = None,
    ) -> None:
        self.task = task
        self.count = int(count)
        self.max_steps = max_steps
        self.header = header
        self.manual = manual
        self.check = check
        self.instructions = instructions
        self.start = start
        self.prompt = prompt
        self.signals = signals
        self.on_end = on_end
        self.started = 0  # episodes begun
        self.lengths: list[int] = []  # the steps of every episode that ended
        self.steps = 0  # of the last episode that ended
        self.absorbed = False  # whether it ended in an absorbing state
        self.ended = False
        self.refusals = 0
        self.cycles_refused = 0
        self._refused: str | None = None  # why the last start was refused, until re-asked

    def begin(self, controller: Any) -> bool:
        if self._refused is not None:  # the start check refused: the operator sets it again
            why, self._refused = self._refused, None
            if self.refusals >= MAX_START_REFUSALS:
                raise Stopped(
                    3,
                    f"the start was refused {self.refusals} times in a row (the last time: {why})",
                )
            self.cycles_refused = int(controller.stats.cycles)
            self._ask(
                controller, f"{self.header(self.started)}: {why}: set it again, then press Enter"
            )
            return True
        if self.started >= self.count:
            return False
        self.started += 1
        self.refusals = 0
        if self.signals is not None:
            self.signals.controller = controller
        if self.manual:
            what = self.instructions
            if what is None:
                what = self.task.reset_instructions(self.start)
            self._ask(controller, f"{self.header(self.started)}: {ASK.format(what=what)}")
        elif self.start is not None:
            from hil.run import stage_start

            stage_start(controller, self.start)
        else:
            controller.send_frame(
                controller.codec.encode(
                    "SimControl",
                    {"command": SimCommand.RESET_RANDOM, "target_node": self.task.node_id},
                )
            )
        return True

    def _ask(self, controller: Any, text: str) -> None:
        """The stop command, then the prompt (a signal meanwhile stops at once)."""
        controller.send_stop()
        if self.signals is not None:
            self.signals.check()  # a signal before the prompt: no prompt
            self.signals.prompting = True
        try:
            self.prompt(text)
        finally:
            if self.signals is not None:
                self.signals.prompting = False

    def check_start(self, first: np.ndarray, state: np.ndarray) -> bool:
        """The start the operator set, at the end of the warm-up (:class:`hil.loop.StartCheck`):
        accepted at once without ``check``."""
        if not self.check:
            return True
        problems = self.task.start_problems(first, state)
        if not problems:
            return True
        self.refusals += 1
        self._refused = "; ".join(problems)
        return False

    def done(self, state: np.ndarray, steps: int) -> bool:
        absorbed = bool(self.task.absorbing(state))
        if absorbed or (self.max_steps is not None and steps >= self.max_steps):
            self.steps, self.absorbed, self.ended = int(steps), absorbed, True
            self.lengths.append(int(steps))
            if self.on_end is not None:
                self.on_end(int(steps))
            return True
        return False
