"""One entry point that turns Samples into a Policy with any of the five methods.

=================  ==========================================================
method             basis
=================  ==========================================================
crpi-kmeans        PVFs on the samples nearest K-means centres (CRPI)
crpi-fcm           PVFs on the samples nearest fuzzy C-means centres (CRPI)
rpi-random         PVFs on a uniform random subset (RPI)
rpi-trajectory     PVFs on RPI's trajectory delta-net subset (RPI)
lspi-rbf           LSPI's hand-made Gaussian RBF grid, no graph
=================  ==========================================================

:class:`CRPI` is the scikit-learn style estimator (``CRPI(method, ...).fit(samples)``,
then ``policy_`` and ``info_``, a :class:`TrainInfo`); :func:`train` is a thin wrapper over
it that returns ``(policy, info dict)``. Defaults (``DEFAULTS``) are the settings measured
best on the LSPI inverted pendulum in ``docs/RESULTS.md``; every one can be overridden.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError

from crpi._validation import choice, positive_float, positive_int
from crpi.basis import EXTENSIONS, Basis, PVFBasis, RBFBasis
from crpi.errors import ConvergenceWarning, DataError
from crpi.graph import LAPLACIANS
from crpi.lspi import lspi
from crpi.policy import Policy
from crpi.samples import Samples
from crpi.scaling import StateScaler
from crpi.subsampling import Subsampler, make_subsampler

__all__ = ["CRPI", "DEFAULTS", "METHODS", "TrainInfo", "train"]

METHODS: dict[str, str | None] = {
    "crpi-kmeans": "kmeans",
    "crpi-fcm": "fcm",
    "rpi-random": "random",
    "rpi-trajectory": "trajectory",
    "lspi-rbf": None,
}

DEFAULTS: dict[str, Any] = {
    "n_subset": 100,
    "n_neighbors": 25,
    "n_features": 20,
    "sigma": None,
    "laplacian": "normalized",
    "extension": "knn",
    "delta": 0.1,
    "gamma": 0.95,
    "ridge": 1e-6,
    "max_iter": 20,
    "tol": 1e-5,
    "constant": True,
    "scale": "std",
    "rbf": "grid",
    "add_absorbing": False,
}


def _subset_params(name: str, p: dict[str, Any], seed: int | None) -> dict[str, Any]:
    if name == "random":
        return {"n_subset": p["n_subset"], "seed": seed}
    if name == "trajectory":
        return {"delta": p["delta"]}
    return {"n_clusters": p["n_subset"], "seed": seed}


# Samples per chunk when the features of all samples are evaluated and when LSTDQ's sums are
# accumulated: the working memory beside the two feature arrays stays bounded for any N.
CHUNK = 65536


def _features(
    basis: Basis, samples: Samples, constant: bool, chunk: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The features (n, F [+ 1]) of the states and of the next states, with the constant
    column if asked, written chunk by chunk into the two arrays returned (no other copy of
    size n is made).

    Along a trajectory the next state of sample i is the state of sample i + 1; its features
    are then copied rather than computed again. Absorbing next states get zero rows without
    being evaluated: LSTDQ takes their features as zero.
    """
    cs = CHUNK if chunk is None else chunk
    n, f = len(samples), basis.n_features
    width = f + int(constant)
    states, nxt, absorbing = samples.states, samples.next_states, samples.absorbing
    phi = np.empty((n, width))
    phi_next = np.empty((n, width))
    for s in range(0, n, cs):
        phi[s : s + cs, :f] = basis.transform(states[s : s + cs])
    for s in range(0, n, cs):
        e = min(s + cs, n)
        same = np.zeros(e - s, dtype=bool)
        stop = min(e, n - 1)  # sample n - 1 has no successor row
        if stop > s:
            same[: stop - s] = np.all(nxt[s:stop] == states[s + 1 : stop + 1], axis=1)
        same &= ~absorbing[s:e]
        rows = np.flatnonzero(same) + s
        phi_next[rows, :f] = phi[rows + 1, :f]
        todo = np.flatnonzero(~same & ~absorbing[s:e]) + s
        if todo.size:
            phi_next[todo, :f] = basis.transform(nxt[todo])
        dead = np.flatnonzero(absorbing[s:e]) + s
        phi_next[dead, :f] = 0.0
    if constant:
        phi[:, f] = 1.0
        phi_next[:, f] = 1.0
    return phi, phi_next


RBF_GRIDS = ("grid", "lspi-pendulum")


def as_samples(X: Any) -> Samples:
    """``X`` of :meth:`CRPI.fit` as :class:`Samples`: itself, or built from a mapping of its
    arrays; anything else is a DataError that says what arrived."""
    from scipy import sparse

    if isinstance(X, Samples):
        return X
    if isinstance(X, Mapping) and not sparse.issparse(X):  # a dok matrix is a dict
        keys = ("states", "actions", "rewards", "next_states", "absorbing")
        missing = [k for k in keys if k not in X]
        if missing:
            raise DataError(
                f"X as a mapping needs the arrays {', '.join(keys)}; it lacks {', '.join(missing)}"
            )
        episode = X["episode"] if "episode" in X else None
        return Samples(
            X["states"], X["actions"], X["rewards"], X["next_states"], X["absorbing"], episode
        )
    what = type(X).__name__
    shape = getattr(X, "shape", None)
    if shape is not None:
        kind = "a scipy sparse matrix" if sparse.issparse(X) else "an array"
        what = f"{kind} of dtype {getattr(X, 'dtype', '?')} and shape {tuple(shape)}"
    raise DataError(
        f"X must be transitions, a crpi.Samples or a mapping of its arrays (states, actions, "
        f"rewards, next_states, absorbing), got {what}: a bare array holds no actions, "
        "rewards or next states"
    )


def _check_samples(samples: Any) -> Samples:
    if not isinstance(samples, Samples):
        raise DataError(f"samples must be crpi.Samples, got {type(samples).__name__}")
    return samples


def _check_flag(name: str, value: Any) -> None:
    ok = isinstance(value, bool | np.bool_) or (
        isinstance(value, int | np.integer) and value in (0, 1)
    )
    if not ok:
        raise DataError(f"{name} must be True or False, got {value!r}")


def _check_scale(scale: Any, d: int) -> None:
    """The checks of :meth:`StateScaler.fit` on the setting alone (nothing is computed)."""
    if isinstance(scale, str):
        if scale not in ("std", "none"):
            raise DataError(f"scale must be 'std', 'none' or an array, got {scale!r}")
        return
    try:
        factors = np.asarray(scale, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        factors = np.empty(0)
    if factors.shape != (d,) or not np.all(np.isfinite(factors)) or np.any(factors <= 0):
        raise DataError(
            f"scale must be 'std', 'none' or {d} positive finite factors for {d}-D states, "
            f"got {scale!r}"
        )


@dataclass(frozen=True, kw_only=True)
class TrainInfo:
    """What one fit did: :attr:`CRPI.info_`, and the record behind ``train()``'s info dict.

    ``as_dict()`` is that dict (JSON-safe, the keys and order ``train()`` has always
    returned, also stored as ``Policy.training``). ``subset_size``, ``subsample_s`` and
    ``basis_s`` are None for ``lspi-rbf``, which has no subset and no graph; ``as_dict()``
    then leaves the two timings out. Times are in seconds, rounded to the microsecond.
    """

    method: str
    samples: int
    subset_size: int | None
    features: int  # basis features plus the constant column, if any
    lspi_iterations: int
    converged: bool
    seconds: float  # the whole fit after the checks
    features_s: float
    lspi_s: float
    subsample_s: float | None = None  # scaling and subsampling
    basis_s: float | None = None  # graph, Laplacian and eigenvectors

    def as_dict(self) -> dict[str, Any]:
        """The info dict of ``train()``."""
        out: dict[str, Any] = {
            "method": self.method,
            "samples": self.samples,
            "subset_size": self.subset_size,
            "features": self.features,
            "lspi_iterations": self.lspi_iterations,
            "converged": self.converged,
            "seconds": self.seconds,
        }
        for key in ("subsample_s", "basis_s", "features_s", "lspi_s"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        return out

    @classmethod
    def from_dict(cls, info: Mapping[str, Any]) -> TrainInfo:
        """The record of an info dict (``train()``'s, or a loaded policy's ``training``);
        other keys are ignored."""
        names = [f.name for f in fields(cls)]
        missing = [f.name for f in fields(cls) if f.default is MISSING and f.name not in info]
        if missing:
            raise DataError(f"the training info lacks {', '.join(missing)}")
        return cls(**{k: info[k] for k in names if k in info})


class CRPI(BaseEstimator):
    """Learn a policy from :class:`~crpi.Samples` with any of ``METHODS``: a scikit-learn
    style estimator. :func:`train` is a thin wrapper over it (``CRPI(method, ...).fit``,
    then the policy and ``info_.as_dict()``), with the same numbers.

    ``__init__`` only stores the settings, unchanged (so ``get_params``, ``set_params`` and
    ``sklearn.base.clone`` work, also on a ``subsampler`` given as a parameter:
    ``subsampler__n_clusters`` and so on). ``fit`` checks every setting before any
    scaling, clustering or graph work and raises :class:`~crpi.DataError` (a ValueError)
    naming the bad one. The defaults are ``DEFAULTS``: the settings measured best on the
    LSPI inverted pendulum in ``docs/RESULTS.md``.

    Parameters
    ----------
    method : str, default "crpi-kmeans"
        One of ``METHODS``.
    n_subset : int, default 100
        K, the number of centres (kmeans, fcm) or of random samples (random); >= 2.
    n_neighbors : int, default 25
        k of the k-NN graph.
    n_features : int, default 20
        l, the number of proto-value functions (at most the subset size).
    sigma : float or None, default None
        The graph kernel's Gaussian width in squared scaled units; None takes the median
        squared k-NN distance.
    laplacian : str, default "normalized"
        One of ``crpi.graph.LAPLACIANS``.
    extension : str, default "knn"
        The out-of-sample extension, one of ``crpi.basis.EXTENSIONS``.
    delta : float, default 0.1
        The delta-net radius of rpi-trajectory, in scaled units.
    gamma : float, default 0.95
        The discount, in [0, 1).
    ridge : float, default 1e-6
        LSTDQ's ridge, >= 0.
    max_iter : int, default 20
        LSPI's iteration limit.
    tol : float, default 1e-5
        LSPI's tolerance on the weight change, >= 0.
    constant : bool, default True
        Append a constant feature per action.
    scale : "std", "none" or array of shape (d,), default "std"
        The state scaling before any distance (see :class:`~crpi.StateScaler`).
    rbf : str, default "grid"
        lspi-rbf's centres: "grid" (3 per dimension over the data) or "lspi-pendulum".
    add_absorbing : bool, default False
        Add the absorbing next states to the subset.
    seed : int or None, default None
        Seeds the subsampling (K-means init, FCM init, random subset).
    subsampler : Subsampler or None, default None
        A subsampler to reuse, of the method's kind. It is fitted in place: a K-means or
        FCM one warm-starts from the centres it found on the previous fit (the paper's
        episode-to-episode warm start), moved from that fit's scaled units into this
        fit's (the scaler is refitted on every fit). ``clone`` gives an unfitted copy.
        None builds a new one from ``n_subset``/``delta`` and ``seed`` on every fit.
    task : str or None, default None
        The task name recorded in the policy file.

    Attributes
    ----------
    policy_ : Policy
        The greedy policy learned.
    basis_ : PVFBasis or RBFBasis
        Its basis (``policy_.basis``).
    n_iter_ : int
        LSPI iterations run.
    converged_ : bool
        Whether LSPI converged (a :class:`~crpi.ConvergenceWarning` is issued otherwise).
    info_ : TrainInfo
        What the fit did: sizes, iterations, timings.
    subsampler_ : Subsampler or None
        The subsampler fitted (the ``subsampler`` parameter itself when one was given);
        None for lspi-rbf.
    n_features_in_ : int
        The dimension d of the states fitted on.

    Reading one of them before ``fit`` raises ``sklearn.exceptions.NotFittedError``.

    Examples
    --------
    >>> est = CRPI(n_subset=50, seed=0).fit(samples)  # X: the transitions  # doctest: +SKIP
    >>> est.policy_.act(state), est.info_.subset_size  # doctest: +SKIP
    """

    policy_: Policy
    basis_: Basis
    n_iter_: int
    converged_: bool
    info_: TrainInfo
    subsampler_: Subsampler | None
    n_features_in_: int

    _FITTED: ClassVar[tuple[str, ...]] = (
        "policy_",
        "basis_",
        "n_iter_",
        "converged_",
        "info_",
        "subsampler_",
        "n_features_in_",
    )

    def __init__(
        self,
        method: str = "crpi-kmeans",
        *,
        n_subset: int = 100,
        n_neighbors: int = 25,
        n_features: int = 20,
        sigma: float | None = None,
        laplacian: str = "normalized",
        extension: str = "knn",
        delta: float = 0.1,
        gamma: float = 0.95,
        ridge: float = 1e-6,
        max_iter: int = 20,
        tol: float = 1e-5,
        constant: bool = True,
        scale: str | ArrayLike = "std",
        rbf: str = "grid",
        add_absorbing: bool = False,
        seed: int | None = None,
        subsampler: Subsampler | None = None,
        task: str | None = None,
    ) -> None:
        self.method = method
        self.n_subset = n_subset
        self.n_neighbors = n_neighbors
        self.n_features = n_features
        self.sigma = sigma
        self.laplacian = laplacian
        self.extension = extension
        self.delta = delta
        self.gamma = gamma
        self.ridge = ridge
        self.max_iter = max_iter
        self.tol = tol
        self.constant = constant
        self.scale = scale
        self.rbf = rbf
        self.add_absorbing = add_absorbing
        self.seed = seed
        self.subsampler = subsampler
        self.task = task

    if not TYPE_CHECKING:  # hidden from mypy, which would otherwise accept any attribute

        def __getattr__(self, name: str) -> Any:
            if name in CRPI._FITTED:
                raise NotFittedError(
                    f"this CRPI is not fitted yet: call fit(X) before reading {name}"
                )
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _checked(self, samples: Any) -> dict[str, Any]:
        """Every setting checked, nothing computed: the ``DEFAULTS`` keys with their values
        (sigma as a float when given)."""
        _check_samples(samples)
        method = choice("method", self.method, tuple(METHODS))
        p = {key: getattr(self, key) for key in DEFAULTS}
        positive_int("n_subset", p["n_subset"], minimum=2)
        positive_int("n_neighbors", p["n_neighbors"])
        positive_int("n_features", p["n_features"])
        choice("laplacian", p["laplacian"], LAPLACIANS)
        choice("extension", p["extension"], EXTENSIONS)
        positive_float("delta", p["delta"])
        positive_float("ridge", p["ridge"], allow_zero=True)
        if p["sigma"] is not None:
            p["sigma"] = positive_float("sigma", p["sigma"])
        if positive_float("gamma", p["gamma"], allow_zero=True) >= 1.0:
            raise DataError(f"gamma must be in [0, 1), got {p['gamma']!r}")
        positive_int("max_iter", p["max_iter"])
        positive_float("tol", p["tol"], allow_zero=True)
        _check_flag("constant", p["constant"])
        _check_flag("add_absorbing", p["add_absorbing"])
        _check_scale(p["scale"], samples.state_dim)
        choice("rbf", p["rbf"], RBF_GRIDS)
        if method == "lspi-rbf" and p["rbf"] == "lspi-pendulum" and samples.state_dim != 2:
            raise DataError("the lspi-pendulum RBF grid is for 2-D states (angle, rate)")
        if self.seed is not None:
            positive_int("seed", self.seed, minimum=0)
        if self.task is not None and not isinstance(self.task, str):
            raise DataError(f"task must be a string or None, got {self.task!r}")
        sub, sub_name = self.subsampler, METHODS[method]
        if sub is not None:
            if not isinstance(sub, Subsampler):
                raise DataError(
                    f"subsampler must be a crpi Subsampler or None, got {type(sub).__name__}"
                )
            if sub_name is None:
                raise DataError(f"method {method} builds no subset: subsampler must be None")
            if sub.name != sub_name:
                raise DataError(f"method {method} needs a {sub_name} subsampler, got {sub.name}")
        return p

    def fit(self, X: Samples | Mapping[str, ArrayLike], y: None = None) -> Self:
        """Learn the policy from the transitions ``X``; returns ``self``.

        Parameters
        ----------
        X : Samples, or a mapping of its arrays
            The transitions: a :class:`~crpi.Samples`, or a mapping with the arrays
            ``states`` (n, d), ``actions`` (n,), ``rewards`` (n,), ``next_states`` (n, d),
            ``absorbing`` (n,) and optionally ``episode`` (n,), such as
            ``np.load("samples.npz")``. A bare 2-D array is refused (DataError): it holds
            no actions, rewards or next states.
        y : None
            Ignored: the rewards are part of the transitions. Present for the
            scikit-learn API (``fit(X, y=None)``, as unsupervised estimators have).

        Raises :class:`~crpi.DataError` on bad transitions or a bad setting before any
        work is done, and hands on LSPI's :class:`~crpi.ConvergenceWarning` when it did
        not converge.
        """
        return self._fit(as_samples(X), stacklevel=3)

    def _fit(self, samples: Samples, *, stacklevel: int) -> Self:
        """``fit``; LSPI's warnings are attributed ``stacklevel`` frames up (3: the caller
        of the public function that called this)."""
        p = self._checked(samples)
        method, seed = self.method, self.seed
        t0 = time.perf_counter()
        timings: dict[str, float] = {}

        sub_name = METHODS[method]
        basis: Basis
        subset_size: int | None
        subsampler: Subsampler | None = None
        if sub_name is None:
            if p["rbf"] == "lspi-pendulum":
                basis = RBFBasis.lspi_pendulum()
            else:
                basis = RBFBasis.grid(samples.states)
            subset_size = None
            used = {"rbf": p["rbf"]}
        else:
            scaler = StateScaler(p["scale"]).fit(samples.states)
            z = scaler.transform(samples.states)
            subsampler = self.subsampler
            if subsampler is None:
                subsampler = make_subsampler(sub_name, **_subset_params(sub_name, p, seed))
            subsampler.fit(z, scaler=scaler)
            subset = samples.states[subsampler.subset_indices_]
            if p["add_absorbing"] and samples.absorbing.any():
                subset = np.unique(
                    np.vstack([subset, samples.next_states[samples.absorbing]]), axis=0
                )
            timings["subsample_s"] = time.perf_counter() - t0
            if subset.shape[0] < 2:
                raise DataError(f"the subset has {subset.shape[0]} state(s); the graph needs 2")
            n_feat = min(int(p["n_features"]), subset.shape[0])
            basis = PVFBasis.fit(
                subset,
                scaler=scaler,
                n_neighbors=p["n_neighbors"],
                n_features=n_feat,
                laplacian=p["laplacian"],
                extension=p["extension"],
                sigma=p["sigma"],
            )
            timings["basis_s"] = time.perf_counter() - t0 - timings["subsample_s"]
            subset_size = int(subset.shape[0])
            used = {
                k: p[k]
                for k in (
                    "n_subset",
                    "n_neighbors",
                    "laplacian",
                    "extension",
                    "scale",
                    "add_absorbing",
                )
            }
            used["n_features"] = n_feat
            used["sigma"] = p["sigma"]  # None: the median rule (the value taken is in the basis)
            if sub_name == "trajectory":
                used["delta"] = p["delta"]
                used.pop("n_subset")
            if not isinstance(used["scale"], str):
                used["scale"] = [float(v) for v in np.ravel(used["scale"])]

        t1 = time.perf_counter()
        phi, phi_next = _features(basis, samples, bool(p["constant"]))
        timings["features_s"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            result = lspi(
                phi,
                samples.actions,
                samples.rewards,
                phi_next,
                samples.absorbing,
                samples.n_actions,
                gamma=p["gamma"],
                ridge=p["ridge"],
                max_iter=p["max_iter"],
                tol=p["tol"],
                chunk_size=CHUNK,
            )
        for w in caught:  # hand every warning on, once, attributed to our caller
            warnings.warn(w.message, w.category, stacklevel=stacklevel)
        timings["lspi_s"] = time.perf_counter() - t2
        used.update({k: p[k] for k in ("gamma", "ridge", "max_iter", "tol", "constant")})
        used["seed"] = seed
        info = TrainInfo(
            method=method,
            samples=len(samples),
            subset_size=subset_size,
            features=int(phi.shape[1]),
            lspi_iterations=result.n_iter,
            converged=result.converged,
            seconds=round(time.perf_counter() - t0, 6),
            **{k: round(v, 6) for k, v in timings.items()},
        )
        self.policy_ = Policy(
            basis,
            result.weights,
            constant=bool(p["constant"]),
            method=method,
            params=used,
            training=info.as_dict(),
            task=self.task,
        )
        self.basis_ = basis
        self.n_iter_ = int(result.n_iter)
        self.converged_ = bool(result.converged)
        self.info_ = info
        self.subsampler_ = subsampler
        self.n_features_in_ = int(samples.state_dim)
        return self


def train(
    samples: Samples,
    method: str = "crpi-kmeans",
    *,
    seed: int | None = None,
    subsampler: Subsampler | None = None,
    task: str | None = None,
    **overrides: Any,
) -> tuple[Policy, dict[str, Any]]:
    """Learn a policy from ``samples``: a thin wrapper over :class:`CRPI`.

    ``train(samples, method, seed=s, **overrides)`` is
    ``CRPI(method, seed=s, **overrides).fit(samples)``, returning ``policy_`` and
    ``info_.as_dict()``: the same policy, bit for bit.

    Parameters
    ----------
    samples : Samples
    method : str
        One of ``METHODS``.
    seed : int, optional
        Seeds the subsampling (K-means init, FCM init, random subset).
    subsampler : Subsampler, optional
        A subsampler to reuse: a K-means or FCM one warm-starts from the centres it found
        on the previous call (the paper's episode-to-episode warm start), moved from that
        call's scaled units into this call's (the scaler is refitted on every call).
    task : str, optional
        The task name recorded in the policy file.
    **overrides
        Any key of ``DEFAULTS`` (see :class:`CRPI` for each): n_subset (K), n_neighbors
        (k), n_features (l), sigma, laplacian, extension, delta (trajectory), gamma, ridge,
        max_iter, tol, constant, scale ("std", "none" or per-dimension factors), rbf
        ("grid" or "lspi-pendulum"), add_absorbing. A value of None means the default.

    Returns
    -------
    (Policy, info) where info is a JSON-safe dict (:meth:`TrainInfo.as_dict`): method,
    samples, subset_size, features, lspi_iterations, converged, seconds, and the timing of
    each stage.
    """
    _check_samples(samples)
    choice("method", method, tuple(METHODS))
    unknown = set(overrides) - set(DEFAULTS)
    if unknown:
        raise DataError(f"unknown training parameter(s): {', '.join(sorted(unknown))}")
    settings = {k: v for k, v in overrides.items() if v is not None}
    est = CRPI(method, seed=seed, subsampler=subsampler, task=task, **settings)
    est._fit(samples, stacklevel=3)
    return est.policy_, est.info_.as_dict()
