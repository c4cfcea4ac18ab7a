"""Transition samples (s, a, r, s', absorbing) collected from an MDP."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from crpi._io import MAX_MAGNITUDE, atomic_savez, load_npz
from crpi._validation import as_2d_float, check_finite
from crpi.errors import DataError, PolicyFileError

__all__ = ["MAX_ACTIONS", "SAMPLE_FIELDS", "Samples"]

#: The arrays of a :class:`Samples`, in the order of its constructor.
SAMPLE_FIELDS = ("states", "actions", "rewards", "next_states", "absorbing")

#: The largest action set accepted. LSTDQ solves an (n_actions * F)^2 system, so already 64
#: actions with 100 features ask for a 330 MB matrix; the tasks here have 3 and 5 actions.
MAX_ACTIONS = 64


def _real(name: str, value: ArrayLike) -> ArrayLike:
    """Refuse complex, string and object arrays before they are cast to float."""
    try:
        dtype = np.asarray(value).dtype
    except (TypeError, ValueError):
        return value  # ragged or odd input: as_2d_float says what is wrong with it
    if dtype.kind not in "biuf":
        raise DataError(f"{name} must be real numbers, got dtype {dtype}")
    return value


def _bounded(name: str, arr: NDArray[Any]) -> None:
    """Refuse values beyond :data:`crpi._io.MAX_MAGNITUDE` (finite, but absurd)."""
    if arr.size and float(np.max(np.abs(arr))) > MAX_MAGNITUDE:
        bad = np.unravel_index(int(np.argmax(np.abs(arr))), arr.shape)
        raise DataError(
            f"{name} holds {arr[bad]:.3g} at index {tuple(int(i) for i in bad)}; values "
            f"beyond +-{MAX_MAGNITUDE:.0e} are refused"
        )


class Samples:
    """A validated batch of transitions.

    Parameters
    ----------
    states : array of shape (n, d)
        The state in which each action was taken.
    actions : array of shape (n,)
        Integer action indices, ``0 <= a < n_actions``.
    rewards : array of shape (n,)
        The reward received for each transition.
    next_states : array of shape (n, d)
        The state reached. Its value is ignored where ``absorbing`` is true.
    absorbing : array of shape (n,)
        True where ``next_states`` is absorbing (terminal): its value is then zero.
    episode : array of shape (n,), optional
        The episode index of each transition, non-decreasing is not required.
    n_actions : int, optional
        The size of the action set. Defaults to ``max(actions) + 1``; give it when the data
        may not contain the highest action.

    Raises
    ------
    DataError
        When the shapes disagree, a value is not finite, an action is not an integer in
        range, or there is no sample at all. The message says what arrived.
    """

    __slots__ = ("absorbing", "actions", "episode", "n_actions", "next_states", "rewards", "states")

    def __init__(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        rewards: ArrayLike,
        next_states: ArrayLike,
        absorbing: ArrayLike,
        episode: ArrayLike | None = None,
        *,
        n_actions: int | None = None,
    ) -> None:
        s = as_2d_float("states", _real("states", states))
        n = s.shape[0]
        if n == 0:
            raise DataError("Samples needs at least one sample, got 0")
        s2 = as_2d_float("next_states", _real("next_states", next_states))
        if s2.shape != s.shape:
            raise DataError(f"next_states must have the shape of states {s.shape}, got {s2.shape}")
        _bounded("states", s)
        _bounded("next_states", s2)
        a = self._int_vector("actions", actions, n)
        if np.any(a < 0):
            raise DataError(f"actions must be >= 0, found {int(a.min())}")
        if n_actions is None:
            n_actions = int(a.max()) + 1
        elif isinstance(n_actions, bool) or not isinstance(n_actions, int | np.integer):
            raise DataError(f"n_actions must be an integer, got {n_actions!r}")
        elif n_actions < 1 or int(a.max()) >= n_actions:
            raise DataError(
                f"actions must lie in [0, {n_actions}), found {int(a.max())} "
                f"(n_actions={n_actions})"
            )
        if n_actions > MAX_ACTIONS:
            raise DataError(
                f"{n_actions} actions (highest action {int(a.max())}); at most {MAX_ACTIONS} "
                "are supported"
            )
        r = self._vector("rewards", rewards, n).astype(np.float64)
        check_finite("rewards", r)
        _bounded("rewards", r)
        ab = self._vector("absorbing", absorbing, n)
        if ab.dtype != np.bool_:
            if not np.all((ab == 0) | (ab == 1)):
                raise DataError("absorbing must be boolean (0/1)")
            ab = ab.astype(bool)
        ep = None if episode is None else self._int_vector("episode", episode, n)
        # C order whatever came in: the BLAS paths (and so the last bits of a fit) depend on
        # the memory layout, and the same transitions must give the same policy.
        self.states: NDArray[np.float64] = np.ascontiguousarray(s)
        self.actions: NDArray[np.int64] = a
        self.rewards: NDArray[np.float64] = np.ascontiguousarray(r)
        self.next_states: NDArray[np.float64] = np.ascontiguousarray(s2)
        self.absorbing: NDArray[np.bool_] = ab
        self.episode: NDArray[np.int64] | None = ep
        self.n_actions: int = int(n_actions)

    @staticmethod
    def _vector(name: str, value: ArrayLike, n: int) -> NDArray[Any]:
        arr = np.asarray(value)
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.shape != (n,):
            raise DataError(f"{name} must have shape ({n},) to match states, got {arr.shape}")
        if arr.dtype.kind not in "biuf":
            raise DataError(f"{name} must be numeric, got dtype {arr.dtype}")
        return arr

    @classmethod
    def _int_vector(cls, name: str, value: ArrayLike, n: int) -> NDArray[np.int64]:
        arr = cls._vector(name, value, n)
        if arr.dtype.kind == "f":
            check_finite(name, arr)
            if arr.size and float(np.max(np.abs(arr))) >= 2**53:
                raise DataError(f"{name} must be integers below 2**53, found {arr.max():.3g}")
            if not np.all(arr == np.round(arr)):
                bad = arr[arr != np.round(arr)][0]
                raise DataError(f"{name} must be integers, found {bad}")
        return arr.astype(np.int64)

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[1])

    @property
    def n_episodes(self) -> int | None:
        return None if self.episode is None else int(np.unique(self.episode).size)

    def __repr__(self) -> str:
        return (
            f"Samples(n={len(self)}, state_dim={self.state_dim}, n_actions={self.n_actions}, "
            f"absorbing={int(self.absorbing.sum())}, episodes={self.n_episodes})"
        )

    def __getitem__(self, index: Any) -> Samples:
        """A subset (slice, index array or boolean mask) as new Samples."""
        return Samples(
            self.states[index],
            self.actions[index],
            self.rewards[index],
            self.next_states[index],
            self.absorbing[index],
            None if self.episode is None else self.episode[index],
            n_actions=self.n_actions,
        )

    @classmethod
    def concatenate(cls, parts: list[Samples]) -> Samples:
        """Join several batches; episode ids are renumbered so they stay distinct."""
        if not parts:
            raise DataError("concatenate needs at least one Samples")
        offset = 0
        episodes = []
        for p in parts:
            ep = np.zeros(len(p), np.int64) if p.episode is None else p.episode - p.episode.min()
            episodes.append(ep + offset)
            offset += int(ep.max()) + 1
        return cls(
            **{k: np.concatenate([getattr(p, k) for p in parts]) for k in SAMPLE_FIELDS},
            episode=np.concatenate(episodes),
            n_actions=max(p.n_actions for p in parts),
        )

    # ------------------------------------------------------------------ file format
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write an ``.npz`` with the arrays ``states, actions, rewards, next_states,
        absorbing`` (and ``episode`` when present), atomically."""
        arrays: dict[str, NDArray[Any]] = {k: getattr(self, k) for k in SAMPLE_FIELDS}
        if self.episode is not None:
            arrays["episode"] = self.episode
        return atomic_savez(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, n_actions: int | None = None) -> Samples:
        """Read a file written by :meth:`save` (never unpickles).

        Raises
        ------
        PolicyFileError
            The file is missing, not an npz, truncated, or lacks a required array.
        DataError
            The arrays are there but do not form valid samples.
        """
        arrays = load_npz(path, "samples")
        missing = [k for k in SAMPLE_FIELDS if k not in arrays]
        if missing:
            raise PolicyFileError(
                f"samples file {path} lacks the array(s) {', '.join(missing)}; "
                f"it has {', '.join(sorted(arrays)) or 'none'}"
            )
        try:
            return cls(
                **{k: arrays[k] for k in SAMPLE_FIELDS},
                episode=arrays.get("episode"),
                n_actions=n_actions,
            )
        except DataError as exc:
            raise DataError(f"samples file {path}: {exc}") from None
