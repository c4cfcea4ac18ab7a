"""crpi.train: the info it returns, its parameter checks, and a learning check."""

from __future__ import annotations

import importlib
import json
import warnings

import numpy as np
import pytest

import crpi
from crpi.subsampling import FCMSubsampler, KMeansSubsampler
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
