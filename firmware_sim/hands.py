"""The person at the rig (``firmware-sim serve --hands``): puts the plant at a new start after
the host's stop command, as an operator does between the episodes of ``hil learn
--manual-reset``.

What the hands do, and when:

* **Armed by the host's stop.** A valid command with ``enable = 0`` that takes the node from
  ACTIVE to READY (the host stopped driving) arms them; so does power-up (a rig is set before
  its first run). An enabled command, a ``SimControl`` reset (commands 0 and 3) or a latched
  FAULT disarm them: the rig is driven, or set by someone else.
* **After a moment at rest.** When the plant has been command-less (no enabled command) for
  :data:`REST_PERIODS` control period since the stop, the hands put it at a new start. The
  moment is counted in periods of plant time so that it means the same in both timing modes:
  in lockstep the plant advances one period per Sync, in realtime on the wall clock. It is one
  period because that is the longest moment that works in lockstep: ``hil learn
  --manual-reset`` prompts after the stop, and after Enter reads 3 frames at rest (the filter's
  warm-up) and acts on the 4th; the plant stands still while the host waits (no Sync), so the
  first Sync after the stop is the only period there is before the warm-up, and the start must
  be in place by its answer. In lockstep the hands act at that Sync, before it is answered; in
  realtime one period after the stop (the node's tick), and they *hold* the plant there (it is
  not integrated) until the host's next Sync, as a person holds the pole until the loop starts.
* **A person-like start**, drawn from the hands' own generator (seeded from the node's seed, a
  stream apart from the plant noise, so that the same seed gives the same starts in either
  mode, whatever the noise drew): the positions from the task's ``person_start`` (cart-pole
  |x| <= 0.1 m, |theta| <= 0.05 rad; pendulum |theta| <= 0.1 rad), and a small residual motion
  as the hand leaves the plant: every velocity (a ``*_dot`` state) uniform in
  +-:data:`RESIDUAL_SPEED` (m/s or rad/s).

:class:`Hands` decides; the node (:class:`firmware_sim.node.NodeFirmware`) tells it what the
host did and places the plant when it says so.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "HANDS_STREAM",
    "KEPT_STARTS",
    "RESIDUAL_SPEED",
    "REST_PERIODS",
    "Hands",
    "hands_plants",
    "serves",
]

#: Control periods the plant stays command-less after the stop before the hands set it.
REST_PERIODS = 1
#: |velocity| a hand leaves behind, per velocity component (m/s for x_dot, rad/s for theta_dot).
RESIDUAL_SPEED = 0.02
#: The hands' generator is ``default_rng([seed, HANDS_STREAM])``: apart from the plant's.
HANDS_STREAM = 0x4A4E44  # "HND"
#: The latest starts set by hand that the node's statistics keep.
KEPT_STARTS = 64


def serves(plant: str) -> bool:
    """Whether ``--hands`` can play the person at ``plant``'s rig: a balancing rig, whose
    pole a person sets upright by hand (and its cart near the centre); not the P3-AT."""
    from hil.tasks import get_task
    from hil.tasks.base import BalancingTask

    return isinstance(get_task(plant), BalancingTask)


def hands_plants() -> list[str]:
    """The plants ``--hands`` serves."""
    from firmware_sim.plants import PLANTS

    return [name for name in PLANTS if serves(name)]


class Hands:
    """When the person at the rig acts (see the module doc), and the starts it sets.

    Parameters
    ----------
    task : the node's task (``hil.tasks``): ``person_start`` and ``plant_state_names``
    seed : the node's seed (None: unseeded)
    period : the control period (s)
    realtime : whether the node integrates on the wall clock (then the hands hold the plant
        from placing it until the next Sync)
    """

    def __init__(self, task: Any, seed: int | None, period: float, *, realtime: bool) -> None:
        self.task = task
        self.period = float(period)
        self.realtime = bool(realtime)
        self.reseed(seed)
        self._speeds = [i for i, name in enumerate(task.plant_state_names) if name.endswith("_dot")]
        self.armed = True  # power-up: the rig is set before the first run
        self.holding = False
        self._since = -np.inf  # realtime: the plant time (monotonic s) of the stop
        self._periods = REST_PERIODS  # lockstep: periods at rest since the stop
        self.placed = 0

    def reseed(self, seed: int | None) -> None:
        """A new generator from ``seed`` (the node's, also after a SimControl reseed)."""
        self.rng = np.random.default_rng(None if seed is None else [int(seed), HANDS_STREAM])

    # -- what the host did ---------------------------------------------------------------------
    def stopped(self, now: float) -> None:
        """The host's stop took the node from ACTIVE to READY at ``now`` (monotonic s)."""
        self.armed, self.holding = True, False
        self._since, self._periods = now, 0

    def let_go(self) -> None:
        """The rig is driven (an enabled command), set by someone else (SimControl) or
        stopped by a FAULT: the hands keep off until the next stop."""
        self.armed = self.holding = False

    # -- when to act -----------------------------------------------------------------------------
    def due_at_sync(self, now: float) -> bool:
        """A Sync arrived at ``now``: whether to set the plant before it is answered. In
        lockstep the Sync ends one more period at rest; in realtime the plant time since the
        stop decides."""
        if not self.armed:
            return False
        if self.realtime:
            return self.due_at_tick(now)
        self._periods += 1
        return self._periods >= REST_PERIODS

    def due_at_tick(self, now: float) -> bool:
        """Realtime, between frames: whether the moment at rest has passed."""
        return (
            self.realtime and self.armed and now - self._since >= REST_PERIODS * self.period - 1e-9
        )

    # -- acting ----------------------------------------------------------------------------------
    def start(self) -> NDArray[np.float64]:
        """Draw the next start (and disarm): a person-like pose with a residual motion.
        In realtime the hands then hold the plant there until :meth:`release`."""
        state = np.asarray(self.task.person_start(self.rng), dtype=np.float64).copy()
        for i in self._speeds:
            state[i] = self.rng.uniform(-RESIDUAL_SPEED, RESIDUAL_SPEED)
        self.armed = False
        self.holding = self.realtime
        self.placed += 1
        return state

    def release(self) -> None:
        """The host's loop starts (a Sync): the hand leaves the plant."""
        self.holding = False
