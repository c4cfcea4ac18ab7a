"""Basis functions: proto-value functions (PVFs) and LSPI's hand-made radial basis.

A basis maps raw states (n, d) to features (n, l). It owns its state scaling, so a saved
policy carries everything it needs. Both bases serialise to plain arrays plus JSON-safe
metadata (no pickling).
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from crpi._validation import as_2d_float, choice, positive_float, positive_int
from crpi.errors import DataError, SingularExtensionWarning
from crpi.graph import LAPLACIANS, GraphKernel, smallest_eigenvectors, sq_distances
from crpi.scaling import StateScaler

__all__ = ["EXTENSIONS", "Basis", "PVFBasis", "RBFBasis", "basis_from_arrays"]

EXTENSIONS = ("nystrom", "knn")

# Queries are evaluated in batches of this many rows, so that the (batch, K) kernel block
# stays small (4096 x 400 floats = 13 MB) whatever the number of states.
DEFAULT_BATCH = 4096

# The combinatorial Nystrom formula divides by d(x) - lambda. Where that is at most this
# fraction of max(d(x), lambda) it is taken as zero (a 0/0: the numerator vanishes with it on
# the vertices), and the feature gets the safe value documented in PVFBasis.
SINGULAR_RTOL = 1e-8


class Basis(ABC):
    """Interface shared by the bases. A basis implements :attr:`n_features`,
    :meth:`_features_scaled` and :meth:`to_arrays`; a subclass that misses one cannot be
    instantiated (TypeError)."""

    kind: str = ""
    scaler: StateScaler

    @property
    @abstractmethod
    def n_features(self) -> int:
        """How many features (columns) :meth:`transform` gives."""

    @property
    def state_dim(self) -> int:
        return self.scaler.n_dims

    @abstractmethod
    def _features_scaled(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Features (n, n_features) of already-scaled states (n, d)."""

    def _features_counted(self, z: NDArray[np.float64]) -> tuple[NDArray[np.float64], int]:
        """Features of scaled states and how many of them needed a safe value (no warning);
        a basis without singular cases returns 0."""
        return self._features_scaled(z), 0

    def features_one(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Features (l,) of one already-scaled state (d,): the real-time path."""
        return self._features_scaled(z[None, :])[0]

    def transform(
        self, states: ArrayLike, *, batch_size: int = DEFAULT_BATCH
    ) -> NDArray[np.float64]:
        """Features (n, n_features) of raw states (n, d), ``batch_size`` rows at a time."""
        x = as_2d_float("states", states, n_cols=self.state_dim)
        bs = positive_int("batch_size", batch_size)
        out = np.empty((x.shape[0], self.n_features))
        n_singular = 0
        for s in range(0, x.shape[0], bs):
            out[s : s + bs], n_bad = self._features_counted(self.scaler.transform(x[s : s + bs]))
            n_singular += n_bad
        if n_singular:
            _warn_singular(n_singular, x.shape[0])
        return out

    @abstractmethod
    def to_arrays(self) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
        """(metadata, arrays): what the policy file stores of this basis."""


class PVFBasis(Basis):
    """Proto-value functions: the smoothest Laplacian eigenvectors on a subset of states.

    Build it with :meth:`fit`. Features of any state come from the out-of-sample extension:

    ``nystrom``
        The Nystrom formula for the chosen Laplacian, with the graph's own kernel k:
        normalized  phi(x) = 1/(1-lambda) sum_y k(x,y) phi(y) / sqrt(d(x) d(y));
        random-walk phi(x) = 1/(1-lambda) sum_y k(x,y) phi(y) / d(x);
        combinatorial phi(x) = sum_y k(x,y) phi(y) / (d(x) - lambda),
        with d(x) = sum_y k(x,y). On a vertex it returns the eigenvector's value exactly
        (the eigenvector equation read row by row). The combinatorial denominator may be
        negative (a vertex whose degree is below lambda, or a state far from the vertices);
        only where |d(x) - lambda| <= 1e-8 max(d(x), lambda) is it singular, and there the
        feature takes a safe value, with one :class:`~crpi.SingularExtensionWarning` per
        call: on a vertex, the eigenvector's value at that vertex; elsewhere, the kernel
        average sum_y k(x,y) phi(y) / d(x).
    ``knn``
        The Gaussian-weighted average of the values at the k nearest vertices (RPI's
        published code); a query that coincides with a vertex returns that vertex's value.
    """

    kind = "pvf"

    def __init__(
        self,
        scaler: StateScaler,
        kernel: GraphKernel,
        eigenvalues: NDArray[np.float64],
        eigenvectors: NDArray[np.float64],
        *,
        laplacian: str = "normalized",
        extension: str = "nystrom",
        n_components: int = 1,
    ) -> None:
        self.scaler = scaler
        self.kernel = kernel
        self.eigenvalues = np.asarray(eigenvalues, dtype=np.float64)
        self.eigenvectors = np.asarray(eigenvectors, dtype=np.float64)
        self.laplacian = choice("laplacian", laplacian, LAPLACIANS)
        self.extension = choice("extension", extension, EXTENSIONS)
        self.n_components = int(n_components)
        k_v = kernel.n_vertices
        if self.eigenvectors.shape != (k_v, self.eigenvalues.shape[0]):
            raise DataError(
                f"eigenvectors must have shape ({k_v}, {self.eigenvalues.shape[0]}), "
                f"got {self.eigenvectors.shape}"
            )
        self.degrees = kernel.weights().sum(axis=1)
        self._tree = cKDTree(kernel.vertices)
        lam = self.eigenvalues
        if self.extension == "nystrom" and self.laplacian != "combinatorial":
            if np.any(np.abs(1.0 - lam) < 1e-8):
                raise DataError(
                    "an eigenvalue equals 1, where the Nystrom extension is undefined; "
                    "use fewer features or extension='knn'"
                )
            if self.laplacian == "normalized":
                self._psi = self.eigenvectors / np.sqrt(self.degrees)[:, None] / (1.0 - lam)
            else:
                self._psi = self.eigenvectors / (1.0 - lam)

    # ------------------------------------------------------------------ construction
    @classmethod
    def fit(
        cls,
        states: ArrayLike,
        *,
        scaler: StateScaler,
        n_neighbors: int = 25,
        n_features: int = 20,
        laplacian: str = "normalized",
        extension: str = "nystrom",
        sigma: float | None = None,
    ) -> PVFBasis:
        """Build the basis on ``states`` (the subset, raw units) with a fitted ``scaler``."""
        v = scaler.transform(as_2d_float("subset states", states, n_cols=scaler.n_dims))
        kernel = GraphKernel(v, n_neighbors, sigma)
        vals, vecs, n_comp = smallest_eigenvectors(kernel.weights(), n_features, laplacian)
        return cls(
            scaler,
            kernel,
            vals,
            vecs,
            laplacian=laplacian,
            extension=extension,
            n_components=n_comp,
        )

    @property
    def n_features(self) -> int:
        return int(self.eigenvalues.shape[0])

    @property
    def n_vertices(self) -> int:
        return self.kernel.n_vertices

    # ------------------------------------------------------------------ evaluation
    def _features_scaled(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        out, n_singular = self._features_counted(z)
        if n_singular:
            _warn_singular(n_singular, z.shape[0])
        return out

    def _features_counted(self, z: NDArray[np.float64]) -> tuple[NDArray[np.float64], int]:
        if self.extension == "knn":
            return self._knn_average(z), 0
        w, d2 = self.kernel.rows(z)
        dx = w.sum(axis=1)
        n_singular = 0
        if self.laplacian == "normalized":
            out: NDArray[np.float64] = (w @ self._psi) / np.sqrt(np.maximum(dx, 1e-300))[:, None]
        elif self.laplacian == "random-walk":
            out = (w @ self._psi) / np.maximum(dx, 1e-300)[:, None]
        else:
            out, n_singular = self._combinatorial(w, d2, dx)
        # Far from every vertex all kernel weights underflow: the features go to zero.
        out[dx == 0.0] = 0.0
        return out, n_singular

    def _combinatorial(
        self, w: NDArray[np.float64], d2: NDArray[np.float64], dx: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], int]:
        """phi(x) = sum_y k(x,y) phi(y) / (d(x) - lambda), of either sign, with the safe
        values of the class doc where the denominator vanishes; and the number of states
        that needed one."""
        lam = self.eigenvalues[None, :]
        num = w @ self.eigenvectors
        den = dx[:, None] - lam
        bad = np.abs(den) <= SINGULAR_RTOL * np.maximum(dx[:, None], lam)
        empty = (dx == 0.0)[:, None]  # rows without any weight: zeroed by the caller
        bad &= ~empty
        # 1 where a row has no weight: 0 / (0 - lambda_0) would be 0 / 0 (a warning and a
        # NaN the caller then zeroes); the other rows are divided as they are.
        safe = np.where(empty, 1.0, den)
        if not bad.any():
            out: NDArray[np.float64] = num / safe
            return out, 0
        out = num / np.where(bad, 1.0, safe)
        rows, cols = np.nonzero(bad)
        nearest = d2[rows].argmin(axis=1)
        on_vertex = d2[rows, nearest] <= 1e-24 * (1.0 + self.kernel.sigma)
        out[rows, cols] = np.where(
            on_vertex, self.eigenvectors[nearest, cols], num[rows, cols] / dx[rows]
        )
        return out, int(np.unique(rows).size)

    def features_one(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """One scaled state (d,): the same values as the batch path with fewer, smaller
        numpy calls (this is what ``Policy.act`` runs every control cycle)."""
        kern = self.kernel
        diff = kern.vertices - z
        d2 = np.einsum("ij,ij->i", diff, diff)
        if self.extension == "knn":
            k = min(kern.k, self.n_vertices)
            idx = np.argpartition(d2, k - 1)[:k]
            dk = d2[idx]
            j = int(dk.argmin())
            if dk[j] <= 1e-24 * (1.0 + kern.sigma):
                return self.eigenvectors[idx[j]].copy()
            g = np.exp((dk[j] - dk) / kern.sigma)
            out: NDArray[np.float64] = (g @ self.eigenvectors[idx]) / g.sum()
            return out
        return self._features_scaled(z[None, :])[0]

    def _knn_average(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        k = min(self.kernel.k, self.n_vertices)
        # A k-d tree finds the k nearest vertices and their exact distances (0 on a vertex),
        # several times faster than a dense distance matrix and a partial sort.
        # Large batches (the training-time transform of a big data set) use every core;
        # results do not depend on it. Below 16,384 rows the threads cost more than they
        # save on a loaded 2-core machine (3,000 rows: 9 ms of lock waits per transform).
        dist, idx = self._tree.query(z, k=k, workers=-1 if z.shape[0] >= 16384 else 1)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        dk = dist * dist
        # Subtracting the nearest distance before the exponential avoids underflow for queries
        # far from the data; it cancels in the normalised average.
        g = np.exp(-(dk - dk[:, :1]) / self.kernel.sigma)
        g /= g.sum(axis=1, keepdims=True)
        out: NDArray[np.float64] = np.einsum("nk,nkl->nl", g, self.eigenvectors[idx])
        on_vertex = dk[:, 0] <= 1e-24 * (1.0 + self.kernel.sigma)
        if np.any(on_vertex):
            out[on_vertex] = self.eigenvectors[idx[on_vertex, 0]]
        return out

    # ------------------------------------------------------------------ serialisation
    def to_arrays(self) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
        meta = {
            "kind": self.kind,
            "laplacian": self.laplacian,
            "extension": self.extension,
            "n_neighbors": self.kernel.k,
            "sigma": self.kernel.sigma,
            "n_vertices": self.n_vertices,
            "n_features": self.n_features,
            "n_components": self.n_components,
        }
        arrays = {
            "basis_vertices": self.kernel.vertices,
            "basis_eigenvalues": self.eigenvalues,
            "basis_eigenvectors": self.eigenvectors,
        }
        return meta, arrays

    @classmethod
    def from_arrays(
        cls, meta: dict[str, Any], arrays: dict[str, NDArray[Any]], scaler: StateScaler
    ) -> PVFBasis:
        kernel = GraphKernel(
            arrays["basis_vertices"], int(meta["n_neighbors"]), float(meta["sigma"])
        )
        return cls(
            scaler,
            kernel,
            arrays["basis_eigenvalues"],
            arrays["basis_eigenvectors"],
            laplacian=str(meta["laplacian"]),
            extension=str(meta["extension"]),
            n_components=int(meta.get("n_components", 1)),
        )


class RBFBasis(Basis):
    """Gaussian radial basis functions exp(-||z - mu||^2 / (2 width^2)) on scaled states.

    :meth:`lspi_pendulum` is LSPI's hand-made basis for the inverted pendulum (Lagoudakis &
    Parr 2003): 9 Gaussians of unit width on {-pi/4, 0, pi/4} x {-1, 0, 1} in raw units (a
    constant is added per action by the LSPI features). :meth:`grid` is its generalisation
    to any task: ``n_per_dim`` centres per dimension at the mean and +-1 standard deviation
    of the data, width 1, after standardising.
    """

    kind = "rbf"

    def __init__(self, scaler: StateScaler, centers: ArrayLike, width: float = 1.0) -> None:
        self.scaler = scaler
        self.centers = as_2d_float("centers", centers, n_cols=scaler.n_dims)
        self.width = positive_float("width", width)

    @classmethod
    def lspi_pendulum(cls) -> RBFBasis:
        g = np.array([[a, b] for a in (-np.pi / 4, 0.0, np.pi / 4) for b in (-1.0, 0.0, 1.0)])
        return cls(StateScaler("none").fit(np.zeros((1, 2))), g, 1.0)

    @classmethod
    def grid(
        cls, states: ArrayLike, n_per_dim: int = 3, *, span: float = 1.0, width: float = 1.0
    ) -> RBFBasis:
        """``n_per_dim`` centres per dimension from -span to +span standard deviations
        around the mean, Gaussians of ``width`` standard deviations."""
        x = as_2d_float("states", states)
        scaler = StateScaler("std").fit(x)
        n = positive_int("n_per_dim", n_per_dim)
        span = positive_float("span", span)
        axis = np.linspace(-span, span, n) if n > 1 else np.zeros(1)
        mesh = np.meshgrid(*([axis] * x.shape[1]), indexing="ij")
        centers = np.stack([m.ravel() for m in mesh], axis=1)
        return cls(scaler, centers, width)

    @property
    def n_features(self) -> int:
        return int(self.centers.shape[0])

    def _features_scaled(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        d2 = sq_distances(z, self.centers)
        out: NDArray[np.float64] = np.exp(-d2 / (2.0 * self.width**2))
        return out

    def to_arrays(self) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
        return (
            {"kind": self.kind, "width": self.width, "n_features": self.n_features},
            {"basis_centers": self.centers},
        )

    @classmethod
    def from_arrays(
        cls, meta: dict[str, Any], arrays: dict[str, NDArray[Any]], scaler: StateScaler
    ) -> RBFBasis:
        return cls(scaler, arrays["basis_centers"], float(meta["width"]))


def _warn_singular(n_singular: int, n_states: int) -> None:
    warnings.warn(
        f"the combinatorial Nystrom extension is singular (d(x) = lambda to a relative "
        f"{SINGULAR_RTOL:g}) for {n_singular} of {n_states} state(s); those features took "
        "the vertex's value on a vertex, the kernel average elsewhere",
        SingularExtensionWarning,
        stacklevel=4,
    )


def basis_from_arrays(
    meta: dict[str, Any], arrays: dict[str, NDArray[Any]], scaler: StateScaler
) -> Basis:
    kind = meta.get("kind")
    if kind == "pvf":
        return PVFBasis.from_arrays(meta, arrays, scaler)
    if kind == "rbf":
        return RBFBasis.from_arrays(meta, arrays, scaler)
    raise DataError(f"unknown basis kind {kind!r}")
