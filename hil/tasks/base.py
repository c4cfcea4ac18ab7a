"""The interface every task implements."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


class Task:
    """An MDP over a plant. Subclasses set the attributes and implement the methods.

    Attributes
    ----------
    name : str
    state_names : tuple of str
        The policy's state vector, in order.
    action_names : tuple of str
    gamma : float
    period : float
        The control period in seconds.
    max_episode_steps : int or None
        The length limit of an exploration episode (None: until absorbing).
    command_message : str
        The DBC message that carries the actuator command.
    measurement_message : str
        The DBC message the node answers each Sync with.
    train_settings : dict
        The ``crpi.train`` overrides measured to work on this task (the shipped policies
        use them).
    explore_episodes : int
        How many random-policy episodes the shipped policy was trained on.
    """

    name: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    gamma: float
    period: float
    max_episode_steps: int | None
    command_message: str
    measurement_message: str
    train_settings: dict[str, Any]
    explore_episodes: int

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    def check_action(self, action: int) -> int:
        a = int(action)
        if a != action or not 0 <= a < self.n_actions:
            raise ValueError(
                f"{self.name}: action must be an integer in [0, {self.n_actions}), got {action!r}"
            )
        return a

    def command(self, action: int, state: NDArray[np.float64]) -> dict[str, float]:
        """The command message's actuator signals (without enable and E2E fields)."""
        raise NotImplementedError

    def zero_command(self) -> dict[str, float]:
        """The actuator signals of the stop command (sent with enable = 0)."""
        raise NotImplementedError

    def reward(self, state: NDArray[np.float64]) -> float:
        raise NotImplementedError

    def absorbing(self, state: NDArray[np.float64]) -> bool:
        raise NotImplementedError

    def initial_state(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A plant state drawn from the exploration start distribution."""
        raise NotImplementedError

    def policy_state(self, plant_state: NDArray[np.float64]) -> NDArray[np.float64]:
        """The policy's state vector from a full plant state."""
        raise NotImplementedError

    def person_start(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A plant state a person can set by hand on a real rig (``hil learn``'s resets),
        as SimControl stages it on the emulator."""
        raise NotImplementedError

    def reset_instructions(self, start: NDArray[np.float64] | None) -> str:
        """What the operator is asked to do before an episode (``--manual-reset``)."""
        raise NotImplementedError

    def episode_outcome(self, steps: int, absorbed: bool) -> dict[str, Any]:
        """The task's outcome of one episode of ``steps`` actions, ``absorbed`` when it ended
        in an absorbing state (``hil learn``)."""
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "state": list(self.state_names),
            "actions": list(self.action_names),
            "gamma": self.gamma,
            "period": self.period,
        }
