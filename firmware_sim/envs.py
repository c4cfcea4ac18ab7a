"""Gymnasium environments: each task of :mod:`hil.tasks` over its plant, in pure simulation.

For fast sample collection without a bus, and for people who want to try other RL libraries
on our plants. The observation is the task's state vector of the TRUE plant state (no encoder
quantisation or estimator); the controller over CAN sees the filtered measurement instead.

    import gymnasium as gym
    import firmware_sim.envs  # registers the environments
    env = gym.make("crpi-hil/CartPole-v0")
    env = gym.make("crpi-hil/CartPole-v0", variant=3)  # plant variant 3 (docs/plants.md)
    env = gym.make("crpi-hil/P3at-v0", variant=2, params={"slip_noise_std": 0.0})

``variant=N`` builds the plant from ``Params.variant(N)`` (0, the default, is the nominal
plant); ``params`` is either a whole parameter dataclass (then without ``variant``) or a
mapping of overrides applied on top of the variant, as ``firmware-sim serve --variant N
--plant-param NAME=VALUE`` does. ``env.unwrapped.params`` is the constants in use.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from crpi import SAMPLE_FIELDS
from hil.tasks import CARTPOLE, P3AT, Task

__all__ = ["CartPoleEnv", "P3atEnv", "random_episodes"]


def _resolve_params(plant: str, params: object, variant: int | str | None) -> Any:
    """The plant's constants from ``params`` (a dataclass, a mapping of overrides or None)
    and ``variant``."""
    from firmware_sim.plants.params import params_class, plant_params

    cls = params_class(plant)
    if params is None or isinstance(params, Mapping):
        return plant_params(plant, 0 if variant is None else variant, params)
    if not isinstance(params, cls):
        raise TypeError(
            f"params must be a {cls.__name__} or a mapping of overrides, "
            f"got {type(params).__name__}"
        )
    if variant is not None:
        raise ValueError("give variant= or a whole params dataclass, not both")
    return params


class _TaskEnv(gym.Env[NDArray[np.float64], np.int64]):
    """A task over its plant: reset from the task's exploration start (or ``options``), step
    one control period, reward and termination from the task."""

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium's own convention
    start_option = "state"

    def __init__(self, task: Task, obs_high: NDArray[np.float64]) -> None:
        self.task = task
        self.observation_space = spaces.Box(-obs_high, obs_high, dtype=np.float64)
        self.action_space = spaces.Discrete(task.n_actions)
        self.plant = self._make_plant(np.random.default_rng())

    def _make_plant(self, rng: np.random.Generator) -> Any:
        raise NotImplementedError

    def _apply(self, action: int) -> None:
        """Turn the action into the plant's command and advance one control period."""
        raise NotImplementedError

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        super().reset(seed=seed)
        self.plant = self._make_plant(self.np_random)
        start = (options or {}).get(self.start_option)
        state = self.task.initial_state(self.np_random) if start is None else np.asarray(start)
        self.plant.reset(state)
        return self.task.policy_state(self.plant.state), {}

    def step(
        self, action: np.int64
    ) -> tuple[NDArray[np.float64], SupportsFloat, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in {self.action_space}, got {action!r}")
        self._apply(int(action))
        nxt = self.task.policy_state(self.plant.state)
        return nxt, self.task.reward(nxt), self.task.absorbing(nxt), False, {}


class CartPoleEnv(_TaskEnv):
    """The cart-pole balancing task (``hil.tasks.CARTPOLE``) over the cart-pole plant.
    ``options={"state": (x, x_dot, theta, theta_dot)}`` starts from a given state.
    ``params``: a ``CartPoleParams``, or overrides {name: value} on ``variant`` (default 0)."""

    def __init__(
        self,
        *,
        noise: bool = True,
        friction: bool = True,
        params: Any = None,
        variant: int | str | None = None,
    ) -> None:
        self._noise, self._friction = noise, friction
        self.params = _resolve_params(CARTPOLE.name, params, variant)
        # Bounds the states can reach before the episode ends: the track, and rates well
        # beyond anything the force limit allows within pi/15 of upright.
        super().__init__(CARTPOLE, np.array([0.5, 20.0, np.pi, 100.0]))

    def _make_plant(self, rng: np.random.Generator) -> Any:
        from firmware_sim.plants.cartpole import CartPole

        return CartPole(self.params, rng=rng, noise=self._noise, friction=self._friction)

    def _apply(self, action: int) -> None:
        obs = self.task.policy_state(self.plant.state)
        self.plant.step(self.task.command(action, obs)["force"], self.task.period)


class P3atEnv(_TaskEnv):
    """The P3-AT path-tracking task (``hil.tasks.P3AT``) over the P3-AT plant.
    ``options={"pose": (x, y, theta)}`` starts from a given pose. The observation is
    (y, theta); the PD law's rate term uses the true dy/dt. ``params``: a ``P3atParams``, or
    overrides {name: value} on ``variant`` (default 0)."""

    start_option = "pose"

    def __init__(
        self, *, noise: bool = True, params: Any = None, variant: int | str | None = None
    ) -> None:
        self._noise = noise
        self.params = _resolve_params(P3AT.name, params, variant)
        super().__init__(P3AT, np.array([1e3, np.pi]))  # y (m), theta in [-pi, pi]

    def _make_plant(self, rng: np.random.Generator) -> Any:
        from firmware_sim.plants.p3at import P3at

        return P3at(self.params, rng=rng, noise=self._noise)

    def _apply(self, action: int) -> None:
        y, theta = self.task.policy_state(self.plant.state)
        y_rate = float(np.mean(self.plant.wheel_speeds)) * float(np.sin(theta))
        cmd = self.task.command(action, np.array([y, theta, y_rate]))
        self.plant.step(cmd["v"], cmd["omega"], self.task.period)


gym.register(id="crpi-hil/CartPole-v0", entry_point="firmware_sim.envs:CartPoleEnv")
gym.register(
    id="crpi-hil/P3at-v0",
    entry_point="firmware_sim.envs:P3atEnv",
    max_episode_steps=P3AT.max_episode_steps,
)


def random_episodes(
    env_id: str, n_episodes: int, seed: int = 0, **env_kwargs: Any
) -> dict[str, np.ndarray]:
    """Random-policy episodes of a registered environment, as the arrays ``crpi.Samples``
    takes (``crpi.SAMPLE_FIELDS``, then ``episode``). Episode e resets
    with seed ``seed + e``; actions come from ``np.random.default_rng(seed)``. ``env_kwargs``
    go to ``gym.make`` (e.g. ``variant=3``)."""
    env = gym.make(env_id, **env_kwargs)
    rng = np.random.default_rng(seed)
    rows: list[tuple[Any, ...]] = []
    for e in range(n_episodes):
        obs, _ = env.reset(seed=seed + e)
        for _ in range(100_000):  # bounded: every task ends its episodes far sooner
            a = int(rng.integers(env.action_space.n))  # type: ignore[attr-defined]
            nxt, r, term, trunc, _ = env.step(a)
            rows.append((obs, a, r, nxt, term, e))
            obs = nxt
            if term or trunc:
                break
    env.close()
    names = (*SAMPLE_FIELDS, "episode")
    return {n: np.array(col) for n, col in zip(names, zip(*rows, strict=True), strict=True)}
