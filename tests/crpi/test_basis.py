"""Proto-value functions and their out-of-sample extensions; LSPI's RBF basis."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import crpi
from crpi import PVFBasis, RBFBasis, StateScaler

LAPLACIANS = ["normalized", "random-walk", "combinatorial"]
EXTENSIONS = ["nystrom", "knn"]


def subset_states(seed: int = 0, n: int = 60) -> np.ndarray:
    """Raw 2-D states whose dimensions have very different scales (angle, rate)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, size=(n, 2)) * np.array([0.5, 4.0])


def fit_basis(extension: str, laplacian: str, seed: int = 0) -> tuple[PVFBasis, np.ndarray]:
    x = subset_states(seed)
    scaler = StateScaler("std").fit(x)
    basis = PVFBasis.fit(
        x, scaler=scaler, n_neighbors=8, n_features=6, laplacian=laplacian, extension=extension
    )
    return basis, x


@pytest.mark.parametrize("laplacian", LAPLACIANS)
@pytest.mark.parametrize("extension", EXTENSIONS)
@pytest.mark.parametrize("seed", [0, 1], ids=["seed0", "seed1"])
def test_extension_reproduces_eigenvectors_on_the_vertices(extension, laplacian, seed):
    basis, x = fit_basis(extension, laplacian, seed)
    np.testing.assert_allclose(basis.transform(x), basis.eigenvectors, atol=1e-8)


# ------------------------------------------------- the combinatorial Nystrom denominator
def combinatorial_basis(seed: int, n_features: int = 20) -> tuple[PVFBasis, np.ndarray]:
    """With 20 of 60 eigenvectors the largest eigenvalues exceed some vertices' degrees."""
    x = subset_states(seed)
    scaler = StateScaler("std").fit(x)
    basis = PVFBasis.fit(
        x,
        scaler=scaler,
        n_neighbors=8,
        n_features=n_features,
        laplacian="combinatorial",
        extension="nystrom",
    )
    return basis, x


@pytest.mark.parametrize("seed", [0, 1], ids=["seed0", "seed1"])
def test_combinatorial_nystrom_is_exact_on_vertices_whose_degree_is_below_lambda(seed):
    """phi(y) = sum_z w(y,z) phi(z) / (d(y) - lambda) is the eigenvector equation, whatever
    the sign of d(y) - lambda: every vertex gets its eigenvector's values, also those with
    d(y) < lambda, from the batch path and from the one-state path, without a warning."""
    basis, x = combinatorial_basis(seed)
    below = basis.degrees[:, None] < basis.eigenvalues[None, :]
    # The case is there, and it matters: those entries are not near zero.
    assert below.sum() >= 5
    assert np.abs(basis.eigenvectors[below]).max() > 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("error", crpi.SingularExtensionWarning)
        batch = basis.transform(x)
        one = np.array([basis.features_one(z) for z in basis.scaler.transform(x)])
    np.testing.assert_allclose(batch, basis.eigenvectors, rtol=0, atol=1e-9)
    np.testing.assert_allclose(one, basis.eigenvectors, rtol=0, atol=1e-9)
    # And continuous there: 1e-9 away from each vertex, (nearly) the same values.
    near = x + 1e-9 * np.random.default_rng(3).normal(size=x.shape)
    np.testing.assert_allclose(basis.transform(near), basis.eigenvectors, rtol=0, atol=1e-6)


def test_combinatorial_nystrom_off_the_vertices_is_the_formula_with_either_sign():
    """Between and beyond the vertices, the formula by hand, with negative denominators."""
    basis, _ = combinatorial_basis(0)
    q = np.random.default_rng(8).uniform(-1.5, 1.5, size=(200, 2)) * np.array([0.5, 4.0])
    z = basis.scaler.transform(q)
    w, _ = basis.kernel.rows(z)
    d = w.sum(axis=1)
    den = d[:, None] - basis.eigenvalues[None, :]
    assert (den < 0).sum() > 20 and np.abs(den).min() > 1e-4
    expected = (w @ basis.eigenvectors) / den
    np.testing.assert_allclose(basis.transform(q), expected, rtol=1e-10, atol=1e-13)
    one = np.array([basis.features_one(r) for r in z])
    np.testing.assert_allclose(one, expected, rtol=1e-10, atol=1e-13)


def test_a_singular_combinatorial_denominator_warns_once_and_takes_the_safe_values():
    """Where d(x) equals an eigenvalue: one SingularExtensionWarning per call; the feature
    is the eigenvector's value on a vertex and the kernel average elsewhere; the other
    features keep the formula."""
    fitted, x = combinatorial_basis(0, n_features=6)
    q = np.array([[0.1, 0.3], [-0.2, 1.1]])  # two states off the vertices
    zq = fitted.scaler.transform(q)
    wq, _ = fitted.kernel.rows(zq)
    dq = wq.sum(axis=1)
    lam = fitted.eigenvalues.copy()
    lam[3] = dq[0]  # feature 3 is singular at q[0]
    lam[4] = fitted.degrees[7]  # feature 4 is singular on vertex 7
    basis = PVFBasis(
        fitted.scaler,
        fitted.kernel,
        lam,
        fitted.eigenvectors,
        laplacian="combinatorial",
        extension="nystrom",
    )
    states = np.vstack([q, x[7], q[1]])
    with pytest.warns(crpi.SingularExtensionWarning, match="2 of 4") as record:
        out = basis.transform(states, batch_size=1)
    assert len(record) == 1
    assert np.all(np.isfinite(out))
    num = wq @ fitted.eigenvectors
    assert out[0, 3] == pytest.approx(num[0, 3] / dq[0], rel=1e-12)
    assert out[2, 4] == pytest.approx(fitted.eigenvectors[7, 4], rel=1e-9, abs=1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        formula = num / (dq[:, None] - lam[None, :])
    np.testing.assert_allclose(out[0, [0, 1, 2, 4, 5]], formula[0, [0, 1, 2, 4, 5]], rtol=1e-10)
    np.testing.assert_allclose(out[[1, 3]], formula[[1, 1]], rtol=1e-10)
    with pytest.warns(crpi.SingularExtensionWarning, match="1 of 1") as record:
        one = basis.features_one(zq[0])
    assert len(record) == 1
    np.testing.assert_allclose(one, out[0], rtol=1e-12)


@pytest.mark.parametrize("laplacian", LAPLACIANS)
def test_nystrom_extension_is_continuous_at_a_vertex(laplacian):
    """A state 1e-9 away from a vertex, in any direction, gets (nearly) the vertex's values."""
    basis, x = fit_basis("nystrom", laplacian)
    rng = np.random.default_rng(11)
    for i in range(len(x)):
        near = x[i] + 1e-9 * rng.normal(size=2)
        f_near = basis.transform(near[None, :])[0]
        np.testing.assert_allclose(f_near, basis.eigenvectors[i], atol=1e-6, err_msg=f"vertex {i}")


@pytest.mark.parametrize("laplacian", LAPLACIANS)
@pytest.mark.parametrize("extension", EXTENSIONS)
def test_features_of_new_states_are_finite_and_batch_independent(extension, laplacian):
    basis, _ = fit_basis(extension, laplacian)
    queries = np.random.default_rng(5).uniform(-1.5, 1.5, size=(50, 2)) * np.array([0.5, 4.0])
    full = basis.transform(queries)
    assert full.shape == (50, basis.n_features)
    assert np.all(np.isfinite(full))
    np.testing.assert_allclose(basis.transform(queries, batch_size=7), full, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("laplacian", LAPLACIANS)
def test_nystrom_features_vanish_far_from_every_vertex(laplacian):
    basis, _ = fit_basis("nystrom", laplacian)
    far = np.array([[1e3, -1e3], [-5e2, 7e3]])
    np.testing.assert_array_equal(basis.transform(far), 0.0)


def test_knn_extension_far_away_takes_the_nearest_vertices_values():
    """Far from the data the k-NN average is dominated by the nearest vertex, and finite."""
    basis, x = fit_basis("knn", "normalized")
    i = int(np.argmax(x[:, 1]))  # the vertex with the largest rate
    far = x[i] + np.array([0.0, 1e4])
    f = basis.transform(far[None, :])[0]
    assert np.all(np.isfinite(f))
    np.testing.assert_allclose(f, basis.eigenvectors[i], atol=1e-8)


@pytest.mark.parametrize("laplacian", LAPLACIANS)
@pytest.mark.parametrize("extension", EXTENSIONS)
def test_basis_array_round_trip_gives_identical_features(extension, laplacian):
    basis, _ = fit_basis(extension, laplacian)
    meta, arrays = basis.to_arrays()
    rebuilt = PVFBasis.from_arrays(meta, arrays, basis.scaler)
    q = np.random.default_rng(2).normal(size=(30, 2))
    np.testing.assert_array_equal(rebuilt.transform(q), basis.transform(q))
    assert meta["laplacian"] == laplacian and meta["extension"] == extension


def test_transform_rejects_wrong_dimension_and_nan():
    basis, _ = fit_basis("nystrom", "normalized")
    with pytest.raises(crpi.DataError, match="states"):
        basis.transform(np.zeros((3, 3)))
    with pytest.raises(crpi.DataError, match="finite"):
        basis.transform(np.array([[0.0, np.nan]]))


def test_rbf_lspi_pendulum_grid_values():
    basis = RBFBasis.lspi_pendulum()
    assert basis.n_features == 9
    centres = np.array([[a, b] for a in (-np.pi / 4, 0.0, np.pi / 4) for b in (-1.0, 0.0, 1.0)])
    states = np.array([[0.0, 0.0], [0.3, -0.7], [np.pi / 4, 1.0]])
    expected = np.exp(-((states[:, None, :] - centres[None]) ** 2).sum(-1) / 2.0)
    np.testing.assert_allclose(basis.transform(states), expected, rtol=1e-12, atol=1e-15)


def test_rbf_grid_has_n_per_dim_to_the_d_centres_at_standardised_positions():
    x = np.random.default_rng(0).normal(loc=[1.0, -2.0, 5.0], scale=[0.1, 2.0, 7.0], size=(200, 3))
    basis = RBFBasis.grid(x, n_per_dim=3)
    assert basis.n_features == 27
    # The centre at the data mean has feature exp(0) = 1 there.
    f = basis.transform(x.mean(axis=0)[None, :])[0]
    assert f.max() == pytest.approx(1.0, abs=1e-12)


def test_large_batches_give_the_features_of_small_ones():
    """Batches of 1024 rows and more query the k-d tree on both cores; the features must not
    depend on the batch size."""
    basis, x = fit_basis("knn", "normalized")
    q = np.random.default_rng(5).uniform(-1, 1, (3000, 2)) * np.array([0.5, 4.0])
    q[:60] = x  # on the vertices too
    big = basis.transform(q, batch_size=3000)
    small = basis.transform(q, batch_size=7)
    np.testing.assert_array_equal(big, small)
    assert np.abs(big).max() > 0.1


def test_the_graph_weights_are_computed_once_and_kept_read_only():
    basis, _ = fit_basis("nystrom", "normalized")
    w = basis.kernel.weights()
    assert w is basis.kernel.weights() and not w.flags.writeable
    m = basis.kernel.matrix()
    m[0, 0] = -1.0  # a copy: the kept weights do not change
    assert w[0, 0] != -1.0
    np.testing.assert_array_equal(basis.degrees, w.sum(axis=1))
