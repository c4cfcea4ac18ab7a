"""Choosing the subset of states on which the graph is built.

Every subsampler works on states that are already scaled (see :class:`crpi.StateScaler`)
and follows scikit-learn's conventions: hyperparameters in ``__init__``, ``fit(x)`` returns
``self`` and sets ``subset_indices_`` (indices into ``x``, distinct, in a stable order).

============  =====================================================================
name          rule
============  =====================================================================
random        a uniform subset of ``n_subset`` distinct samples (RPI)
trajectory    RPI's greedy delta-net in sample order: keep a sample, drop every
              later sample within ``delta`` of a kept one
kmeans        K-means centres (scikit-learn), then the sample nearest each centre
              (Algorithm 2); refitting warm-starts from the previous centres
fcm           fuzzy C-means centres (:func:`crpi.fcm.fuzzy_cmeans`, Algorithm 3),
              then the sample nearest each centre; refitting warm-starts too
============  =====================================================================
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from sklearn.cluster import KMeans, MiniBatchKMeans
from sklearn.metrics import pairwise_distances_argmin

from crpi._validation import as_2d_float, positive_float, positive_int
from crpi.errors import DataError
from crpi.fcm import _fuzzy_cmeans

__all__ = [
    "SUBSAMPLERS",
    "FCMSubsampler",
    "KMeansSubsampler",
    "RandomSubsampler",
    "Subsampler",
    "TrajectorySubsampler",
    "make_subsampler",
    "nearest_samples",
]


def nearest_samples(x: NDArray[np.float64], centers: NDArray[np.float64]) -> NDArray[np.int64]:
    """For each centre, the index of the nearest sample; duplicates removed, first kept."""
    idx = pairwise_distances_argmin(centers, x)
    _, first = np.unique(idx, return_index=True)
    return np.asarray(idx[np.sort(first)], dtype=np.int64)


class Subsampler:
    """Base class: ``fit(x)`` sets ``subset_indices_``."""

    name: ClassVar[str] = ""
    subset_indices_: NDArray[np.int64]

    def fit(self, x: ArrayLike) -> Subsampler:
        xa = as_2d_float("states", x)
        self.subset_indices_ = self._select(xa)
        return self

    def _select(self, x: NDArray[np.float64]) -> NDArray[np.int64]:
        raise NotImplementedError

    def get_params(self) -> dict[str, Any]:
        return {k: v for k, v in vars(self).items() if not k.endswith("_")}


class RandomSubsampler(Subsampler):
    """A uniform random subset of ``n_subset`` distinct samples (all when fewer)."""

    name = "random"

    def __init__(self, n_subset: int = 100, *, seed: int | np.random.Generator | None = None):
        self.n_subset = n_subset
        self.seed = seed

    def _select(self, x: NDArray[np.float64]) -> NDArray[np.int64]:
        k = positive_int("n_subset", self.n_subset)
        rng = np.random.default_rng(self.seed)
        if k >= x.shape[0]:
            return np.arange(x.shape[0], dtype=np.int64)
        return np.sort(rng.choice(x.shape[0], size=k, replace=False)).astype(np.int64)


class TrajectorySubsampler(Subsampler):
    """RPI's trajectory-based subsampling: a greedy ``delta``-net in sample order.

    Sample i is kept when no earlier kept sample lies within ``delta`` of it. It is computed
    as "keep the first remaining sample, drop every remaining sample within delta of it,
    repeat", which gives the same set with one vectorised distance pass per kept sample.
    ``max_subset`` bounds the loop (and the graph size).
    """

    name = "trajectory"

    def __init__(
        self, delta: float = 0.1, *, max_subset: int = 5000, chunk_size: int = 16384
    ) -> None:
        self.delta = delta
        self.max_subset = max_subset
        self.chunk_size = chunk_size

    def _select(self, x: NDArray[np.float64]) -> NDArray[np.int64]:
        delta = positive_float("delta", self.delta)
        cap = positive_int("max_subset", self.max_subset)
        chunk = positive_int("chunk_size", self.chunk_size)
        d2 = delta * delta
        kept: list[int] = []
        # Samples go in chunks of ``chunk_size``, in order. A chunk's samples within delta of
        # a sample kept from earlier chunks are dropped first, through a k-d tree of the
        # kept samples (its nearest neighbour within a slightly wider radius, then the
        # exact test below on that one); the greedy pass then runs on the chunk's rest only.
        # The result is the greedy net of the whole sequence, at a cost of about
        # N log(kept) + kept * chunk instead of kept * N.
        for s0 in range(0, x.shape[0], chunk):
            if len(kept) >= cap:
                break
            xc = x[s0 : s0 + chunk]
            remaining = np.arange(xc.shape[0])
            if kept:
                kx = x[kept]
                dist, near = cKDTree(kx).query(xc, k=1, distance_upper_bound=delta * 1.000001)
                hit = np.flatnonzero(np.isfinite(dist))
                diff = xc[hit] - kx[near[hit]]
                close = hit[np.einsum("ij,ij->i", diff, diff) <= d2]
                remaining = np.setdiff1d(remaining, close, assume_unique=True)
            while remaining.size and len(kept) < cap:
                i = int(remaining[0])
                kept.append(s0 + i)
                diff = xc[remaining] - xc[i]
                remaining = remaining[np.einsum("ij,ij->i", diff, diff) > d2]
        return np.asarray(kept, dtype=np.int64)


class KMeansSubsampler(Subsampler):
    """K-means subsampling (Algorithm 2 of Xu et al.).

    Parameters
    ----------
    n_clusters : int
        K, the number of centres, hence at most K graph vertices.
    warm_start : bool, default True
        When fitted before with the same K and dimension, start from the previous centres
        (the paper carries centres over from one episode count to the next).
    minibatch_above : int, default 200_000
        Above this many samples use :class:`~sklearn.cluster.MiniBatchKMeans`, which keeps
        time and memory bounded.
    seed : int or None
        The random state handed to scikit-learn.
    """

    name = "kmeans"

    def __init__(
        self,
        n_clusters: int = 100,
        *,
        warm_start: bool = True,
        max_iter: int = 300,
        tol: float = 1e-4,
        minibatch_above: int = 200_000,
        seed: int | None = None,
    ) -> None:
        self.n_clusters = n_clusters
        self.warm_start = warm_start
        self.max_iter = max_iter
        self.tol = tol
        self.minibatch_above = minibatch_above
        self.seed = seed

    def _select(self, x: NDArray[np.float64]) -> NDArray[np.int64]:
        k = positive_int("n_clusters", self.n_clusters)
        if k > x.shape[0]:
            raise DataError(f"n_clusters={k} exceeds the number of samples {x.shape[0]}")
        prev = getattr(self, "cluster_centers_", None)
        warm = self.warm_start and prev is not None and prev.shape == (k, x.shape[1])
        init: Any = prev if warm else "k-means++"
        model: KMeans | MiniBatchKMeans
        if x.shape[0] > self.minibatch_above:
            model = MiniBatchKMeans(
                n_clusters=k,
                init=init,
                n_init=1,
                max_iter=self.max_iter,
                tol=self.tol,
                batch_size=4096,
                random_state=self.seed,
            )
        else:
            model = KMeans(
                n_clusters=k,
                init=init,
                n_init=1,
                max_iter=self.max_iter,
                tol=self.tol,
                random_state=self.seed,
            )
        model.fit(x)
        self.cluster_centers_: NDArray[np.float64] = model.cluster_centers_
        self.n_iter_: int = int(model.n_iter_)
        self.inertia_: float = float(model.inertia_)
        self.warm_started_: bool = bool(warm)
        return nearest_samples(x, self.cluster_centers_)


class FCMSubsampler(Subsampler):
    """Fuzzy C-means subsampling (Algorithm 3 of Xu et al.).

    Parameters
    ----------
    n_clusters : int
        c, the number of centres.
    b : float, default 2.0
        The weighting exponent.
    tol : float, default 1e-4
        mu, the tolerance on ||U(j+1) - U(j)||.
    max_iter : int, default 300
        T, the iteration limit.
    warm_start : bool, default True
        Start from the previous centres when fitted before with the same c and dimension.
    subsample_above : int or None, default 100_000
        With more samples than this, the centres are fitted on a seeded uniform random
        subset of this many samples (then the subset of the graph is still the sample of
        all the data nearest each centre), which bounds the time and memory of large fits;
        None always fits on all samples. See docs/architecture.md.
    seed : int or None
        Seeds the random initial partition (and the random subset).
    """

    name = "fcm"

    def __init__(
        self,
        n_clusters: int = 100,
        *,
        b: float = 2.0,
        tol: float = 1e-4,
        max_iter: int = 300,
        warm_start: bool = True,
        subsample_above: int | None = 100_000,
        seed: int | None = None,
    ) -> None:
        self.n_clusters = n_clusters
        self.b = b
        self.tol = tol
        self.max_iter = max_iter
        self.warm_start = warm_start
        self.subsample_above = subsample_above
        self.seed = seed

    def _select(self, x: NDArray[np.float64]) -> NDArray[np.int64]:
        k = positive_int("n_clusters", self.n_clusters)
        prev = getattr(self, "cluster_centers_", None)
        warm = self.warm_start and prev is not None and prev.shape == (k, x.shape[1])
        n = x.shape[0]
        fit_x = x
        seed: int | np.random.Generator | None = self.seed
        if self.subsample_above is not None:
            limit = positive_int("subsample_above", self.subsample_above, minimum=k)
            if n > limit:
                rng = np.random.default_rng(self.seed)
                fit_x = x[np.sort(rng.choice(n, size=limit, replace=False))]
                seed = rng
        res = _fuzzy_cmeans(
            fit_x,
            k,
            b=self.b,
            tol=self.tol,
            max_iter=self.max_iter,
            init=None,
            init_centers=prev if warm else None,
            seed=seed,
            keep_u=False,
        )
        self.fit_size_: int = int(fit_x.shape[0])
        self.cluster_centers_: NDArray[np.float64] = res.centers
        self.n_iter_: int = res.n_iter
        self.objective_: float = res.objective[-1]
        self.warm_started_: bool = bool(warm)
        return nearest_samples(x, self.cluster_centers_)


SUBSAMPLERS: dict[str, type[Subsampler]] = {
    cls.name: cls
    for cls in (RandomSubsampler, TrajectorySubsampler, KMeansSubsampler, FCMSubsampler)
}


def make_subsampler(name: str, **params: Any) -> Subsampler:
    """Build a subsampler by name (``random``, ``trajectory``, ``kmeans``, ``fcm``)."""
    try:
        cls = SUBSAMPLERS[name]
    except KeyError:
        raise DataError(
            f"unknown subsampling {name!r}; choose one of {', '.join(SUBSAMPLERS)}"
        ) from None
    try:
        return cls(**params)
    except TypeError as exc:
        raise DataError(f"bad parameters for subsampling {name!r}: {exc}") from None
