"""A dynamics model fitted to the logged transitions, used only to make data and to rank
candidate policies before a reset is spent on them (Dyna-style).

:class:`LinearModel` is ``s' = A s + B u + c + e`` on the filtered policy states, with ``u``
the actuator command of the action (the cart-pole's force), fitted by (ridge-regularised)
least squares; ``e`` is Gaussian with the residuals' covariance. Pure numpy: deterministic in
its inputs and in the generator it is given.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["LinearModel", "fit_linear_model", "model_rollout", "synthetic_episodes"]


@dataclass
class LinearModel:
    """``s' = A s + B u + c`` with Gaussian residuals of covariance ``noise_cov``."""

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    c: NDArray[np.float64]
    noise_cov: NDArray[np.float64]
    n_samples: int = 0

    @property
    def state_dim(self) -> int:
        return int(self.A.shape[0])

    def predict(self, states: ArrayLike, inputs: ArrayLike) -> NDArray[np.float64]:
        """The mean next states (n, d) for states (n, d) and inputs (n, m) or (n,)."""
        s = np.atleast_2d(np.asarray(states, dtype=np.float64))
        u = np.asarray(inputs, dtype=np.float64).reshape(s.shape[0], -1)
        out: NDArray[np.float64] = s @ self.A.T + u @ self.B.T + self.c
        return out

    def sample(
        self, states: ArrayLike, inputs: ArrayLike, rng: np.random.Generator
    ) -> NDArray[np.float64]:
        """Next states with the residual noise drawn from ``rng``."""
        mean = self.predict(states, inputs)
        noise = rng.multivariate_normal(
            np.zeros(self.state_dim), self.noise_cov, size=mean.shape[0], method="cholesky"
        )
        out: NDArray[np.float64] = mean + noise
        return out

    def describe(self) -> dict[str, Any]:
        return {
            "A": np.round(self.A, 6).tolist(),
            "B": np.round(self.B, 6).tolist(),
            "c": np.round(self.c, 6).tolist(),
            "noise_std": np.round(np.sqrt(np.diag(self.noise_cov)), 6).tolist(),
            "samples": self.n_samples,
        }


def fit_linear_model(
    states: ArrayLike,
    inputs: ArrayLike,
    next_states: ArrayLike,
    *,
    ridge: float = 1e-6,
    offset: bool = True,
) -> LinearModel:
    """Least squares ``s' ~ A s + B u (+ c)``; ``ridge`` (relative to the regressors' scale)
    keeps the fit defined on little or degenerate data."""
    s = np.atleast_2d(np.asarray(states, dtype=np.float64))
    n, d = s.shape
    u = np.asarray(inputs, dtype=np.float64).reshape(n, -1)
    y = np.asarray(next_states, dtype=np.float64).reshape(n, d)
    if n == 0:
        raise ValueError("fit_linear_model needs at least one transition")
    cols = [s, u] + ([np.ones((n, 1))] if offset else [])
    X = np.hstack(cols)
    scale = np.sqrt(np.mean(X * X, axis=0)) + 1e-12
    Xs = X / scale
    G = Xs.T @ Xs + ridge * n * np.eye(X.shape[1])
    W = np.linalg.solve(G, Xs.T @ y) / scale[:, None]  # (p, d)
    resid = y - X @ W
    dof = max(n - X.shape[1], 1)
    cov = resid.T @ resid / dof + 1e-18 * np.eye(d)
    m = u.shape[1]
    c = W[d + m] if offset else np.zeros(d)
    return LinearModel(
        A=W[:d].T.copy(), B=W[d : d + m].T.copy(), c=np.array(c), noise_cov=cov, n_samples=n
    )


def synthetic_episodes(
    model: LinearModel,
    *,
    n_episodes: int,
    starts: Callable[[np.random.Generator, int], NDArray[np.float64]],
    action_input: NDArray[np.float64],
    reward: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    absorbing: Callable[[NDArray[np.float64]], NDArray[np.bool_]],
    rng: np.random.Generator,
    max_steps: int = 200,
    noise: bool = True,
) -> dict[str, NDArray[Any]]:
    """Random-action episodes through the model, all at once: ``crpi.Samples`` arrays in
    episode order (an episode's rows are consecutive). ``action_input[a]`` is the model input
    of action ``a``; ``reward`` / ``absorbing`` take a batch of next states."""
    n_actions = len(action_input)
    s = starts(rng, n_episodes)
    alive = np.ones(n_episodes, dtype=bool)
    ids = np.arange(n_episodes)
    out: dict[str, list[NDArray[Any]]] = {
        k: [] for k in ("states", "actions", "rewards", "next_states", "absorbing", "episode")
    }
    for _ in range(max_steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        a = rng.integers(n_actions, size=idx.size)
        u = action_input[a]
        nxt = model.sample(s[idx], u, rng) if noise else model.predict(s[idx], u)
        done = absorbing(nxt)
        out["states"].append(s[idx].copy())
        out["actions"].append(a)
        out["rewards"].append(reward(nxt))
        out["next_states"].append(nxt)
        out["absorbing"].append(done)
        out["episode"].append(ids[idx])
        s[idx] = nxt
        alive[idx[done]] = False
    cat = {k: np.concatenate(v) for k, v in out.items()}
    order = np.argsort(cat["episode"], kind="stable")
    return {k: v[order] for k, v in cat.items()}


def model_rollout(
    model: LinearModel,
    act_batch: Callable[[NDArray[np.float64]], NDArray[np.int64]],
    starts: NDArray[np.float64],
    *,
    action_input: NDArray[np.float64],
    absorbing: Callable[[NDArray[np.float64]], NDArray[np.bool_]],
    steps: int,
    rng: np.random.Generator,
) -> NDArray[np.int64]:
    """Steps each start stays non-absorbing under the greedy policy in the model (capped at
    ``steps``)."""
    s = np.array(starts, dtype=np.float64)
    n = s.shape[0]
    balanced = np.zeros(n, dtype=np.int64)
    alive = np.ones(n, dtype=bool)
    for _ in range(steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        a = np.asarray(act_batch(s[idx]), dtype=np.int64)
        nxt = model.sample(s[idx], action_input[a], rng)
        done = absorbing(nxt)
        balanced[idx[~done]] += 1
        alive[idx[done]] = False
        s[idx] = nxt
    return balanced
