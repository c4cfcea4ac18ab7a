"""The checks :class:`crpi.CRPI` makes before any work: the transitions ``X`` it is given,
and every setting. Each raises :class:`~crpi.DataError` naming what is wrong."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from crpi._validation import choice, positive_float, positive_int
from crpi.basis import EXTENSIONS
from crpi.errors import DataError
from crpi.graph import LAPLACIANS
from crpi.samples import SAMPLE_FIELDS, Samples
from crpi.subsampling import METHODS, Subsampler

__all__ = ["RBF_GRIDS", "as_samples", "check_samples", "check_settings"]

#: The centres lspi-rbf can take (``rbf``).
RBF_GRIDS = ("grid", "lspi-pendulum")


def as_samples(X: Any) -> Samples:
    """``X`` of :meth:`CRPI.fit` as :class:`Samples`: itself, or built from a mapping of its
    arrays; anything else is a DataError that says what arrived."""
    from scipy import sparse

    if isinstance(X, Samples):
        return X
    if isinstance(X, Mapping) and not sparse.issparse(X):  # a dok matrix is a dict
        missing = [k for k in SAMPLE_FIELDS if k not in X]
        if missing:
            raise DataError(
                f"X as a mapping needs the arrays {', '.join(SAMPLE_FIELDS)}; it lacks "
                f"{', '.join(missing)}"
            )
        episode = X["episode"] if "episode" in X else None
        return Samples(**{k: X[k] for k in SAMPLE_FIELDS}, episode=episode)
    what = type(X).__name__
    shape = getattr(X, "shape", None)
    if shape is not None:
        kind = "a scipy sparse matrix" if sparse.issparse(X) else "an array"
        what = f"{kind} of dtype {getattr(X, 'dtype', '?')} and shape {tuple(shape)}"
    raise DataError(
        f"X must be transitions, a crpi.Samples or a mapping of its arrays "
        f"({', '.join(SAMPLE_FIELDS)}), got {what}: a bare array holds no actions, "
        "rewards or next states"
    )


def check_samples(samples: Any) -> Samples:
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


def check_settings(est: Any, samples: Any, keys: Iterable[str]) -> dict[str, Any]:
    """Every setting of the estimator ``est`` (a :class:`crpi.CRPI`) checked against
    ``samples``, nothing computed: the settings ``keys`` (``crpi.DEFAULTS``'s) with their
    values, sigma as a float when given."""
    check_samples(samples)
    method = choice("method", est.method, tuple(METHODS))
    p = {key: getattr(est, key) for key in keys}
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
    if METHODS[method] is None and p["rbf"] == "lspi-pendulum" and samples.state_dim != 2:
        raise DataError("the lspi-pendulum RBF grid is for 2-D states (angle, rate)")
    if est.seed is not None:
        positive_int("seed", est.seed, minimum=0)
    if est.task is not None and not isinstance(est.task, str):
        raise DataError(f"task must be a string or None, got {est.task!r}")
    sub, sub_name = est.subsampler, METHODS[method]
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
