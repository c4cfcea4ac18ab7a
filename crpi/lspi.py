"""LSTDQ and LSPI (Lagoudakis & Parr 2003) on block-stacked state-action features.

For a state feature vector phi(s) of length F, the state-action feature is
Phi(s, a) = e_a (x) phi(s), length n_actions * F: the state features placed in block a.
Q(s, a) = Phi(s, a) . w = phi(s) . w_a, with the weights viewed as (n_actions, F).

LSTDQ solves  A w = b  with
    A = sum_i Phi(s_i, a_i) [Phi(s_i, a_i) - gamma Phi(s'_i, pi(s'_i))]^T + ridge I
    b = sum_i Phi(s_i, a_i) r_i
and Phi(s'_i, .) = 0 where s'_i is absorbing. The policy-independent part of A and b is
computed once per LSPI run (see ``_LSTDQSystem``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crpi._threads import one_blas_thread
from crpi._validation import positive_float, positive_int
from crpi.errors import ConvergenceWarning, DataError

__all__ = ["LSPIResult", "greedy_actions", "lspi", "lstdq", "solve_lstdq"]


def greedy_actions(phi: NDArray[np.float64], weights: NDArray[np.float64]) -> NDArray[np.int64]:
    """argmax_a phi(s) . w_a for each row; ties go to the lowest action index."""
    # A contiguous (F, n_actions) right operand: BLAS is much slower on the transposed view.
    q = phi @ np.ascontiguousarray(weights.T)
    return np.asarray(np.argmax(q, axis=1), dtype=np.int64)


# Rows per chunk of the LSTDQ sums: a gathered (chunk, F) block of 65,536 x 64 floats is 32 MB,
# so the working memory stays small beside the features whatever the number of samples.
DEFAULT_CHUNK = 65536


def _grouped(keys: NDArray[np.int64], n_groups: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """A stable order that sorts ``keys`` (values in [0, n_groups], n_groups meaning "skip")
    and the start of each group in it (n_groups + 2 offsets)."""
    small = keys.astype(np.uint8 if n_groups < 255 else np.int64)
    order = np.argsort(small, kind="stable")  # a radix sort for 8-bit keys
    counts = np.bincount(small, minlength=n_groups + 1)
    starts = np.zeros(n_groups + 2, dtype=np.intp)
    np.cumsum(counts, out=starts[1:])
    return order, starts


class _LSTDQSystem:
    """LSTDQ's sums split into the part that never changes and the part that does.

    With block-stacked features, A's block (a, a') is

        A[a, a'] = [a = a'] sum_{i: a_i = a} phi_i phi_i^T
                   - gamma sum_{i: a_i = a, pi(s'_i) = a', s'_i live} phi_i phi'_i^T

    and b's block a is sum_{i: a_i = a} phi_i r_i. The first term and b do not depend on
    the policy, so they are computed once; each policy-iteration step only adds the
    n_actions^2 small products of the second term. Both are accumulated ``chunk_size`` rows
    at a time: the rows of a chunk are sorted by their group (a, a') and each group's
    contiguous block goes through one matrix product. Nothing of size n is copied: the
    (n, n_actions * F) stacked matrix is never formed, and the features are only read.
    """

    def __init__(
        self,
        phi: NDArray[np.float64],
        actions: NDArray[np.int64],
        rewards: NDArray[np.float64],
        phi_next: NDArray[np.float64],
        absorbing: NDArray[np.bool_],
        n_actions: int,
        chunk_size: int = DEFAULT_CHUNK,
    ) -> None:
        n, f = phi.shape
        if phi_next.shape != (n, f):
            raise DataError(f"phi_next must have shape {(n, f)}, got {phi_next.shape}")
        cs = positive_int("chunk_size", chunk_size)
        self.n_actions, self.f = n_actions, f
        self.phi, self.phi_next = phi, phi_next
        self.actions = actions
        self.absorbing = np.asarray(absorbing, dtype=bool)
        self.chunks = [(s, min(s + cs, n)) for s in range(0, n, cs)]
        p = n_actions * f
        self.a0 = np.zeros((p, p))
        self.b = np.zeros(p)
        for s, e in self.chunks:
            order, starts = _grouped(actions[s:e], n_actions)
            pc = phi[s:e][order]
            rc = rewards[s:e][order]
            for a in range(n_actions):
                lo, hi = starts[a], starts[a + 1]
                if hi > lo:
                    blk = slice(a * f, (a + 1) * f)
                    self.a0[blk, blk] += pc[lo:hi].T @ pc[lo:hi]
                    self.b[blk] += pc[lo:hi].T @ rc[lo:hi]

    def greedy(self, weights: NDArray[np.float64]) -> NDArray[np.int64]:
        """The greedy action in every next state, chunk by chunk (0 where absorbing)."""
        out = np.empty(self.phi.shape[0], dtype=np.int64)
        for s, e in self.chunks:
            out[s:e] = greedy_actions(self.phi_next[s:e], weights)
        out[self.absorbing] = 0  # irrelevant: absorbing next-state features are zero
        return out

    def matrix(self, next_actions: NDArray[np.int64], gamma: float) -> NDArray[np.float64]:
        a_mat = self.a0.copy()
        f, n_act = self.f, self.n_actions
        n_groups = n_act * n_act
        for s, e in self.chunks:
            # Group (a, a') = a * n_actions + a'; absorbing rows go to the skipped group,
            # since their next-state features are zero.
            keys = self.actions[s:e] * n_act + next_actions[s:e]
            keys[self.absorbing[s:e]] = n_groups
            order, starts = _grouped(keys, n_groups)
            live = order[: starts[n_groups]]
            pc = self.phi[s:e][live]
            qc = self.phi_next[s:e][live]
            for g in range(n_groups):
                lo, hi = starts[g], starts[g + 1]
                if hi > lo:
                    a, a2 = divmod(g, n_act)
                    a_mat[a * f : (a + 1) * f, a2 * f : (a2 + 1) * f] -= gamma * (
                        pc[lo:hi].T @ qc[lo:hi]
                    )
        return a_mat


def lstdq(
    phi: NDArray[np.float64],
    actions: NDArray[np.int64],
    rewards: NDArray[np.float64],
    phi_next: NDArray[np.float64],
    absorbing: NDArray[np.bool_],
    next_actions: NDArray[np.int64],
    n_actions: int,
    gamma: float,
    *,
    chunk_size: int = DEFAULT_CHUNK,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """LSTDQ's A (p, p) and b (p,), p = n_actions * F, for the policy ``next_actions``
    (the action taken in each next state), summed ``chunk_size`` samples at a time."""
    with _one_blas_thread():
        system = _LSTDQSystem(
            np.asarray(phi, np.float64),
            np.asarray(actions, np.int64),
            np.asarray(rewards, np.float64),
            np.asarray(phi_next, np.float64),
            absorbing,
            n_actions,
            chunk_size,
        )
        return system.matrix(np.asarray(next_actions, np.int64), gamma), system.b.copy()


def solve_lstdq(
    a_mat: NDArray[np.float64], b_vec: NDArray[np.float64], ridge: float
) -> NDArray[np.float64]:
    """Solve (A + ridge I) w = b; when that matrix is rank-deficient, take the least-squares
    minimum-norm solution instead (as mushroom-rl does)."""
    m = a_mat + ridge * np.eye(a_mat.shape[0])
    if np.linalg.matrix_rank(m) == m.shape[0]:
        try:
            return np.asarray(np.linalg.solve(m, b_vec))
        except np.linalg.LinAlgError:
            pass
    return np.asarray(np.linalg.lstsq(m, b_vec, rcond=None)[0])


@dataclass
class LSPIResult:
    """``weights`` (n_actions, F); ``changes`` holds ||w(j+1) - w(j)|| per iteration."""

    weights: NDArray[np.float64]
    n_iter: int
    converged: bool
    changes: list[float] = field(default_factory=list)


def lspi(
    phi: NDArray[np.float64],
    actions: NDArray[np.int64],
    rewards: NDArray[np.float64],
    phi_next: NDArray[np.float64],
    absorbing: NDArray[np.bool_],
    n_actions: int,
    *,
    gamma: float = 0.95,
    ridge: float = 1e-6,
    max_iter: int = 20,
    tol: float = 1e-5,
    initial_weights: NDArray[np.float64] | None = None,
    chunk_size: int = DEFAULT_CHUNK,
) -> LSPIResult:
    """Least-squares policy iteration on precomputed state features.

    Parameters
    ----------
    phi, phi_next : arrays of shape (n, F)
        Features of the states and next states (a constant column, if any, included).
    actions : array of shape (n,)
    rewards : array of shape (n,)
    absorbing : array of shape (n,)
    n_actions : int
    gamma : float, default 0.95
        The discount, in [0, 1).
    ridge : float, default 1e-6
        Added to A's diagonal (Tikhonov regularisation).
    max_iter : int, default 20
        The policy-iteration limit; reaching it warns with :class:`ConvergenceWarning`.
    tol : float, default 1e-5
        Converged when the weight change ||w(j+1) - w(j)|| <= tol, or when the greedy
        policy on the next states repeats (the next LSTDQ would give the same weights).
    initial_weights : array of shape (n_actions, F), optional
        The first policy; zero weights (always action 0) by default.
    chunk_size : int, default 65536
        LSTDQ's sums and the greedy policy are computed this many samples at a time, so
        the working memory beyond ``phi`` and ``phi_next`` (which are only read, never
        copied) stays bounded; the result does not depend on it beyond rounding.
    """
    phi = np.asarray(phi, dtype=np.float64)
    phi_next = np.asarray(phi_next, dtype=np.float64)
    n, f = phi.shape
    n_act = positive_int("n_actions", n_actions)
    gamma = positive_float("gamma", gamma, allow_zero=True)
    if gamma >= 1.0:
        raise DataError(f"gamma must be in [0, 1), got {gamma}")
    ridge = positive_float("ridge", ridge, allow_zero=True)
    max_iter = positive_int("max_iter", max_iter)
    tol = positive_float("tol", tol, allow_zero=True)
    acts = np.asarray(actions, dtype=np.int64)
    if acts.shape != (n,) or acts.min() < 0 or acts.max() >= n_act:
        raise DataError(f"actions must be {n} integers in [0, {n_act})")
    w = np.zeros((n_act, f)) if initial_weights is None else np.array(initial_weights, float)
    if w.shape != (n_act, f):
        raise DataError(f"initial_weights must have shape {(n_act, f)}, got {w.shape}")
    rew = np.asarray(rewards, dtype=np.float64)
    absb = np.asarray(absorbing, dtype=bool)
    with _one_blas_thread():
        return _lspi_loop(
            phi_next, n_act, f, gamma, ridge, max_iter, tol, w, absb, acts, rew, phi, chunk_size
        )


def _one_blas_thread() -> Any:
    """LSTDQ's products are many and mid-sized ((chunk, F) by (chunk, F)): a second BLAS
    thread gains little on them, and on a loaded machine OpenBLAS's threads wait on each
    other (measured here: a 3,300 x 82 product 80x slower with 2 threads than with 1 on a
    shared 2-core box). So LSPI runs them on one thread; the results do not change."""
    return one_blas_thread()


def _lspi_loop(
    phi_next: NDArray[np.float64],
    n_act: int,
    f: int,
    gamma: float,
    ridge: float,
    max_iter: int,
    tol: float,
    w: NDArray[np.float64],
    absb: NDArray[np.bool_],
    acts: NDArray[np.int64],
    rew: NDArray[np.float64],
    phi: NDArray[np.float64],
    chunk_size: int,
) -> LSPIResult:
    system = _LSTDQSystem(phi, acts, rew, phi_next, absb, n_act, chunk_size)
    changes: list[float] = []
    converged = False
    prev_policy: NDArray[np.int64] | None = None
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007 (n_iter is reported after the loop)
        policy = system.greedy(w)
        if prev_policy is not None and np.array_equal(policy, prev_policy):
            changes.append(0.0)
            converged = True
            break
        w_new = solve_lstdq(system.matrix(policy, gamma), system.b, ridge).reshape(n_act, f)
        change = float(np.linalg.norm(w_new - w))
        changes.append(change)
        w = w_new
        prev_policy = policy
        if change <= tol:
            converged = True
            break
    if not converged:
        warnings.warn(
            f"LSPI stopped at max_iter={max_iter} with a weight change of {changes[-1]:.3g} "
            f"> tol={tol}; the policy may oscillate. Raise max_iter, or add samples",
            ConvergenceWarning,
            stacklevel=2,
        )
    return LSPIResult(weights=w, n_iter=n_iter, converged=converged, changes=changes)
