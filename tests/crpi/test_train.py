"""crpi.train: the info it returns, its parameter checks, and a learning check."""

from __future__ import annotations

import importlib
import json
import warnings
from collections.abc import Mapping
from typing import ClassVar

import numpy as np
import pytest

import crpi
from crpi.subsampling import SUBSAMPLERS, FCMSubsampler, KMeansSubsampler, Subsampler
from firmware_sim.plants.pendulum import balance_steps, collect_random_episodes


@pytest.mark.parametrize("method", list(crpi.METHODS))
def test_train_returns_a_policy_and_json_safe_info(trained_policies, pendulum_samples, method):
    policy, info = trained_policies[method]
    json.dumps(info)
    for key in (
        "method",
        "samples",
        "subset_size",
        "features",
        "lspi_iterations",
        "converged",
        "seconds",
    ):
        assert key in info
    assert info["method"] == method and policy.method == method
    assert info["samples"] == len(pendulum_samples)
    assert 1 <= info["lspi_iterations"] <= crpi.DEFAULTS["max_iter"]
    assert policy.n_actions == pendulum_samples.n_actions
    assert policy.weights.shape == (3, info["features"])
    if crpi.METHODS[method] is None:
        assert info["subset_size"] is None
        assert info["features"] == 9 + 1  # a 3 x 3 RBF grid plus the constant
    else:
        assert 2 <= info["subset_size"] <= len(pendulum_samples)
        assert info["features"] == min(crpi.DEFAULTS["n_features"], info["subset_size"]) + 1
    assert np.all(np.isfinite(policy.weights))


def test_without_constant_the_features_are_the_basis_alone(pendulum_samples):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        policy, info = crpi.train(
            pendulum_samples, "rpi-random", seed=0, constant=False, n_features=8
        )
    assert info["features"] == 8
    assert policy.constant is False


def test_seed_makes_training_reproducible(pendulum_samples):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        a, _ = crpi.train(pendulum_samples, "crpi-kmeans", seed=3)
        b, _ = crpi.train(pendulum_samples, "crpi-kmeans", seed=3)
    np.testing.assert_array_equal(a.weights, b.weights)


def test_a_reused_subsampler_warm_starts(pendulum_samples):
    sub = KMeansSubsampler(n_clusters=50, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        crpi.train(pendulum_samples, "crpi-kmeans", subsampler=sub)
        assert sub.warm_started_ is False
        crpi.train(pendulum_samples, "crpi-kmeans", subsampler=sub)
    assert sub.warm_started_ is True


@pytest.mark.parametrize(
    ("method", "make"),
    [
        ("crpi-kmeans", lambda: KMeansSubsampler(n_clusters=40, seed=0)),
        ("crpi-fcm", lambda: FCMSubsampler(n_clusters=40, seed=0)),
    ],
    ids=["kmeans", "fcm"],
)
def test_warm_start_on_grown_data_starts_in_the_new_scaled_frame(method, make, cluster_inits):
    """train() refits the std scaler on each call: the centres found on 20 episodes start the
    fit on 100 episodes after being moved from the first call's scaled units to the second's."""
    small = crpi.Samples(**collect_random_episodes(20, np.random.default_rng(4)))
    grown = crpi.Samples(**collect_random_episodes(100, np.random.default_rng(4)))
    sub = make()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        first, _ = crpi.train(small, method, subsampler=sub)
        previous = sub.cluster_centers_.copy()
        second, _ = crpi.train(grown, method, subsampler=sub)
    s1, s2 = first.basis.scaler, second.basis.scaler
    expected = (previous / s1.scale_ + s1.offset_ - s2.offset_) * s2.scale_
    # The two frames differ enough that starting from the unmapped centres is caught.
    assert np.abs(expected - previous).max() > 1e-3
    assert sub.warm_started_ is True
    assert len(cluster_inits) == 2
    np.testing.assert_allclose(cluster_inits[1], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sub.init_centers_, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("method", "kwargs", "word"),
    [
        ("q-learning", {}, "method"),
        ("crpi-kmeans", {"n_neighbours": 5}, "n_neighbours"),
        ("crpi-kmeans", {"n_subset": 1}, "n_subset"),
        ("crpi-kmeans", {"laplacian": "signless"}, "laplacian"),
        ("crpi-kmeans", {"extension": "linear"}, "extension"),
        ("lspi-rbf", {"rbf": "hexagonal"}, "rbf"),
        ("crpi-fcm", {"subsampler": KMeansSubsampler(5)}, "subsampler"),
    ],
    ids=[
        "unknown-method",
        "unknown-parameter",
        "subset-of-one",
        "bad-laplacian",
        "bad-extension",
        "bad-rbf",
        "mismatched-subsampler",
    ],
)
def test_bad_training_arguments_raise_data_error(pendulum_samples, method, kwargs, word):
    with pytest.raises(crpi.DataError, match=word):
        crpi.train(pendulum_samples, method, **kwargs)


def test_train_needs_samples():
    with pytest.raises(crpi.DataError, match="Samples"):
        crpi.train({"states": np.zeros((3, 2))}, "crpi-kmeans")


@pytest.mark.slow
def test_crpi_kmeans_learns_to_balance_the_pendulum():
    """CRPI with the default settings, from 100 random episodes, balances the LSPI pendulum
    for 3000 steps (5 minutes) in at least 4 of 5 independent runs."""
    successes = 0
    for seed in range(5):
        rng = np.random.default_rng(seed)
        samples = crpi.Samples(**collect_random_episodes(100, rng))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", crpi.ConvergenceWarning)
            policy, _ = crpi.train(samples, "crpi-kmeans", seed=seed)
        steps = balance_steps([policy.act], np.random.default_rng(1000 + seed), max_steps=3000)
        successes += int(steps[0] == 3000)
    assert successes >= 4


# ------------------------------------------------------------------ the chunked large-N path
TRAIN_MODULE = importlib.import_module("crpi.train")


def quiet_train(samples, method, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        return crpi.train(samples, method, seed=0, **kw)


@pytest.mark.parametrize("method", list(crpi.METHODS))
def test_training_in_tiny_chunks_gives_the_policy_of_one_chunk(
    trained_policies, pendulum_samples, method, monkeypatch
):
    ref, _ = trained_policies[method]
    monkeypatch.setattr(TRAIN_MODULE, "CHUNK", 7)
    tiny, info = quiet_train(pendulum_samples, method)
    assert info["lspi_iterations"] == ref.training["lspi_iterations"]
    np.testing.assert_allclose(tiny.weights, ref.weights, rtol=1e-9, atol=1e-9)


def test_the_chunk_comparison_can_fail(trained_policies, pendulum_samples, monkeypatch):
    """The same tiny-chunk training on samples with one reward changed gives other weights,
    so the equality above is not vacuous."""
    ref, _ = trained_policies["rpi-random"]
    s = pendulum_samples
    rewards = s.rewards.copy()
    rewards[-1] += 1.0
    moved = crpi.Samples(
        s.states, s.actions, rewards, s.next_states, s.absorbing, s.episode, n_actions=s.n_actions
    )
    monkeypatch.setattr(TRAIN_MODULE, "CHUNK", 7)
    other, _ = quiet_train(moved, "rpi-random")
    assert np.abs(other.weights - ref.weights).max() > 1e-6


def test_features_copy_successor_rows_and_zero_absorbing_ones(trained_policies, pendulum_samples):
    policy, _ = trained_policies["crpi-kmeans"]
    s = pendulum_samples
    successors = np.all(s.next_states[:-1] == s.states[1:], axis=1)
    assert successors.sum() > len(s) // 2  # the copying path is exercised
    phi, phi_next = TRAIN_MODULE._features(policy.basis, s, True, chunk=5)
    f = policy.basis.n_features
    np.testing.assert_allclose(phi[:, :f], policy.basis.transform(s.states), rtol=0, atol=1e-12)
    live = ~s.absorbing
    direct = policy.basis.transform(s.next_states)
    np.testing.assert_allclose(phi_next[live, :f], direct[live], rtol=0, atol=1e-12)
    assert np.all(phi_next[s.absorbing, :f] == 0.0) and s.absorbing.any()
    assert np.all(phi[:, f] == 1.0) and np.all(phi_next[:, f] == 1.0)


# ------------------------------------------------------------------ wiring: train by hand
def by_hand(
    samples,
    method="crpi-kmeans",
    *,
    seed=0,
    cluster_scaled=True,
    absorbing=True,
    **overrides,
):
    """train()'s result computed from the parts: the std scaler, the same subsampler with the
    same seed, PVFBasis.fit on the subset, features with zero next features at absorbing
    transitions, and crpi.lspi.lspi with the absorbing flags. ``cluster_scaled=False``
    clusters the raw states instead; ``absorbing=False`` treats no transition as absorbing."""
    from crpi import PVFBasis, StateScaler
    from crpi.lspi import lspi
    from crpi.subsampling import FCMSubsampler, KMeansSubsampler

    p = {**crpi.DEFAULTS, **overrides}
    scaler = StateScaler(p["scale"]).fit(samples.states)
    z = scaler.transform(samples.states)
    make = {"crpi-kmeans": KMeansSubsampler, "crpi-fcm": FCMSubsampler}[method]
    sub = make(n_clusters=p["n_subset"], seed=seed).fit(z if cluster_scaled else samples.states)
    subset = samples.states[sub.subset_indices_]
    basis = PVFBasis.fit(
        subset,
        scaler=scaler,
        n_neighbors=p["n_neighbors"],
        n_features=min(p["n_features"], len(subset)),
        laplacian=p["laplacian"],
        extension=p["extension"],
        sigma=p["sigma"],
    )
    ones = np.ones((len(samples), 1))
    phi = np.hstack([basis.transform(samples.states), ones])
    phi_next = np.hstack([basis.transform(samples.next_states), ones])
    flags = samples.absorbing if absorbing else np.zeros(len(samples), dtype=bool)
    phi_next[flags] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        result = lspi(
            phi,
            samples.actions,
            samples.rewards,
            phi_next,
            flags,
            samples.n_actions,
            gamma=p["gamma"],
            ridge=p["ridge"],
            max_iter=p["max_iter"],
            tol=p["tol"],
        )
    return result.weights, sub.subset_indices_


@pytest.mark.parametrize("method", ["crpi-kmeans", "crpi-fcm"])
def test_train_weights_equal_the_pipeline_computed_by_hand(pendulum_samples, method):
    """The data end in falls: train() must hand LSPI the absorbing flags (its next-state rows
    keep the constant 1 there, so dropping the flags changes the weights)."""
    assert pendulum_samples.absorbing.sum() >= 20
    policy, _ = quiet_train(pendulum_samples, method)
    weights, _ = by_hand(pendulum_samples, method)
    np.testing.assert_allclose(policy.weights, weights, rtol=0, atol=1e-9)


@pytest.mark.parametrize("method", ["crpi-kmeans", "crpi-fcm"])
def test_the_by_hand_comparison_sees_scaling_and_absorbing_flags(pendulum_samples, method):
    """On these data clustering the raw states, or ignoring the absorbing transitions, gives
    other weights: the equality above would catch either mistake in train()."""
    policy, _ = quiet_train(pendulum_samples, method)
    _, subset = by_hand(pendulum_samples, method)
    raw, raw_subset = by_hand(pendulum_samples, method, cluster_scaled=False)
    assert not np.array_equal(np.sort(subset), np.sort(raw_subset))
    assert np.abs(raw - policy.weights).max() > 1e-3
    no_absorbing, _ = by_hand(pendulum_samples, method, absorbing=False)
    assert np.abs(no_absorbing - policy.weights).max() > 1e-3


# ------------------------------------------------------------------ wiring: every override
@pytest.fixture
def lspi_calls(monkeypatch):
    """The keyword arguments of every call train() makes to lspi."""
    calls = []
    real = TRAIN_MODULE.lspi

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(TRAIN_MODULE, "lspi", spy)
    return calls


def _scaled(policy, states):
    return policy.basis.scaler.transform(np.asarray(states, dtype=float))


def _is_vertex_set(policy, states):
    v = policy.basis.kernel.vertices
    z = _scaled(policy, states)
    d2 = ((z[:, None, :] - v[None, :, :]) ** 2).sum(-1)
    return bool(np.all(d2.min(axis=1) <= 1e-20))


def _check_combinatorial(policy, samples):
    b = policy.basis
    w = b.kernel.weights()
    lap = np.diag(w.sum(axis=1)) - w
    assert b.laplacian == "combinatorial"
    np.testing.assert_allclose(lap @ b.eigenvectors, b.eigenvectors * b.eigenvalues, atol=1e-8)


def _check_delta(policy, samples):
    from crpi.subsampling import TrajectorySubsampler

    z = _scaled(policy, samples.states)
    idx = TrajectorySubsampler(0.5).fit(z).subset_indices_
    np.testing.assert_array_equal(policy.basis.kernel.vertices, z[idx])


def _check_add_absorbing(policy, samples):
    assert _is_vertex_set(policy, samples.next_states[samples.absorbing])


def _check_rbf(policy, samples):
    grid = [[a, b] for a in (-np.pi / 4, 0.0, np.pi / 4) for b in (-1.0, 0.0, 1.0)]
    np.testing.assert_array_equal(policy.basis.centers, grid)
    np.testing.assert_array_equal(policy.basis.scaler.scale_, [1.0, 1.0])


# (method, overrides, check(policy, info, lspi kwargs, samples)): each check must hold with
# the override and fail with the defaults.
OVERRIDES = {
    "n_subset-random": (
        "rpi-random",
        {"n_subset": 37},
        lambda p, i, c, s: p.basis.n_vertices == 37,
    ),
    "n_subset-kmeans": (
        "crpi-kmeans",
        {"n_subset": 30},
        lambda p, i, c, s: 2 <= p.basis.n_vertices <= 30 and p.params["n_subset"] == 30,
    ),
    "n_neighbors": ("crpi-kmeans", {"n_neighbors": 7}, lambda p, i, c, s: p.basis.kernel.k == 7),
    "n_features": (
        "crpi-kmeans",
        {"n_features": 7},
        lambda p, i, c, s: p.basis.n_features == 7 and p.weights.shape == (3, 8),
    ),
    "sigma": ("crpi-kmeans", {"sigma": 0.7}, lambda p, i, c, s: p.basis.kernel.sigma == 0.7),
    "laplacian": (
        "crpi-kmeans",
        {"laplacian": "combinatorial"},
        lambda p, i, c, s: _check_combinatorial(p, s) is None,
    ),
    "extension": (
        "crpi-kmeans",
        {"extension": "nystrom"},
        lambda p, i, c, s: p.basis.extension == "nystrom",
    ),
    "gamma": ("crpi-kmeans", {"gamma": 0.5}, lambda p, i, c, s: c[0]["gamma"] == 0.5),
    "ridge": ("crpi-kmeans", {"ridge": 0.5}, lambda p, i, c, s: c[0]["ridge"] == 0.5),
    "max_iter": (
        "crpi-kmeans",
        {"max_iter": 2},
        lambda p, i, c, s: c[0]["max_iter"] == 2 and i["lspi_iterations"] <= 2,
    ),
    "tol": (
        "crpi-kmeans",
        {"tol": 1e9},
        lambda p, i, c, s: c[0]["tol"] == 1e9 and i["lspi_iterations"] == 1 and i["converged"],
    ),
    "scale-none": (
        "crpi-kmeans",
        {"scale": "none"},
        lambda p, i, c, s: (
            np.array_equal(p.basis.scaler.scale_, [1, 1])
            and np.array_equal(p.basis.scaler.offset_, [0, 0])
        ),
    ),
    "scale-factors": (
        "crpi-kmeans",
        {"scale": [3.0, 1.0]},
        lambda p, i, c, s: np.array_equal(p.basis.scaler.scale_, [3.0, 1.0]),
    ),
    "delta": ("rpi-trajectory", {"delta": 0.5}, lambda p, i, c, s: _check_delta(p, s) is None),
    "constant": (
        "crpi-kmeans",
        {"constant": False},
        lambda p, i, c, s: p.constant is False and p.weights.shape == (3, 20),
    ),
    "add_absorbing": (
        "crpi-kmeans",
        {"add_absorbing": True},
        lambda p, i, c, s: _check_add_absorbing(p, s) is None,
    ),
    "rbf": ("lspi-rbf", {"rbf": "lspi-pendulum"}, lambda p, i, c, s: _check_rbf(p, s) is None),
}


def test_every_default_has_an_override_case():
    keys = {k for _, overrides, _ in OVERRIDES.values() for k in overrides}
    assert keys == set(crpi.DEFAULTS)


@pytest.mark.parametrize("case", list(OVERRIDES))
def test_each_override_reaches_the_basis_or_lspi(pendulum_samples, lspi_calls, case):
    method, overrides, check = OVERRIDES[case]

    def holds(policy, info):
        try:
            return bool(check(policy, info, lspi_calls[-1:], pendulum_samples))
        except AssertionError:
            return False

    default, d_info = quiet_train(pendulum_samples, method)
    assert not holds(default, d_info), "the check must fail with the defaults"
    policy, info = quiet_train(pendulum_samples, method, **overrides)
    assert holds(policy, info)
    for key, value in overrides.items():
        if key in policy.params:
            assert policy.params[key] == value


# ------------------------------------------------------------------ sigma
def test_sigma_default_is_the_median_rule_and_recorded_as_none(trained_policies):
    policy, _ = trained_policies["crpi-kmeans"]
    v = policy.basis.kernel.vertices
    d2 = ((v[:, None, :] - v[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    knn = np.sort(d2, axis=1)[:, : policy.basis.kernel.k]
    assert policy.basis.kernel.sigma == pytest.approx(float(np.median(knn)), rel=1e-9)
    assert policy.params["sigma"] is None


def test_a_given_sigma_is_the_kernel_width_and_survives_a_save(pendulum_samples, tmp_path):
    policy, _ = quiet_train(pendulum_samples, "crpi-kmeans", sigma=0.7)
    assert policy.basis.kernel.sigma == 0.7 and policy.params["sigma"] == 0.7
    policy.save(tmp_path / "p.npz")
    loaded = crpi.load_policy(tmp_path / "p.npz")
    assert loaded.basis.kernel.sigma == 0.7 and loaded.params["sigma"] == 0.7


@pytest.mark.parametrize("method", ["crpi-kmeans", "lspi-rbf"])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "wide"])
def test_sigma_must_be_a_positive_number(pendulum_samples, bad, method):
    """Checked up front, also for a method that has no graph."""
    with pytest.raises(crpi.DataError, match="sigma"):
        crpi.train(pendulum_samples, method, sigma=bad)


# ------------------------------------------------------------------ references
def test_knn_features_away_from_the_vertices_are_the_brute_force_average(trained_policies):
    """The trained basis's k-NN extension: over all vertices, the k nearest, Gaussian weights
    exp(-d^2 / sigma), normalised, times the eigenvector values."""
    policy, _ = trained_policies["crpi-kmeans"]
    basis = policy.basis
    assert basis.extension == "knn"
    v, sigma, k = basis.kernel.vertices, basis.kernel.sigma, crpi.DEFAULTS["n_neighbors"]
    q = np.random.default_rng(6).uniform([-0.8, -3.0], [0.8, 3.0], size=(300, 2))
    z = basis.scaler.transform(q)
    expected = np.empty((len(q), basis.n_features))
    for i, zi in enumerate(z):
        d2 = ((v - zi) ** 2).sum(axis=1)
        near = np.argsort(d2)[:k]
        g = np.exp(-d2[near] / sigma)
        expected[i] = (g / g.sum()) @ basis.eigenvectors[near]
        assert d2.min() > 1e-8  # away from the vertices
    np.testing.assert_allclose(basis.transform(q), expected, rtol=1e-10, atol=1e-12)
    one = np.array([basis.features_one(r) for r in z])
    np.testing.assert_allclose(one, expected, rtol=1e-10, atol=1e-12)
    q_expected = np.hstack([expected, np.ones((len(q), 1))]) @ policy.weights.T
    np.testing.assert_allclose(policy.q_values(q), q_expected, rtol=1e-9, atol=1e-10)


def test_lstdq_ridge_is_a_direct_solve_of_a_plus_ridge_i(pendulum_samples):
    """One LSPI iteration from zero weights (every next action 0) with ridge 5 is
    w = (A + 5 I)^-1 b, A and b built from explicitly stacked state-action features."""
    s = pendulum_samples
    ridge, gamma = 5.0, crpi.DEFAULTS["gamma"]
    policy, info = quiet_train(s, "rpi-random", ridge=ridge, max_iter=1)
    assert info["lspi_iterations"] == 1
    f = policy.basis.n_features + 1
    phi = np.hstack([policy.basis.transform(s.states), np.ones((len(s), 1))])
    phi_next = np.hstack([policy.basis.transform(s.next_states), np.ones((len(s), 1))])
    phi_next[s.absorbing] = 0.0
    n_act = s.n_actions
    stacked = np.zeros((len(s), n_act * f))
    stacked_next = np.zeros((len(s), n_act * f))
    for i, a in enumerate(s.actions):
        stacked[i, a * f : (a + 1) * f] = phi[i]
        stacked_next[i, :f] = phi_next[i]  # the greedy action of zero weights is 0
    a_mat = stacked.T @ (stacked - gamma * stacked_next)
    b_vec = stacked.T @ s.rewards
    w = np.linalg.solve(a_mat + ridge * np.eye(n_act * f), b_vec).reshape(n_act, f)
    np.testing.assert_allclose(policy.weights, w, rtol=1e-9, atol=1e-10)
    # The ridge matters here: without it the solution is another one.
    w0 = np.linalg.lstsq(a_mat, b_vec, rcond=None)[0].reshape(n_act, f)
    assert np.abs(w0 - w).max() > 1e-3
    # And lstdq() itself builds the same A and b.
    from crpi.lspi import lstdq

    a2, b2 = lstdq(
        phi, s.actions, s.rewards, phi_next, s.absorbing, np.zeros(len(s), int), n_act, gamma
    )
    np.testing.assert_allclose(a2, a_mat, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(b2, b_vec, rtol=1e-10, atol=1e-9)


# -------------------------------------------------- a new method: one class, one registry line
class EveryKthSubsampler(Subsampler):
    """Every k-th sample in sample order, k the smallest step that keeps at most
    ``n_subset`` of them."""

    name = "every-kth"
    method = "rpi-every-kth"
    summary = "RPI: graph on every k-th sample"
    trainer_settings: ClassVar[Mapping[str, str]] = {"n_subset": "n_subset"}

    def __init__(self, n_subset: int = 100) -> None:
        self.n_subset = n_subset

    def _select(self, x: np.ndarray) -> np.ndarray:
        step = -(-x.shape[0] // self.n_subset)
        return np.arange(0, x.shape[0], step, dtype=np.int64)


def test_a_new_subsampler_is_a_method_with_one_class_and_one_registry_line(
    pendulum_samples, tmp_path, capsys
):
    import crpi.cli

    n = len(pendulum_samples)
    kept = np.arange(0, n, -(-n // 40))
    pendulum_samples.save(tmp_path / "samples.npz")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(SUBSAMPLERS, EveryKthSubsampler.name, EveryKthSubsampler)  # the line
        assert crpi.METHODS["rpi-every-kth"] == "every-kth"
        assert list(crpi.METHODS)[-2:] == ["rpi-every-kth", "lspi-rbf"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", crpi.ConvergenceWarning)
            est = crpi.CRPI("rpi-every-kth", n_subset=40, n_features=10).fit(pendulum_samples)
            policy, info = crpi.train(pendulum_samples, "rpi-every-kth", n_subset=40)
            code = crpi.cli.main(
                ["train", "--samples", str(tmp_path / "samples.npz"), "--method",
                 "rpi-every-kth", "--n-subset", "40", "--out", str(tmp_path / "p.npz")]
            )  # fmt: skip
        # Built from the trainer's n_subset, fitted, and the graph is on its subset.
        assert type(est.subsampler_) is EveryKthSubsampler and est.subsampler_.n_subset == 40
        np.testing.assert_array_equal(est.subsampler_.subset_indices_, kept)
        assert est.info_.subset_size == kept.size and est.policy_.weights.shape == (3, 11)
        basis = est.basis_
        np.testing.assert_allclose(
            basis.kernel.vertices, basis.scaler.transform(pendulum_samples.states[kept])
        )
        assert est.policy_.params["n_subset"] == 40 and "delta" not in est.policy_.params
        # train() and the command take it the same way.
        assert info["method"] == policy.method == "rpi-every-kth"
        assert info["subset_size"] == kept.size
        assert code == 0, capsys.readouterr().err
        assert json.loads(capsys.readouterr().out)["subset_size"] == kept.size
        saved = crpi.load_policy(tmp_path / "p.npz")
        np.testing.assert_array_equal(saved.weights, policy.weights)
        for state in pendulum_samples.states[:20]:
            assert est.policy_.act(state) in range(3)
        # --help lists it with its summary.
        with pytest.raises(SystemExit):
            crpi.cli.main(["train", "--help"])
        assert "rpi-every-kth   RPI: graph on every k-th sample" in capsys.readouterr().out
    # Unregistered, it is no method any more.
    assert "rpi-every-kth" not in crpi.METHODS
    with pytest.raises(crpi.DataError, match="method must be one of"):
        crpi.train(pendulum_samples, "rpi-every-kth")
