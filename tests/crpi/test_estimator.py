"""crpi.CRPI, the scikit-learn style estimator: the sklearn contract (init only stores,
clone, get_params / set_params, nothing fitted before fit), the same numbers as train(), and
every setting checked before any scaling, clustering or graph work."""

from __future__ import annotations

import copy
import dataclasses
import importlib
import inspect
import pickle
import warnings

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.utils.validation import check_is_fitted

import crpi
from crpi.subsampling import FCMSubsampler, KMeansSubsampler, Subsampler

TRAIN_MODULE = importlib.import_module("crpi.train")
FITTED = ("policy_", "basis_", "n_iter_", "converged_", "info_", "subsampler_", "n_features_in_")
NOT_DEFAULTS = {"method": "crpi-kmeans", "seed": None, "subsampler": None, "task": None}


def quiet_fit(est, samples):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        return est.fit(samples)


def quiet_train(samples, method, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        return crpi.train(samples, method, **kw)


def without_timings(info):
    return {k: v for k, v in info.items() if not (k == "seconds" or k.endswith("_s"))}


# ------------------------------------------------------------------ the sklearn contract
def test_every_setting_is_an_explicit_keyword_with_the_default_of_train():
    params = inspect.signature(crpi.CRPI).parameters
    assert all(p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) for p in params.values())
    assert set(params) == set(crpi.DEFAULTS) | set(NOT_DEFAULTS)
    for name, value in {**crpi.DEFAULTS, **NOT_DEFAULTS}.items():
        assert params[name].default == value, name
    train_params = inspect.signature(crpi.train).parameters
    for name, value in NOT_DEFAULTS.items():
        assert train_params[name].default == value, name


def test_init_only_stores_the_settings_unchanged():
    scale = [3.0, 1.0]
    sub = KMeansSubsampler(n_clusters=30, seed=1)
    est = crpi.CRPI("crpi-kmeans", n_subset=-5, scale=scale, subsampler=sub, gamma="x")
    assert vars(est) == est.get_params(deep=False)  # no other attribute is set
    assert est.scale is scale and est.subsampler is sub
    assert est.n_subset == -5 and est.gamma == "x"  # checked in fit, not here
    assert not [k for k in vars(est) if k.endswith("_")]


@pytest.mark.parametrize("name", FITTED)
def test_fitted_attributes_raise_not_fitted_before_fit(name):
    est = crpi.CRPI(n_subset=50)
    with pytest.raises(NotFittedError, match=name):
        getattr(est, name)
    assert not hasattr(est, name)
    with pytest.raises(AttributeError, match="no attribute 'n_subsets'"):
        est.n_subsets  # noqa: B018


def test_check_is_fitted_before_and_after_fit(pendulum_samples):
    est = crpi.CRPI(n_subset=50, seed=0)
    with pytest.raises(NotFittedError):
        check_is_fitted(est)
    assert quiet_fit(est, pendulum_samples) is est
    check_is_fitted(est)
    assert {k for k in vars(est) if k.endswith("_")} == set(FITTED)


def test_an_unfitted_estimator_copies_and_pickles():
    est = crpi.CRPI(n_subset=50, subsampler=KMeansSubsampler(50, seed=2))
    for other in (copy.deepcopy(est), pickle.loads(pickle.dumps(est))):
        assert other.get_params()["subsampler__n_clusters"] == 50
        assert not hasattr(other, "policy_")


def test_a_clone_fits_and_acts(pendulum_samples):
    est = clone(crpi.CRPI(n_subset=50))
    policy = quiet_fit(est, pendulum_samples).policy_
    action = policy.act(pendulum_samples.states[0])
    assert 0 <= action < pendulum_samples.n_actions
    assert est.info_.subset_size <= 50
    assert repr(crpi.CRPI(n_subset=50)) == "CRPI(n_subset=50)"


def test_a_clone_of_a_fitted_estimator_is_unfitted_with_a_fresh_subsampler(pendulum_samples):
    sub = KMeansSubsampler(n_clusters=30, seed=1)
    est = quiet_fit(crpi.CRPI(subsampler=sub, seed=1), pendulum_samples)
    assert est.subsampler_ is sub and hasattr(sub, "cluster_centers_")  # fitted in place
    twin = clone(est)
    assert not hasattr(twin, "policy_")
    assert twin.subsampler is not sub and isinstance(twin.subsampler, KMeansSubsampler)
    assert twin.subsampler.get_params() == sub.get_params()
    assert not hasattr(twin.subsampler, "cluster_centers_")
    # Fitted from scratch, the clone gives the weights of the first fit (no warm start).
    np.testing.assert_array_equal(
        quiet_fit(twin, pendulum_samples).policy_.weights, est.policy_.weights
    )


def test_get_params_deep_reaches_into_the_subsampler():
    est = crpi.CRPI("crpi-fcm", subsampler=FCMSubsampler(n_clusters=40, b=1.5))
    deep = est.get_params(deep=True)
    assert deep["subsampler__n_clusters"] == 40 and deep["subsampler__b"] == 1.5
    assert "subsampler__n_clusters" not in est.get_params(deep=False)
    assert est.set_params(subsampler__n_clusters=12, n_features=5) is est
    assert est.subsampler.n_clusters == 12 and est.n_features == 5


def test_params_round_trip():
    est = crpi.CRPI(
        "rpi-trajectory", delta=0.3, gamma=0.9, scale=[3.0, 1.0], constant=False, task="t"
    )
    other = crpi.CRPI().set_params(**est.get_params(deep=False))
    assert other.get_params() == est.get_params()
    assert crpi.CRPI(**est.get_params()).get_params() == est.get_params()
    with pytest.raises(ValueError, match="n_subsets"):
        est.set_params(n_subsets=3)


# ------------------------------------------------------------------ the numbers of train()
@pytest.mark.parametrize("method", list(crpi.METHODS))
def test_fit_equals_train_bit_for_bit(pendulum_samples, method):
    est = quiet_fit(crpi.CRPI(method, seed=3), pendulum_samples)
    policy, info = quiet_train(pendulum_samples, method, seed=3)
    np.testing.assert_array_equal(est.policy_.weights, policy.weights)
    states = pendulum_samples.states
    np.testing.assert_array_equal(est.basis_.transform(states), policy.basis.transform(states))
    assert est.policy_.params == policy.params and est.policy_.method == method
    got = est.info_.as_dict()
    assert list(got) == list(info)  # the same keys, in the same order
    assert without_timings(got) == without_timings(info)
    assert est.policy_.training == got
    assert est.basis_ is est.policy_.basis
    assert est.n_iter_ == info["lspi_iterations"] and est.converged_ == info["converged"]
    assert (est.subsampler_ is None) == (crpi.METHODS[method] is None)


def test_fit_equals_train_with_overrides_and_a_warm_started_subsampler(pendulum_samples):
    kw = {"n_subset": 40, "n_neighbors": 9, "n_features": 12, "scale": [3.0, 1.0], "task": "x"}
    sub_a, sub_b = KMeansSubsampler(40, seed=5), KMeansSubsampler(40, seed=5)
    est = crpi.CRPI(seed=5, subsampler=sub_a, **kw)
    for _ in range(2):  # the second fit warm-starts, in both
        quiet_fit(est, pendulum_samples)
        policy, _ = quiet_train(pendulum_samples, "crpi-kmeans", seed=5, subsampler=sub_b, **kw)
        np.testing.assert_array_equal(est.policy_.weights, policy.weights)
        assert est.policy_.task == policy.task == "x"
    assert sub_a.warm_started_ and sub_b.warm_started_


def test_train_still_takes_none_as_the_default(pendulum_samples):
    a, _ = quiet_train(pendulum_samples, "rpi-random", seed=0, n_subset=None, gamma=None)
    b, _ = quiet_train(pendulum_samples, "rpi-random", seed=0)
    np.testing.assert_array_equal(a.weights, b.weights)


@pytest.mark.parametrize("entry", ["fit", "train"])
def test_lspi_warnings_are_attributed_to_the_caller(pendulum_samples, entry):
    with pytest.warns(crpi.ConvergenceWarning) as record:
        if entry == "fit":
            crpi.CRPI("rpi-random", seed=0, max_iter=1, tol=0.0).fit(pendulum_samples)
        else:
            crpi.train(pendulum_samples, "rpi-random", seed=0, max_iter=1, tol=0.0)
    assert [w.filename for w in record] == [__file__]


# ------------------------------------------------------------------ TrainInfo
def test_train_info_is_a_frozen_record_of_the_info_dict(trained_policies, tmp_path):
    for method, (policy, info) in trained_policies.items():
        record = crpi.TrainInfo.from_dict(info)
        assert record.as_dict() == info == policy.training
        assert record.subset_size == info["subset_size"]
        assert ("subsample_s" in info) == (record.subsample_s is not None)
        assert (record.subset_size is None) == (crpi.METHODS[method] is None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.seconds = 0.0
    policy, info = trained_policies["crpi-kmeans"]
    policy.save(tmp_path / "p.npz")
    assert crpi.TrainInfo.from_dict(crpi.load_policy(tmp_path / "p.npz").training).as_dict() == info
    with pytest.raises(crpi.DataError, match="lspi_iterations"):
        crpi.TrainInfo.from_dict({k: v for k, v in info.items() if k != "lspi_iterations"})


# ------------------------------------------------------------------ settings checked first
@pytest.fixture
def no_work(monkeypatch):
    """Every stage of a fit (scaling, subsampling, clustering, the graph basis, the RBF
    basis, features, LSPI) fails the test when it is reached."""

    def trap(stage):
        def fail(*args, **kwargs):
            pytest.fail(f"{stage} ran before the settings were checked")

        return fail

    monkeypatch.setattr(crpi.StateScaler, "fit", trap("scaling"))
    monkeypatch.setattr(Subsampler, "fit", trap("subsampling"))
    monkeypatch.setattr(crpi.subsampling, "KMeans", trap("K-means"))
    monkeypatch.setattr(crpi.subsampling, "_fuzzy_cmeans", trap("FCM"))
    monkeypatch.setattr(crpi.PVFBasis, "fit", trap("the graph basis"))
    monkeypatch.setattr(crpi.RBFBasis, "grid", trap("the RBF grid"))
    monkeypatch.setattr(crpi.RBFBasis, "lspi_pendulum", trap("the RBF grid"))
    monkeypatch.setattr(TRAIN_MODULE, "_features", trap("features"))
    monkeypatch.setattr(TRAIN_MODULE, "lspi", trap("LSPI"))


@pytest.mark.parametrize("method", list(crpi.METHODS))
def test_the_trap_is_live(pendulum_samples, no_work, method):
    """Good settings reach the first stage and fail there: the traps below are on the path."""
    with pytest.raises(pytest.fail.Exception, match="ran before"):
        crpi.CRPI(method).fit(pendulum_samples)


BAD = {
    "unknown-method": ("q-learning", {}, "method"),
    "n_subset-1": ("crpi-kmeans", {"n_subset": 1}, "n_subset"),
    "n_subset-float": ("crpi-fcm", {"n_subset": 2.5}, "n_subset"),
    "n_subset-bool": ("rpi-random", {"n_subset": True}, "n_subset"),
    "n_subset-none": ("crpi-kmeans", {"n_subset": None}, "n_subset"),
    "n_neighbors-0": ("crpi-kmeans", {"n_neighbors": 0}, "n_neighbors"),
    "n_features-str": ("crpi-kmeans", {"n_features": "20"}, "n_features"),
    "sigma-0": ("crpi-kmeans", {"sigma": 0.0}, "sigma"),
    "sigma-nan": ("lspi-rbf", {"sigma": float("nan")}, "sigma"),
    "sigma-str": ("crpi-kmeans", {"sigma": "wide"}, "sigma"),
    "laplacian": ("crpi-kmeans", {"laplacian": "signless"}, "laplacian"),
    "extension": ("crpi-fcm", {"extension": "linear"}, "extension"),
    "delta-0": ("rpi-trajectory", {"delta": 0.0}, "delta"),
    "gamma-1": ("crpi-kmeans", {"gamma": 1.0}, "gamma"),
    "gamma-negative": ("crpi-fcm", {"gamma": -0.1}, "gamma"),
    "gamma-str": ("lspi-rbf", {"gamma": "high"}, "gamma"),
    "ridge-negative": ("crpi-kmeans", {"ridge": -1e-3}, "ridge"),
    "max_iter-0": ("crpi-kmeans", {"max_iter": 0}, "max_iter"),
    "max_iter-float": ("rpi-random", {"max_iter": 2.0}, "max_iter"),
    "tol-negative": ("crpi-kmeans", {"tol": -1e-3}, "tol"),
    "tol-nan": ("crpi-fcm", {"tol": float("nan")}, "tol"),
    "constant-str": ("crpi-kmeans", {"constant": "no"}, "constant"),
    "add_absorbing-2": ("crpi-kmeans", {"add_absorbing": 2}, "add_absorbing"),
    "scale-name": ("crpi-kmeans", {"scale": "minmax"}, "scale"),
    "scale-dims": ("crpi-fcm", {"scale": [3.0]}, "scale"),
    "scale-zero": ("rpi-random", {"scale": [0.0, 1.0]}, "scale"),
    "scale-junk": ("crpi-kmeans", {"scale": ["a", "b"]}, "scale"),
    "rbf-rbf": ("lspi-rbf", {"rbf": "hexagonal"}, "rbf"),
    "rbf-kmeans": ("crpi-kmeans", {"rbf": "hexagonal"}, "rbf"),
    "seed-negative": ("crpi-kmeans", {"seed": -1}, "seed"),
    "seed-str": ("rpi-random", {"seed": "0"}, "seed"),
    "seed-generator": ("rpi-random", {"seed": np.random.default_rng(0)}, "seed"),
    "task": ("crpi-kmeans", {"task": 3}, "task"),
    "subsampler-name": ("crpi-kmeans", {"subsampler": "kmeans"}, "subsampler"),
    "subsampler-kind": ("crpi-fcm", {"subsampler": KMeansSubsampler(5)}, "subsampler"),
    "subsampler-rbf": ("lspi-rbf", {"subsampler": KMeansSubsampler(5)}, "subsampler"),
}


# train() takes None as the default (test_train_still_takes_none_as_the_default).
BAD_CASES = [(c, "fit") for c in BAD] + [
    (c, "train") for c, (_, params, _) in BAD.items() if None not in params.values()
]


@pytest.mark.parametrize(("case", "entry"), BAD_CASES, ids=[f"{c}-{e}" for c, e in BAD_CASES])
def test_each_bad_setting_raises_before_any_work(pendulum_samples, no_work, case, entry):
    method, params, word = BAD[case]
    with pytest.raises(crpi.DataError, match=word) as caught:
        if entry == "fit":
            crpi.CRPI(method, **params).fit(pendulum_samples)
        else:
            crpi.train(pendulum_samples, method, **params)
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, crpi.CRPIError)


def test_the_pendulum_rbf_grid_needs_2d_states_before_any_work(pendulum_samples, no_work):
    s = pendulum_samples
    pad = np.zeros((len(s), 1))
    three_d = crpi.Samples(
        np.hstack([s.states, pad]),
        s.actions,
        s.rewards,
        np.hstack([s.next_states, pad]),
        s.absorbing,
        s.episode,
        n_actions=s.n_actions,
    )
    with pytest.raises(crpi.DataError, match="2-D"):
        crpi.CRPI("lspi-rbf", rbf="lspi-pendulum").fit(three_d)
    with pytest.raises(crpi.DataError, match="scale"):  # 2 factors for 3-D states
        crpi.CRPI(scale=[3.0, 1.0]).fit(three_d)


def test_fit_needs_samples(no_work):
    with pytest.raises(crpi.DataError, match="X as a mapping needs the arrays"):
        crpi.CRPI().fit({"states": np.zeros((3, 2))})
    with pytest.raises(crpi.DataError, match=r"X must be transitions, a crpi\.Samples"):
        crpi.CRPI().fit(np.zeros((3, 2)))
