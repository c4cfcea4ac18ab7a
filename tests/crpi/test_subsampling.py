"""Subset selection: random, trajectory delta-net, K-means and FCM (with warm starts)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from sklearn.cluster import KMeans

import crpi
from crpi.fcm import fuzzy_cmeans
from crpi.subsampling import (
    SUBSAMPLERS,
    FCMSubsampler,
    KMeansSubsampler,
    RandomSubsampler,
    TrajectorySubsampler,
    make_subsampler,
)


def blobs(seed: int, n_per: int = 60) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-5, 5, size=(6, 2))
    return np.concatenate([rng.normal(loc=c, scale=0.6, size=(n_per, 2)) for c in centres])


def sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


# ---------------------------------------------------------------------------- random
@pytest.mark.parametrize("n_subset", [1, 17, 199], ids=lambda k: f"k{k}")
def test_random_subset_is_distinct_sorted_and_reproducible(n_subset):
    x = np.random.default_rng(0).normal(size=(200, 3))
    idx = RandomSubsampler(n_subset, seed=42).fit(x).subset_indices_
    assert idx.shape == (n_subset,)
    assert idx.dtype == np.int64
    assert len(np.unique(idx)) == n_subset
    assert idx.min() >= 0 and idx.max() < 200
    assert np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(RandomSubsampler(n_subset, seed=42).fit(x).subset_indices_, idx)


def test_random_subset_depends_on_the_seed():
    x = np.random.default_rng(0).normal(size=(200, 3))
    subsets = {tuple(RandomSubsampler(20, seed=s).fit(x).subset_indices_) for s in range(5)}
    assert len(subsets) == 5


def test_random_subset_larger_than_the_data_takes_everything():
    x = np.random.default_rng(0).normal(size=(12, 2))
    np.testing.assert_array_equal(
        RandomSubsampler(50, seed=0).fit(x).subset_indices_, np.arange(12)
    )


# ---------------------------------------------------------------------------- trajectory
points = st.integers(1, 60).flatmap(
    lambda n: st.integers(1, 3).flatmap(
        lambda d: arrays(np.float64, (n, d), elements=st.floats(-5, 5, allow_subnormal=False))
    )
)


@settings(max_examples=80, deadline=None)
@given(x=points, delta=st.floats(0.05, 4.0))
def test_trajectory_subset_is_a_greedy_delta_net_in_sample_order(x, delta):
    kept = TrajectorySubsampler(delta, max_subset=10_000).fit(x).subset_indices_
    assert kept[0] == 0, "the first sample is always kept"
    assert np.all(np.diff(kept) > 0), "kept samples are distinct, in sample order"
    d2 = sq_dist(x, x)
    slack = 1e-9 * delta**2  # only to absorb rounding exactly at the boundary
    # Kept samples are pairwise more than delta apart.
    between = d2[np.ix_(kept, kept)] + np.diag(np.full(len(kept), np.inf))
    assert np.all(between > delta**2 - slack)
    # Every sample is within delta of a kept sample that comes no later than it.
    for j in range(len(x)):
        earlier = kept[kept <= j]
        assert np.min(d2[j, earlier]) <= delta**2 + slack, f"sample {j} is not covered"


def test_trajectory_respects_max_subset():
    x = np.arange(50.0)[:, None]  # points 1 apart: with delta 0.5 all would be kept
    kept = TrajectorySubsampler(0.5, max_subset=7).fit(x).subset_indices_
    np.testing.assert_array_equal(kept, np.arange(7))


def test_trajectory_rejects_a_non_positive_delta():
    with pytest.raises(crpi.DataError, match="delta"):
        TrajectorySubsampler(0.0).fit(np.zeros((3, 2)))


# ---------------------------------------------------------------------------- factory
@pytest.mark.parametrize("name", ["kmeans", "fcm", "random", "trajectory"])
def test_make_subsampler_builds_each_registered_kind(name):
    sub = make_subsampler(name)
    assert isinstance(sub, SUBSAMPLERS[name])
    assert sub.name == name


def test_make_subsampler_with_an_unknown_name_raises_data_error():
    with pytest.raises(crpi.DataError, match="spectral"):
        make_subsampler("spectral")


def test_make_subsampler_with_bad_parameters_raises_data_error():
    with pytest.raises(crpi.DataError, match="kmeans"):
        make_subsampler("kmeans", n_clusterz=3)


# ---------------------------------------------------------------------------- clustering
CLUSTERING = {
    "kmeans": lambda k, **kw: KMeansSubsampler(n_clusters=k, seed=0, **kw),
    "fcm": lambda k, **kw: FCMSubsampler(n_clusters=k, seed=0, tol=1e-6, **kw),
}


def fit_quietly(sub, x):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        return sub.fit(x)


@pytest.mark.parametrize("kind", list(CLUSTERING))
@pytest.mark.parametrize("seed", [0, 1], ids=lambda s: f"seed{s}")
def test_subset_is_the_distinct_samples_nearest_the_centres(kind, seed):
    x = blobs(seed)
    sub = fit_quietly(CLUSTERING[kind](12), x)
    idx = sub.subset_indices_
    centres = sub.cluster_centers_
    assert centres.shape == (12, 2)
    assert len(np.unique(idx)) == len(idx) and 1 <= len(idx) <= 12
    nearest = np.argmin(sq_dist(centres, x), axis=1)  # the sample nearest each centre
    assert set(idx.tolist()) == set(nearest.tolist())
    # Duplicates are dropped keeping the first centre's: same order as the centres.
    _, first = np.unique(nearest, return_index=True)
    np.testing.assert_array_equal(idx, nearest[np.sort(first)])


@pytest.mark.parametrize("kind", list(CLUSTERING))
def test_refit_on_the_same_data_warm_starts_and_stays_put(kind):
    x = blobs(3)
    sub = fit_quietly(CLUSTERING[kind](8), x)
    assert sub.warm_started_ is False
    first_centres, first_iters = sub.cluster_centers_.copy(), sub.n_iter_
    fit_quietly(sub, x)
    assert sub.warm_started_ is True
    assert sub.n_iter_ <= 2 < first_iters
    np.testing.assert_allclose(sub.cluster_centers_, first_centres, atol=1e-5)


@pytest.mark.parametrize("kind", list(CLUSTERING))
def test_cold_refit_does_not_warm_start(kind):
    x = blobs(3)
    sub = fit_quietly(CLUSTERING[kind](8, warm_start=False), x)
    first_centres, first_iters = sub.cluster_centers_.copy(), sub.n_iter_
    fit_quietly(sub, x)
    assert sub.warm_started_ is False
    assert sub.n_iter_ == first_iters
    np.testing.assert_array_equal(sub.cluster_centers_, first_centres)


def test_kmeans_warm_start_on_grown_data_starts_from_the_previous_centres():
    x = blobs(4)
    grown = np.vstack([x, np.random.default_rng(9).normal(scale=3.0, size=(120, 2))])
    sub = KMeansSubsampler(n_clusters=8, seed=0).fit(x)
    previous = sub.cluster_centers_.copy()
    sub.fit(grown)
    assert sub.warm_started_ is True
    ref = KMeans(n_clusters=8, init=previous, n_init=1, max_iter=300, tol=1e-4, random_state=0).fit(
        grown
    )
    np.testing.assert_allclose(sub.cluster_centers_, ref.cluster_centers_, atol=1e-12)
    assert sub.n_iter_ == ref.n_iter_


def test_fcm_warm_start_on_grown_data_starts_from_the_previous_centres():
    x = blobs(4)
    grown = np.vstack([x, np.random.default_rng(9).normal(scale=3.0, size=(120, 2))])
    sub = FCMSubsampler(n_clusters=8, seed=0, tol=1e-6).fit(x)
    previous = sub.cluster_centers_.copy()
    fit_quietly(sub, grown)
    assert sub.warm_started_ is True
    ref = fuzzy_cmeans(grown, 8, tol=1e-6, init_centers=previous)
    np.testing.assert_allclose(sub.cluster_centers_, ref.centers, atol=1e-12)
    assert sub.n_iter_ == ref.n_iter


@pytest.mark.parametrize("kind", list(CLUSTERING))
def test_no_warm_start_when_the_dimension_changes(kind):
    x = blobs(5)
    sub = fit_quietly(CLUSTERING[kind](6), x)
    x3 = np.hstack([x, x[:, :1]])
    fit_quietly(sub, x3)
    assert sub.warm_started_ is False
    assert sub.cluster_centers_.shape == (6, 3)


def test_kmeans_with_more_clusters_than_samples_raises_data_error():
    with pytest.raises(crpi.DataError, match="n_clusters"):
        KMeansSubsampler(n_clusters=10).fit(np.zeros((5, 2)))


# ---------------------------------------------------------------------------- large-N paths
def greedy_net(x: np.ndarray, delta: float, cap: int) -> list[int]:
    """RPI's delta-net written as the plain definition: sample i is kept when no kept
    sample before it lies within delta."""
    kept: list[int] = []
    for i in range(len(x)):
        if len(kept) == cap:
            break
        if not kept or np.min(sq_dist(x[i : i + 1], x[kept])) > delta * delta:
            kept.append(i)
    return kept


@pytest.mark.parametrize("chunk", [1, 7, 100, 16384], ids=lambda c: f"chunk{c}")
@pytest.mark.parametrize("cap", [15, 5000], ids=lambda c: f"cap{c}")
def test_chunked_trajectory_net_is_the_greedy_net_of_the_whole_sequence(chunk, cap):
    x = np.cumsum(np.random.default_rng(7).normal(0, 0.2, (1500, 3)), axis=0)
    ref = greedy_net(x, 0.4, cap)
    kept = TrajectorySubsampler(0.4, max_subset=cap, chunk_size=chunk).fit(x).subset_indices_
    assert len(ref) > 10
    np.testing.assert_array_equal(kept, ref)


def test_fcm_fits_a_seeded_random_subset_above_the_limit():
    x = blobs(3, n_per=100)  # 600 samples
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        big = FCMSubsampler(6, seed=4, subsample_above=250).fit(x)
        rng = np.random.default_rng(4)
        pick = np.sort(rng.choice(len(x), size=250, replace=False))
        ref = fuzzy_cmeans(x[pick], 6, tol=1e-4, seed=rng)
        whole = FCMSubsampler(6, seed=4, subsample_above=None).fit(x)
        default = FCMSubsampler(6, seed=4).fit(x)  # 600 samples: under the default limit
    assert big.fit_size_ == 250 and whole.fit_size_ == default.fit_size_ == 600
    np.testing.assert_allclose(big.cluster_centers_, ref.centers, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(default.cluster_centers_, whole.cluster_centers_)
    # The subset's centres are other centres (the comparison above can fail), yet near.
    assert np.abs(big.cluster_centers_ - whole.cluster_centers_).max() > 1e-6
    # Graph vertices are still samples of the whole data, the nearest to each centre.
    assert big.subset_indices_.max() < len(x)


def test_fcm_subsample_limit_is_checked():
    with pytest.raises(crpi.DataError, match="subsample_above"):
        FCMSubsampler(6, subsample_above=3).fit(blobs(0))


# ---------------------------------------------------------------- warm start across frames
def grown_data() -> tuple[np.ndarray, np.ndarray]:
    """A data set and a grown one whose mean and spread differ a lot from the first."""
    x = blobs(4)
    extra = np.random.default_rng(9).normal(loc=[6.0, -4.0], scale=[5.0, 0.5], size=(200, 2))
    return x, np.vstack([x, extra])


def map_frame(centres, old: crpi.StateScaler, new: crpi.StateScaler) -> np.ndarray:
    """Centres in ``old``'s scaled units, written in ``new``'s (through raw units)."""
    raw = centres / old.scale_ + old.offset_
    return (raw - new.offset_) * new.scale_


@pytest.mark.parametrize("kind", list(CLUSTERING))
def test_warm_start_maps_the_previous_centres_into_the_new_frame(kind, cluster_inits):
    """The centres of a fit on states scaled by one scaler are the start of the next fit,
    on states scaled by another, after being moved into the new scaled units."""
    x, grown = grown_data()
    s1 = crpi.StateScaler("std").fit(x)
    s2 = crpi.StateScaler("std").fit(grown)
    sub = CLUSTERING[kind](8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        sub.fit(s1.transform(x), scaler=s1)
        previous = sub.cluster_centers_.copy()
        sub.fit(s2.transform(grown), scaler=s2)
    expected = map_frame(previous, s1, s2)
    # Without the mapping the start would be ``previous``: far from the expected one.
    assert np.abs(expected - previous).max() > 0.5
    assert sub.warm_started_ is True
    np.testing.assert_allclose(sub.init_centers_, expected, rtol=0, atol=1e-12)
    # What the solver was really started from (first fit: a cold start).
    assert len(cluster_inits) == 2
    assert cluster_inits[0] is None or isinstance(cluster_inits[0], str)
    np.testing.assert_allclose(cluster_inits[1], expected, rtol=0, atol=1e-12)
    # The frame of the new centres is recorded, so the raw centres are known.
    np.testing.assert_array_equal(sub.centers_scale_, s2.scale_)
    np.testing.assert_allclose(
        sub.raw_centers(), sub.cluster_centers_ / s2.scale_ + s2.offset_, atol=1e-12
    )


@pytest.mark.parametrize("kind", list(CLUSTERING))
def test_a_fit_without_a_scaler_is_in_raw_units(kind, cluster_inits):
    """Raw states after scaled ones: the start is the previous centres in raw units."""
    x, grown = grown_data()
    s1 = crpi.StateScaler("std").fit(x)
    sub = CLUSTERING[kind](8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        sub.fit(s1.transform(x), scaler=s1)
        previous = sub.cluster_centers_.copy()
        sub.fit(grown)
        np.testing.assert_allclose(sub.init_centers_, previous / s1.scale_ + s1.offset_, atol=1e-12)
        again = sub.cluster_centers_.copy()
        sub.fit(grown)  # raw to raw: the centres as they are
    np.testing.assert_array_equal(sub.init_centers_, again)
    np.testing.assert_array_equal(cluster_inits[2], again)


@pytest.mark.parametrize("name", list(SUBSAMPLERS))
def test_subsamplers_clone_and_set_params_like_scikit_learn(name):
    from sklearn.base import clone

    sub = make_subsampler(name)
    first = next(iter(sub.get_params(deep=True)))
    twin = clone(sub)
    assert type(twin) is type(sub) and twin is not sub
    assert twin.get_params(deep=False) == sub.get_params(deep=True)
    value = 0.25 if name == "trajectory" else 7
    assert twin.set_params(**{first: value}) is twin
    assert getattr(twin, first) == value and getattr(sub, first) != value
    with pytest.raises(crpi.DataError, match="Invalid parameter 'n_clusterz'"):
        twin.set_params(n_clusterz=3)


def test_a_clone_is_unfitted():
    from sklearn.base import clone

    sub = KMeansSubsampler(n_clusters=5, seed=0).fit(blobs(1))
    twin = clone(sub)
    assert not hasattr(twin, "cluster_centers_")
    assert twin.get_params() == sub.get_params()
    twin.fit(blobs(1))
    assert twin.warm_started_ is False
