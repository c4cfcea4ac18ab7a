"""LSTDQ and LSPI against exact dynamic programming on a small chain MDP.

The chain has states 0..4 and actions LEFT/RIGHT. An action moves one step the intended way
with probability P and the other way otherwise (clipped at state 0). Moving RIGHT out of
state 4 reaches the goal: reward 1, absorbing. Bumping into the wall at state 0 pays a small
reward, so the optimal policy goes left near the wall and right near the goal.

With one-hot state features (no constant) and every (s, a) enumerated with its outcomes in
exact proportion (P = 3/4 gives 4 samples per pair: 3 intended, 1 not), LSTDQ's A and b
are exactly (a multiple of) I - gamma P_pi and R, so it must return Q^pi exactly.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import crpi
from crpi.lspi import greedy_actions, lspi, lstdq, solve_lstdq

N = 5  # non-terminal states 0..4; index N is the absorbing goal
LEFT, RIGHT = 0, 1
N_ACTIONS = 2
GAMMA = 0.9
WALL_REWARD = 0.15


def outcomes(s: int, a: int, p_success: float) -> list[tuple[int, float]]:
    """(next state, probability) pairs."""

    def move(direction: int) -> int:
        return max(s + direction, 0)  # s + 1 == N is the goal

    intended = move(+1 if a == RIGHT else -1)
    other = move(-1 if a == RIGHT else +1)
    return [(intended, p_success), (other, 1.0 - p_success)]


def reward(s: int, s_next: int) -> float:
    if s_next == N:
        return 1.0
    if s == 0 and s_next == 0:
        return WALL_REWARD
    return 0.0


def model(p_success: float) -> tuple[np.ndarray, np.ndarray]:
    """P (N, A, N+1) and expected rewards R (N, A)."""
    p = np.zeros((N, N_ACTIONS, N + 1))
    r = np.zeros((N, N_ACTIONS))
    for s in range(N):
        for a in range(N_ACTIONS):
            for s2, prob in outcomes(s, a, p_success):
                p[s, a, s2] += prob
                r[s, a] += prob * reward(s, s2)
    return p, r


def exact_q(policy: np.ndarray, p_success: float) -> np.ndarray:
    """Solve Q = R + gamma P_pi Q on the N * A state-action pairs (goal value 0)."""
    p, r = model(p_success)
    m = np.zeros((N * N_ACTIONS, N * N_ACTIONS))
    for s in range(N):
        for a in range(N_ACTIONS):
            for s2 in range(N):  # the goal contributes nothing
                m[s * N_ACTIONS + a, s2 * N_ACTIONS + policy[s2]] += p[s, a, s2]
    q = np.linalg.solve(np.eye(N * N_ACTIONS) - GAMMA * m, r.ravel())
    return q.reshape(N, N_ACTIONS)


def value_iteration(p_success: float) -> np.ndarray:
    p, r = model(p_success)
    q = np.zeros((N, N_ACTIONS))
    for _ in range(5000):
        v = np.append(q.max(axis=1), 0.0)  # goal value 0
        q_new = r + GAMMA * p @ v
        if np.abs(q_new - q).max() < 1e-14:
            break
        q = q_new
    return q_new


def chain_samples(p_success: float, repeat: int = 1):
    """Every (s, a) with its outcomes in exact proportion, ``repeat`` times over."""
    counts = {1.0: (1, 0), 0.75: (3, 1)}[p_success]
    rows = []
    for s in range(N):
        for a in range(N_ACTIONS):
            (s_int, _), (s_oth, _) = outcomes(s, a, p_success)
            rows += [(s, a, s_int)] * counts[0] + [(s, a, s_oth)] * counts[1]
    rows = rows * repeat
    s, a, s2 = (np.array(c) for c in zip(*rows, strict=True))
    eye = np.eye(N)
    phi = eye[s]
    absorbing = s2 == N
    phi_next = np.zeros((len(s2), N))
    phi_next[~absorbing] = eye[s2[~absorbing]]
    rewards = np.array([reward(i, j) for i, j in zip(s, s2, strict=True)])
    return phi, a, rewards, phi_next, absorbing, s2


P_CASES = pytest.mark.parametrize("p_success", [1.0, 0.75], ids=["deterministic", "stochastic"])
POLICIES = {
    "always-left": np.array([LEFT] * N),
    "always-right": np.array([RIGHT] * N),
    "alternating": np.array([RIGHT, LEFT, RIGHT, LEFT, RIGHT]),
}


@pytest.mark.parametrize(
    ("p_success", "repeat"),
    [(1.0, 1), (0.75, 1), (0.75, 1500)],
    ids=["deterministic", "stochastic", "stochastic-60k-rows"],
)
@pytest.mark.parametrize("policy_name", list(POLICIES))
def test_lstdq_is_exact_policy_evaluation_with_tabular_features(p_success, policy_name, repeat):
    policy = POLICIES[policy_name]
    phi, a, r, phi_next, absorbing, s2 = chain_samples(p_success, repeat)
    next_actions = np.where(absorbing, 0, policy[np.minimum(s2, N - 1)])
    a_mat, b_vec = lstdq(phi, a, r, phi_next, absorbing, next_actions, N_ACTIONS, GAMMA)
    w = solve_lstdq(a_mat, b_vec, ridge=0.0).reshape(N_ACTIONS, N)
    np.testing.assert_allclose(w.T, exact_q(policy, p_success), atol=1e-10)


@P_CASES
def test_lstdq_matrix_is_identity_minus_discounted_transitions(p_success):
    policy = POLICIES["alternating"]
    phi, a, r, phi_next, absorbing, s2 = chain_samples(p_success)
    per_pair = len(a) // (N * N_ACTIONS)
    next_actions = np.where(absorbing, 0, policy[np.minimum(s2, N - 1)])
    a_mat, b_vec = lstdq(phi, a, r, phi_next, absorbing, next_actions, N_ACTIONS, GAMMA)
    # The library's layout: index a * N + s (block a holds the state features).
    p, rr = model(p_success)
    expected = np.eye(N * N_ACTIONS)
    for s in range(N):
        for act in range(N_ACTIONS):
            for s_next in range(N):
                expected[act * N + s, policy[s_next] * N + s_next] -= GAMMA * p[s, act, s_next]
    np.testing.assert_allclose(a_mat / per_pair, expected, atol=1e-12)
    np.testing.assert_allclose(b_vec / per_pair, rr.T.ravel(), atol=1e-12)


@P_CASES
def test_lspi_finds_the_optimal_policy(p_success):
    q_star = value_iteration(p_success)
    gaps = np.abs(q_star[:, RIGHT] - q_star[:, LEFT])
    assert gaps.min() > 1e-3, "the chain must have a unique optimal action in every state"
    optimal = q_star.argmax(axis=1)
    assert set(optimal) == {LEFT, RIGHT}, "the chain should make both actions optimal somewhere"

    phi, a, r, phi_next, absorbing, _ = chain_samples(p_success)
    result = lspi(phi, a, r, phi_next, absorbing, N_ACTIONS, gamma=GAMMA, ridge=0.0, max_iter=30)
    assert result.converged
    assert result.weights.shape == (N_ACTIONS, N)
    np.testing.assert_array_equal(greedy_actions(np.eye(N), result.weights), optimal)
    np.testing.assert_allclose(result.weights.T, q_star, atol=1e-8)
    assert result.n_iter == len(result.changes)


def test_lspi_warns_when_it_hits_the_iteration_limit():
    phi, a, r, phi_next, absorbing, _ = chain_samples(0.75)
    with pytest.warns(crpi.ConvergenceWarning, match="max_iter=1"):
        result = lspi(phi, a, r, phi_next, absorbing, N_ACTIONS, gamma=GAMMA, max_iter=1)
    assert not result.converged
    assert result.n_iter == 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gamma": 1.0},
        {"gamma": -0.1},
        {"max_iter": 0},
        {"ridge": -1.0},
        {"initial_weights": np.zeros((3, N))},
    ],
    ids=["gamma-one", "gamma-negative", "max-iter-zero", "ridge-negative", "weights-shape"],
)
def test_lspi_rejects_bad_parameters(kwargs):
    phi, a, r, phi_next, absorbing, _ = chain_samples(1.0)
    with pytest.raises(crpi.DataError):
        lspi(phi, a, r, phi_next, absorbing, N_ACTIONS, **kwargs)


def test_lspi_rejects_out_of_range_actions():
    phi, a, r, phi_next, absorbing, _ = chain_samples(1.0)
    with pytest.raises(crpi.DataError, match="actions"):
        lspi(phi, a + 1, r, phi_next, absorbing, N_ACTIONS)


def test_greedy_actions_break_ties_towards_the_lowest_index():
    phi = np.array([[1.0, 0.0], [0.0, 1.0]])
    weights = np.array([[1.0, 2.0], [1.0, 3.0], [0.5, 3.0]])
    np.testing.assert_array_equal(greedy_actions(phi, weights), [0, 1])


# ------------------------------------------------------------------ chunked accumulation
def random_transitions(seed: int, n: int = 500, f: int = 6, n_actions: int = 3):
    rng = np.random.default_rng(seed)
    phi = rng.normal(size=(n, f))
    phi_next = rng.normal(size=(n, f))
    actions = rng.integers(0, n_actions, n)
    rewards = rng.normal(size=n)
    absorbing = rng.random(n) < 0.1
    next_actions = rng.integers(0, n_actions, n)
    return phi, actions, rewards, phi_next, absorbing, next_actions


def stacked_lstdq(phi, actions, rewards, phi_next, absorbing, next_actions, n_actions, gamma):
    """LSTDQ's A and b written out with the (n, n_actions F) stacked features."""
    n, f = phi.shape
    big = np.zeros((n, n_actions * f))
    big_next = np.zeros((n, n_actions * f))
    for i in range(n):
        big[i, actions[i] * f : (actions[i] + 1) * f] = phi[i]
        if not absorbing[i]:
            big_next[i, next_actions[i] * f : (next_actions[i] + 1) * f] = phi_next[i]
    return big.T @ (big - gamma * big_next), big.T @ rewards


@pytest.mark.parametrize("chunk", [1, 7, 64, 499, 10**9], ids=lambda c: f"chunk{c}")
def test_chunked_lstdq_equals_the_stacked_sums(chunk):
    phi, a, r, phi_next, absorbing, next_actions = random_transitions(0)
    a_ref, b_ref = stacked_lstdq(phi, a, r, phi_next, absorbing, next_actions, 3, GAMMA)
    a_mat, b_vec = lstdq(phi, a, r, phi_next, absorbing, next_actions, 3, GAMMA, chunk_size=chunk)
    np.testing.assert_allclose(a_mat, a_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(b_vec, b_ref, rtol=1e-9, atol=1e-9)
    # The comparison can fail: one changed sample in the last chunk moves A visibly.
    phi2 = phi.copy()
    phi2[-1] += 1.0
    a_moved, _ = lstdq(phi2, a, r, phi_next, absorbing, next_actions, 3, GAMMA, chunk_size=chunk)
    assert np.abs(a_moved - a_ref).max() > 1e-3


def test_chunked_lspi_gives_the_weights_of_one_chunk():
    phi, a, r, phi_next, absorbing, _ = random_transitions(1, n=2000)
    phi[:, -1] = phi_next[:, -1] = 1.0  # a constant feature, as crpi.train adds
    kw = {"gamma": 0.9, "ridge": 1e-6, "max_iter": 30, "tol": 1e-10}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        whole = lspi(phi, a, r, phi_next, absorbing, 3, chunk_size=10**9, **kw)
        parts = lspi(phi, a, r, phi_next, absorbing, 3, chunk_size=13, **kw)
    assert whole.n_iter == parts.n_iter
    np.testing.assert_allclose(parts.weights, whole.weights, rtol=1e-9, atol=1e-9)
    assert np.abs(whole.weights).max() > 1e-3  # not a trivial (all-zero) solution


def test_lspi_reads_its_features_without_changing_them():
    phi, a, r, phi_next, absorbing, _ = random_transitions(2)
    before = (phi.copy(), phi_next.copy())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        lspi(phi, a, r, phi_next, absorbing, 3, chunk_size=50)
    np.testing.assert_array_equal(phi, before[0])
    np.testing.assert_array_equal(phi_next, before[1])


def test_chunk_size_is_checked():
    phi, a, r, phi_next, absorbing, _ = random_transitions(3, n=20)
    with pytest.raises(crpi.DataError, match="chunk_size"):
        lspi(phi, a, r, phi_next, absorbing, 3, chunk_size=0)
