"""scikit-learn's own conformance suite on crpi.CRPI: ``check_estimator`` runs every check of
the installed scikit-learn; the ones that do not apply to an estimator of transitions are
declared, each with its reason, and each of those must fail for that reason (a check that
starts passing, or fails otherwise, fails this test). What those checks ask of an estimator
is then shown on transitions, by the tests below the suite."""

from __future__ import annotations

import pickle
import warnings
from typing import Any

import numpy as np
import pytest
import sklearn
from scipy import sparse
from sklearn.base import clone
from sklearn.utils.estimator_checks import check_estimator

import crpi

if tuple(int(p) for p in sklearn.__version__.split(".")[:2]) < (1, 6):  # pragma: no cover
    pytest.skip(
        f"check_estimator's expected_failed_checks needs scikit-learn >= 1.6, "
        f"this is {sklearn.__version__}",
        allow_module_level=True,
    )

#: The checks fit X = a bare numeric matrix (random floats, iris, blobs). CRPI's X is
#: transitions: no column of such a matrix is an action, a reward or a next state, so fit
#: refuses it with the DataError that says so, and the check cannot get past its first fit.
BARE_ARRAY = (
    "fits a bare numeric matrix; CRPI's X is transitions (crpi.Samples, or a mapping of its "
    "arrays), so fit refuses the matrix with DataError: {what}"
)
#: The checks that ask for scikit-learn's check_array wording about a bad matrix. CRPI
#: refuses every bare matrix before looking inside it; a bad value inside transitions is
#: refused by crpi.Samples with its own message (tests/crpi/test_samples.py).
WORDING = (
    "asks for check_array's wording about a bad matrix ({what}); CRPI refuses any bare "
    "matrix first, with the DataError that X must be transitions, and crpi.Samples words "
    "the same bad values in transitions its own way (tests/crpi/test_samples.py)"
)
SHOWN = "what it asks of a fit is shown on transitions by {test}"

EXPECTED_FAILED: dict[str, str] = {
    "check_fit_score_takes_y": BARE_ARRAY.format(
        what="fit(X, y=None) takes y (" + SHOWN.format(test="test_fit_takes_y_and_ignores_it")
    )
    + ")",
    "check_estimators_overwrite_params": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_changes_no_parameter")
    ),
    "check_dont_overwrite_parameters": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_changes_no_parameter")
    ),
    "check_estimators_fit_returns_self": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_returns_self_with_n_features_in")
    ),
    "check_readonly_memmap_input": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_on_read_only_memmapped_transitions")
    ),
    "check_n_features_in_after_fitting": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_returns_self_with_n_features_in")
    ),
    "check_n_features_in": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_returns_self_with_n_features_in")
    ),
    "check_positive_only_tag_during_fit": BARE_ARRAY.format(
        what="iris, centred; negative states are fitted in every pendulum test"
    ),
    "check_estimators_dtypes": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_takes_integer_and_float32_states")
    ),
    "check_dtype_object": BARE_ARRAY.format(
        what="an object matrix; crpi.Samples refuses object, string and complex arrays"
    ),
    "check_pipeline_consistency": BARE_ARRAY.format(
        what="CRPI has no predict, transform or score for a pipeline to call"
    ),
    "check_estimators_pickle": BARE_ARRAY.format(
        what=SHOWN.format(test="test_a_fitted_estimator_pickles_and_acts_the_same")
    ),
    "check_f_contiguous_array_estimator": BARE_ARRAY.format(
        what=SHOWN.format(test="test_fit_takes_fortran_ordered_states")
    ),
    "check_methods_sample_order_invariance": BARE_ARRAY.format(
        what="CRPI has no predict or transform; the policy acts on one state at a time"
    ),
    "check_methods_subset_invariance": BARE_ARRAY.format(
        what="CRPI has no predict or transform; the policy acts on one state at a time"
    ),
    "check_dict_unchanged": BARE_ARRAY.format(
        what="CRPI has no predict or transform whose call could change it"
    ),
    "check_fit_idempotent": BARE_ARRAY.format(what=SHOWN.format(test="test_fit_is_idempotent")),
    "check_fit_check_is_fitted": BARE_ARRAY.format(
        what="tests/crpi/test_estimator.py::test_check_is_fitted_before_and_after_fit shows it"
    ),
    "check_fit2d_predict1d": BARE_ARRAY.format(what="CRPI has no predict or transform"),
    "check_complex_data": WORDING.format(what="'Complex data not supported'"),
    "check_estimators_empty_data_messages": WORDING.format(
        what="'0 feature(s) (shape=(12, 0))'; the empty matrix is refused with a ValueError"
    ),
    "check_estimators_nan_inf": WORDING.format(what="'NaN' or 'inf'"),
    "check_fit2d_1sample": WORDING.format(what="'1 sample'"),
    "check_fit2d_1feature": WORDING.format(what="'1 feature(s)'"),
}

#: Skips scikit-learn makes itself, with the reason it gives.
SKIPPED = {"check_array_api_input": "SCIPY_ARRAY_API"}


def _chain(exc: BaseException | None) -> list[BaseException]:
    out = []
    while exc is not None and len(out) < 10:
        out.append(exc)
        exc = exc.__cause__ or exc.__context__
    return out


def test_check_estimator_passes_every_check_that_applies() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = check_estimator(
            crpi.CRPI(), expected_failed_checks=EXPECTED_FAILED, on_fail=None, on_skip=None
        )
    by_name: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by_name.setdefault(r["check_name"], []).append(r)
    failed = {n: str(r["exception"])[:200] for n, rs in by_name.items() for r in rs
              if r["status"] == "failed"}  # fmt: skip
    assert not failed, failed
    stale = sorted(set(EXPECTED_FAILED) - set(by_name))
    assert not stale, f"declared but not run by scikit-learn {sklearn.__version__}: {stale}"
    for name in EXPECTED_FAILED:
        for r in by_name[name]:
            assert r["status"] == "xfail", f"{name} now {r['status']}: drop it from the list"
            # It fails for the reason declared: fit refused the bare matrix.
            refusals = [
                e for e in _chain(r["exception"])
                if isinstance(e, crpi.DataError) and "X must be transitions" in str(e)
            ]  # fmt: skip
            assert refusals, (name, _chain(r["exception"]))
    for name, rs in by_name.items():
        for r in rs:
            if r["status"] == "skipped":
                assert name in SKIPPED and SKIPPED[name] in str(r["exception"]), (name, r)
    passed = {n for n, rs in by_name.items() if all(r["status"] == "passed" for r in rs)}
    # The checks of the parameters, clone, repr, tags, the unfitted state, 1-D and sparse X.
    assert {
        "check_estimator_cloneable",
        "check_no_attributes_set_in_init",
        "check_estimators_unfitted",
        "check_get_params_invariance",
        "check_set_params",
        "check_parameters_default_constructible",
        "check_fit1d",
        "check_estimator_sparse_matrix",
    } <= passed, sorted(passed)


# ------------------------------------------------- what the declared checks ask, on transitions
def _fit(est: crpi.CRPI, X: Any, y: Any = None) -> crpi.CRPI:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        return est.fit(X, y)


def _arrays(s: crpi.Samples) -> dict[str, np.ndarray]:
    return {
        "states": s.states,
        "actions": s.actions,
        "rewards": s.rewards,
        "next_states": s.next_states,
        "absorbing": s.absorbing,
    }


def test_fit_takes_y_and_ignores_it(pendulum_samples: crpi.Samples) -> None:
    a = _fit(crpi.CRPI(n_subset=30, seed=0), pendulum_samples)
    b = _fit(crpi.CRPI(n_subset=30, seed=0), X=pendulum_samples, y=None)
    c = _fit(crpi.CRPI(n_subset=30, seed=0), pendulum_samples, np.zeros(len(pendulum_samples)))
    assert np.array_equal(a.policy_.weights, b.policy_.weights)
    assert np.array_equal(a.policy_.weights, c.policy_.weights)


def test_fit_takes_a_mapping_of_the_arrays(pendulum_samples: crpi.Samples, tmp_path) -> None:
    pendulum_samples.save(tmp_path / "s.npz")
    a = _fit(crpi.CRPI(n_subset=30, seed=0), pendulum_samples)
    with np.load(tmp_path / "s.npz") as npz:
        b = _fit(crpi.CRPI(n_subset=30, seed=0), npz)
    assert np.array_equal(a.policy_.weights, b.policy_.weights)
    with pytest.raises(crpi.DataError, match="lacks rewards"):
        crpi.CRPI().fit({"states": pendulum_samples.states, "actions": pendulum_samples.actions,
                         "next_states": pendulum_samples.states, "absorbing": []})  # fmt: skip


@pytest.mark.parametrize(
    ("X", "what"),
    [
        (np.zeros((10, 3)), "an array of dtype float64 and shape (10, 3)"),
        (sparse.csr_matrix(np.eye(4)), "a scipy sparse matrix of dtype float64 and shape (4, 4)"),
        (sparse.dok_matrix(np.eye(2)), "a scipy sparse matrix"),
        ([[0.0, 1.0]], "list"),
    ],
    ids=["array", "csr", "dok", "list"],
)
def test_fit_refuses_a_bare_matrix_saying_what_arrived(X: Any, what: str) -> None:
    with pytest.raises(crpi.DataError, match="X must be transitions") as info:
        crpi.CRPI().fit(X)
    assert what in str(info.value)
    assert isinstance(info.value, ValueError)


def test_fit_changes_no_parameter(pendulum_samples: crpi.Samples) -> None:
    """check_estimators_overwrite_params and check_dont_overwrite_parameters, on
    transitions: fit adds only attributes that end in ``_`` and changes no parameter."""
    from joblib import hash as jhash

    est = crpi.CRPI(n_subset=30, seed=0, scale=[1.0, 2.0])
    before = {k: jhash(v) for k, v in est.get_params(deep=False).items()}
    names = set(vars(est))
    _fit(est, pendulum_samples)
    assert {k: jhash(v) for k, v in est.get_params(deep=False).items()} == before
    added = set(vars(est)) - names
    assert added and all(k.endswith("_") and not k.startswith("_") for k in added), added


def test_fit_returns_self_with_n_features_in(pendulum_samples: crpi.Samples) -> None:
    est = crpi.CRPI(n_subset=30, seed=0)
    assert _fit(est, pendulum_samples) is est
    assert est.n_features_in_ == pendulum_samples.state_dim == 2


def test_fit_on_read_only_memmapped_transitions(pendulum_samples, tmp_path) -> None:
    arrays = {}
    for name, arr in _arrays(pendulum_samples).items():
        path = tmp_path / f"{name}.npy"
        np.save(path, arr)
        arrays[name] = np.load(path, mmap_mode="r")
        assert not arrays[name].flags.writeable
    a = _fit(crpi.CRPI(n_subset=30, seed=0), pendulum_samples)
    b = _fit(crpi.CRPI(n_subset=30, seed=0), crpi.Samples(**arrays))
    assert np.array_equal(a.policy_.weights, b.policy_.weights)


def test_fit_takes_integer_and_float32_states(pendulum_samples: crpi.Samples) -> None:
    d = _arrays(pendulum_samples)
    for dtype in (np.float32, np.int64):
        states = (d["states"] * 100).astype(dtype)
        s = crpi.Samples(
            **{**d, "states": states, "next_states": (d["next_states"] * 100).astype(dtype)}
        )
        est = _fit(crpi.CRPI(n_subset=30, seed=0), s)
        assert np.all(np.isfinite(est.policy_.weights))


def test_fit_takes_fortran_ordered_states(pendulum_samples: crpi.Samples) -> None:
    d = _arrays(pendulum_samples)
    f = crpi.Samples(**{**d, "states": np.asfortranarray(d["states"]),
                        "next_states": np.asfortranarray(d["next_states"])})  # fmt: skip
    a = _fit(crpi.CRPI(n_subset=30, seed=0), pendulum_samples)
    b = _fit(crpi.CRPI(n_subset=30, seed=0), f)
    assert np.array_equal(a.policy_.weights, b.policy_.weights)


def test_fit_is_idempotent(pendulum_samples: crpi.Samples) -> None:
    est = crpi.CRPI(n_subset=30, seed=0)
    first = _fit(est, pendulum_samples).policy_.weights.copy()
    again = _fit(est, pendulum_samples).policy_.weights
    assert np.array_equal(first, again)
    assert np.array_equal(first, _fit(clone(est), pendulum_samples).policy_.weights)


def test_a_fitted_estimator_pickles_and_acts_the_same(pendulum_samples: crpi.Samples) -> None:
    est = _fit(crpi.CRPI(n_subset=30, seed=0), pendulum_samples)
    back = pickle.loads(pickle.dumps(est))
    states = pendulum_samples.states[:50]
    assert [est.policy_.act(s) for s in states] == [back.policy_.act(s) for s in states]
    assert np.array_equal(est.policy_.weights, back.policy_.weights)
