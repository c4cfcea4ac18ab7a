"""The k-NN graph on the subset, its Laplacians, and the proto-value functions.

One kernel defines both the graph and the out-of-sample extension, so the two agree exactly
on the vertices. For a point x and a vertex y at distance d:

    k(x, y) = exp(-d^2 / sigma) * ([d <= r(x)] + [d <= r(y)]) / 2

where the neighbourhood radius r(p) takes in p's k+1 nearest vertices (it lies midway
between the (k+1)-th and (k+2)-th, so that rounding cannot flip an edge). For a vertex, those
are itself and its k nearest other vertices, so on the vertices k is RPI's symmetrised k-NN
graph, W = (A + A^T) / 2 with Gaussian weights, plus a unit self-loop w(y, y) = 1. The
self-loop is what makes the Nystrom extension continuous as x approaches a vertex and exact
on it. sigma defaults to the median squared distance of the k-NN edges.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.csgraph
import scipy.sparse.linalg
from numpy.typing import NDArray

from crpi._validation import choice, positive_float, positive_int
from crpi.errors import DataError, DisconnectedGraphWarning

__all__ = [
    "LAPLACIANS",
    "GraphKernel",
    "laplacian",
    "smallest_eigenvectors",
    "sq_distances",
]

LAPLACIANS = ("normalized", "combinatorial", "random-walk")


def sq_distances(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Squared Euclidean distances (n, m) between rows of x (n, d) and y (m, d), floored at 0."""
    # y.T is made contiguous: BLAS is several times slower on a transposed view here.
    d2 = x @ np.ascontiguousarray(y.T)
    d2 *= -2.0
    d2 += np.einsum("ij,ij->i", x, x)[:, None]
    d2 += np.einsum("ij,ij->i", y, y)[None, :]
    np.maximum(d2, 0.0, out=d2)
    return d2


class GraphKernel:
    """The symmetrised k-NN Gaussian kernel on a fixed set of vertices (see module doc).

    Parameters
    ----------
    vertices : array of shape (K, d)
        Scaled vertex states.
    n_neighbors : int
        k; capped at K - 1.
    sigma : float or None
        The Gaussian width (in squared scaled units); None takes the median squared
        distance of the k-NN edges.
    """

    def __init__(
        self, vertices: NDArray[np.float64], n_neighbors: int, sigma: float | None = None
    ) -> None:
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[0] < 2:
            raise DataError(f"the graph needs at least 2 vertices, got shape {v.shape}")
        k = positive_int("n_neighbors", n_neighbors)
        self.vertices = v
        self._matrix: NDArray[np.float64] | None = None
        self.k = min(k, v.shape[0] - 1)
        self._vv = np.einsum("ij,ij->i", v, v)
        self._vt = np.ascontiguousarray(v.T)
        d2 = self.sq_distances(v)
        np.fill_diagonal(d2, 0.0)
        self.radius2 = self._radius2(d2)
        if sigma is None:
            # The k nearest other vertices of each vertex (self excluded): the k-NN edges.
            off = d2 + np.diag(np.full(v.shape[0], np.inf))
            knn = np.partition(off, self.k - 1, axis=1)[:, : self.k]
            sigma = float(np.median(knn))
            if not sigma > 0:
                raise DataError("all k-NN distances are zero: the subset has duplicate states")
        self.sigma = positive_float("sigma", sigma)

    def _radius2(self, d2: NDArray[np.float64]) -> NDArray[np.float64]:
        """r(p)^2 for each row of squared distances to the vertices.

        The neighbours of p are its k+1 nearest vertices (a vertex counts itself first). The
        radius is put midway between the (k+1)-th and (k+2)-th smallest squared distances, not
        on the (k+1)-th: distances from different rows differ by rounding, and a radius that
        sits exactly on a neighbour would let that rounding flip edges.
        """
        k = self.k
        if k + 1 >= d2.shape[1]:
            return np.full(d2.shape[0], np.inf)
        part = np.partition(d2, (k, k + 1), axis=1)
        out: NDArray[np.float64] = 0.5 * (part[:, k] + part[:, k + 1])
        return out

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def sq_distances(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Squared distances (n, K) from query rows z (n, d) to the vertices."""
        d2 = z @ self._vt
        d2 *= -2.0
        d2 += np.einsum("ij,ij->i", z, z)[:, None]
        d2 += self._vv[None, :]
        np.maximum(d2, 0.0, out=d2)
        return d2

    def rows(self, z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """k(z_i, y_j) for every query row and vertex: (n, K), and the squared distances."""
        d2 = self.sq_distances(z)
        rz = self._radius2(d2)[:, None]
        ind = (d2 <= rz).astype(np.float64)
        ind += d2 <= self.radius2[None, :]
        w = np.exp(-d2 / self.sigma)
        w *= ind
        w *= 0.5
        return w, d2

    def matrix(self) -> NDArray[np.float64]:
        """The dense weight matrix W (K, K) on the vertices, exactly symmetric (a new array
        that the caller may change)."""
        return self.weights().copy()

    def weights(self) -> NDArray[np.float64]:
        """W as :meth:`matrix`, computed once and kept; this array is read-only (the basis
        reads it for the eigenvectors and for the degrees)."""
        if self._matrix is None:
            w, _ = self.rows(self.vertices)
            self._matrix = 0.5 * (w + w.T)
            self._matrix.flags.writeable = False
        return self._matrix

    def describe(self) -> dict[str, Any]:
        return {"n_neighbors": self.k, "sigma": self.sigma, "n_vertices": self.n_vertices}


def laplacian(
    w: NDArray[np.float64] | sp.spmatrix, kind: str = "normalized"
) -> NDArray[np.float64] | sp.csr_matrix:
    """The graph Laplacian of weight matrix ``w``.

    ``combinatorial``: L = D - W; ``normalized``: L = I - D^-1/2 W D^-1/2;
    ``random-walk``: L = I - D^-1 W (not symmetric).
    """
    choice("laplacian", kind, LAPLACIANS)
    deg = np.asarray(w.sum(axis=1)).ravel()
    if np.any(deg <= 0):
        raise DataError("a vertex has zero degree; the graph has an isolated vertex")
    if sp.issparse(w):
        ws = sp.csr_matrix(w)
        eye = sp.identity(ws.shape[0], format="csr")
        if kind == "combinatorial":
            return sp.csr_matrix(sp.diags(deg) - ws)
        if kind == "normalized":
            s = sp.diags(1.0 / np.sqrt(deg))
            return sp.csr_matrix(eye - s @ ws @ s)
        return sp.csr_matrix(eye - sp.diags(1.0 / deg) @ ws)
    wd = np.asarray(w, dtype=np.float64)
    if kind == "combinatorial":
        return np.diag(deg) - wd
    if kind == "normalized":
        s = 1.0 / np.sqrt(deg)
        return np.eye(wd.shape[0]) - s[:, None] * wd * s[None, :]
    return np.eye(wd.shape[0]) - wd / deg[:, None]


def _check_connected(w: NDArray[np.float64] | sp.spmatrix) -> int:
    n_comp, _ = scipy.sparse.csgraph.connected_components(sp.csr_matrix(w), directed=False)
    if n_comp > 1:
        warnings.warn(
            f"the k-NN graph has {n_comp} connected components; its smoothest eigenvectors are "
            "component indicators. Raise n_neighbors or the subset size.",
            DisconnectedGraphWarning,
            stacklevel=3,
        )
    return int(n_comp)


def smallest_eigenvectors(
    w: NDArray[np.float64],
    n_features: int,
    kind: str = "normalized",
    *,
    dense_below: int = 2000,
) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """The ``n_features`` eigenvectors of the Laplacian of ``w`` with the smallest eigenvalues.

    Returns ``(eigenvalues (l,), eigenvectors (K, l), n_components)``, eigenvalues ascending.
    For ``random-walk`` the right eigenvectors of I - D^-1 W are returned; they are
    D^-1/2 times the normalized Laplacian's and share its eigenvalues, so both are computed
    from the symmetric form. Each vector's sign makes its largest-magnitude entry positive,
    so results are reproducible. A dense solver (LAPACK ``eigh``) is used below
    ``dense_below`` vertices, the sparse Lanczos solver (ARPACK ``eigsh``) above.
    """
    choice("laplacian", kind, LAPLACIANS)
    n = w.shape[0]
    l_feat = positive_int("n_features", n_features)
    if l_feat > n:
        raise DataError(f"n_features={l_feat} exceeds the number of graph vertices {n}")
    n_comp = _check_connected(w)
    deg = np.asarray(w.sum(axis=1)).ravel()
    sym_kind = "combinatorial" if kind == "combinatorial" else "normalized"
    lap = laplacian(w, sym_kind)
    if n < dense_below or l_feat >= n - 1:
        dense = sp.csr_matrix(lap).toarray() if sp.issparse(lap) else np.asarray(lap)
        vals, vecs = scipy.linalg.eigh(dense, subset_by_index=[0, l_feat - 1])
    else:
        lap_s = sp.csr_matrix(lap)
        # Shift-invert just below 0 finds the smallest eigenvalues of a PSD matrix quickly.
        vals, vecs = scipy.sparse.linalg.eigsh(lap_s, k=l_feat, sigma=-1e-3, which="LM")
        order = np.argsort(vals)
        vals, vecs = vals[order], vecs[:, order]
    vals = np.clip(vals, 0.0, None)
    if kind == "random-walk":
        vecs = vecs / np.sqrt(deg)[:, None]
        vecs /= np.linalg.norm(vecs, axis=0, keepdims=True)
    idx = np.argmax(np.abs(vecs), axis=0)
    signs = np.sign(vecs[idx, np.arange(vecs.shape[1])])
    signs[signs == 0] = 1.0
    return vals, vecs * signs, n_comp
