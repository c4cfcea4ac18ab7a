"""Fuzzy C-means: monotone objective, agreement with scikit-fuzzy, stopping rule, warnings."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import skfuzzy
from hypothesis import given, settings
from hypothesis import strategies as st

import crpi
from crpi.fcm import fuzzy_cmeans, memberships


def blobs(seed: int, per: int = 40, scale: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])
    return np.concatenate([rng.normal(loc=c, scale=scale, size=(per, 2)) for c in centres])


def objective(x: np.ndarray, u: np.ndarray, centres: np.ndarray, b: float) -> float:
    """Eq. 16, written out: sum_i sum_k u_ki^b ||x_i - v_k||^2."""
    d2 = ((x[None, :, :] - centres[:, None, :]) ** 2).sum(-1)
    return float((u**b * d2).sum())


def quiet_fcm(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        return fuzzy_cmeans(*args, **kwargs)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(10, 80),
    c=st.integers(2, 5),
    d=st.integers(1, 3),
    b=st.sampled_from([1.5, 2.0, 2.5, 3.0]),
)
def test_objective_never_increases(seed, n, c, d, b):
    x = np.random.default_rng(seed).normal(size=(n, d))
    res = quiet_fcm(x, c, b=b, tol=1e-7, max_iter=60, seed=seed)
    obj = np.asarray(res.objective)
    assert len(obj) == res.n_iter >= 1
    assert np.all(np.isfinite(obj))
    assert np.all(np.diff(obj) <= 1e-9 * np.abs(obj[:-1]) + 1e-300), obj
    # The last entry is J(u, centers), and u are the memberships of those centres.
    assert obj[-1] == pytest.approx(objective(x, res.u, res.centers, b), rel=1e-9)
    np.testing.assert_allclose(res.u, memberships(x, res.centers, b), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2], ids=lambda s: f"seed{s}")
def test_memberships_are_a_fuzzy_partition(seed):
    x = blobs(seed)
    res = quiet_fcm(x, 4, seed=seed)
    assert res.u.shape == (4, len(x)) and res.u.dtype == np.float64
    assert res.centers.shape == (4, 2) and res.centers.dtype == np.float64
    assert np.all(res.u >= 0) and np.all(res.u <= 1)
    np.testing.assert_allclose(res.u.sum(axis=0), 1.0, atol=1e-12)


SKFUZZY_CASES = {
    # id: (b, crpi max_iter, converges)
    "b2-converged": (2.0, 300, True),
    "b1.6-converged": (1.6, 300, True),
    "b2.5-converged": (2.5, 300, True),
    "b2-iteration-limit": (2.0, 4, False),
}


@pytest.mark.parametrize("case", list(SKFUZZY_CASES))
def test_matches_scikit_fuzzy_from_the_same_initial_partition(case):
    b, max_iter, converges = SKFUZZY_CASES[case]
    x = blobs(1)[:120]
    rng = np.random.default_rng(10)
    u0 = rng.random((3, len(x)))
    tol = 1e-6
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", crpi.ConvergenceWarning)
        res = fuzzy_cmeans(x, 3, b=b, tol=tol, max_iter=max_iter, init=u0)
    assert res.converged is converges
    assert any(issubclass(w.category, crpi.ConvergenceWarning) for w in caught) is not converges
    cntr, u, _, _, jm, p, _ = skfuzzy.cmeans(x.T, 3, b, tol, max_iter, init=u0.copy())
    assert res.n_iter == p
    np.testing.assert_allclose(res.centers, cntr, atol=1e-6)
    np.testing.assert_allclose(res.u, u, atol=1e-6)
    # scikit-fuzzy records J(U(j-1), v(j)), crpi J(U(j), v(j)): each half-step of the
    # alternation lowers J, so the two histories interleave, and crpi's last entry is
    # J of scikit-fuzzy's final (u, centres).
    obj, jm = np.asarray(res.objective), np.asarray(jm)
    assert obj.shape == jm.shape
    assert np.all(obj <= jm * (1 + 1e-9))
    assert np.all(jm[1:] <= obj[:-1] * (1 + 1e-9))
    assert obj[-1] == pytest.approx(objective(x, u, cntr, b), rel=1e-9)


@pytest.mark.parametrize("seed", [0, 1], ids=lambda s: f"seed{s}")
def test_reported_convergence_means_the_membership_change_is_below_tol(seed):
    """Rerunning with max_iter = n_iter - 1 gives the partition one step before the stop;
    the Frobenius change between them is what ``tol`` bounds."""
    x = np.random.default_rng(seed).normal(size=(300, 2))
    tol = 1e-4
    res = quiet_fcm(x, 10, seed=0, tol=tol, max_iter=400)
    assert res.converged and res.n_iter >= 2
    before = quiet_fcm(x, 10, seed=0, tol=tol, max_iter=res.n_iter - 1)
    change = np.linalg.norm(res.u - before.u)
    # The stopping test was taken on the same quantity, so any excess is rounding only.
    assert change < tol * (1 + 1e-6), f"stopped with ||U(j) - U(j-1)|| = {change:.3g} > tol={tol}"


def test_warns_and_reports_non_convergence_when_max_iter_is_tiny():
    x = blobs(0)
    with pytest.warns(crpi.ConvergenceWarning, match="max_iter=2"):
        res = fuzzy_cmeans(x, 4, seed=0, max_iter=2)
    assert not res.converged
    assert res.n_iter == 2 and len(res.objective) == 2


def test_seed_makes_the_result_reproducible():
    x = blobs(0)
    a = quiet_fcm(x, 4, seed=5, max_iter=20)
    b = quiet_fcm(x, 4, seed=5, max_iter=20)
    c = quiet_fcm(x, 4, seed=6, max_iter=20)
    np.testing.assert_array_equal(a.centers, b.centers)
    assert a.objective == b.objective
    assert a.objective[0] != c.objective[0]


def test_warm_start_from_converged_centres_stops_at_once():
    x = blobs(2)
    first = fuzzy_cmeans(x, 4, seed=0, tol=1e-6)
    again = fuzzy_cmeans(x, 4, init_centers=first.centers, tol=1e-6)
    assert again.converged and again.n_iter <= 2
    np.testing.assert_allclose(again.centers, first.centers, atol=1e-5)


BAD_ARGS = {
    "more-clusters-than-points": ({"n_clusters": 200}, "n_clusters"),
    "b-equal-one": ({"b": 1.0}, "b"),
    "tol-zero": ({"tol": 0.0}, "tol"),
    "max-iter-zero": ({"max_iter": 0}, "max_iter"),
    "init-wrong-shape": ({"init": np.ones((4, 3))}, "init"),
    "init-negative": ({"init": -np.ones((4, 160))}, "init"),
    "init-and-init-centers": (
        {"init": np.ones((4, 160)), "init_centers": np.zeros((4, 2))},
        "init",
    ),
    "init-centers-wrong-rows": ({"init_centers": np.zeros((3, 2))}, "init_centers"),
}


@pytest.mark.parametrize("case", list(BAD_ARGS))
def test_bad_arguments_raise_data_error(case):
    kwargs, word = BAD_ARGS[case]
    params = {"n_clusters": 4, **kwargs}
    with pytest.raises(crpi.DataError, match=word):
        fuzzy_cmeans(blobs(0), params.pop("n_clusters"), **params)


# ------------------------------------------------------------------ bounded memory path
def test_random_start_replayed_in_blocks_equals_the_partition_drawn_whole():
    """U(0) is drawn block by block and drawn again for the first change; both must be the
    partition one call rng.random((N, c)) gives (several blocks: c = 50 -> 1310 rows)."""
    x = np.random.default_rng(3).normal(size=(4000, 2))
    drawn = np.random.default_rng(5).random((4000, 50)).T
    a = quiet_fcm(x, 50, seed=5, max_iter=15)
    b = quiet_fcm(x, 50, init=drawn, max_iter=15)
    assert a.n_iter == b.n_iter == 15
    np.testing.assert_allclose(a.centers, b.centers, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.objective, b.objective, rtol=1e-9)
    # The comparison can fail: another draw gives other centres.
    c = quiet_fcm(x, 50, seed=6, max_iter=15)
    assert np.abs(c.centers - a.centers).max() > 1e-3


def test_the_centres_only_path_equals_the_full_one():
    from crpi.fcm import _fuzzy_cmeans

    x = np.random.default_rng(4).normal(size=(3000, 3))
    full = quiet_fcm(x, 30, seed=1, max_iter=40)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        lean = _fuzzy_cmeans(
            x,
            30,
            b=2.0,
            tol=1e-5,
            max_iter=40,
            init=None,
            init_centers=None,
            seed=1,
            keep_u=False,
        )
    assert lean.u.shape == (30, 0) and full.u.shape == (30, 3000)
    np.testing.assert_array_equal(lean.centers, full.centers)
    # The (c, N) partition written block by block is the memberships of the final centres.
    np.testing.assert_allclose(full.u, memberships(x, full.centers), rtol=1e-12, atol=1e-15)
