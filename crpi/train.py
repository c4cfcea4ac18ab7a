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

Defaults (``DEFAULTS``) are the settings measured best on the LSPI inverted pendulum in
``docs/RESULTS.md``; every one can be overridden.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crpi._validation import choice, positive_float, positive_int
from crpi.basis import EXTENSIONS, Basis, PVFBasis, RBFBasis
from crpi.errors import ConvergenceWarning, DataError
from crpi.graph import LAPLACIANS
from crpi.lspi import lspi
from crpi.policy import Policy
from crpi.samples import Samples
from crpi.scaling import StateScaler
from crpi.subsampling import Subsampler, make_subsampler

__all__ = ["DEFAULTS", "METHODS", "train"]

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


def train(
    samples: Samples,
    method: str = "crpi-kmeans",
    *,
    seed: int | None = None,
    subsampler: Subsampler | None = None,
    task: str | None = None,
    **overrides: Any,
) -> tuple[Policy, dict[str, Any]]:
    """Learn a policy from ``samples``.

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
        Any key of ``DEFAULTS``: n_subset (K), n_neighbors (k), n_features (l), sigma (the
        graph kernel's Gaussian width in squared scaled units; None, the default, takes the
        median squared k-NN distance), laplacian, extension, delta (trajectory), gamma,
        ridge, max_iter, tol, constant, scale ("std", "none" or per-dimension factors), rbf
        ("grid" or "lspi-pendulum"), add_absorbing. A value of None means the default.

    Returns
    -------
    (Policy, info) where info is a JSON-safe dict: method, samples, subset_size, features,
    lspi_iterations, converged, seconds, and the timing of each stage.
    """
    if not isinstance(samples, Samples):
        raise DataError(f"samples must be crpi.Samples, got {type(samples).__name__}")
    choice("method", method, tuple(METHODS))
    unknown = set(overrides) - set(DEFAULTS)
    if unknown:
        raise DataError(f"unknown training parameter(s): {', '.join(sorted(unknown))}")
    p = {**DEFAULTS, **{k: v for k, v in overrides.items() if v is not None}}
    positive_int("n_subset", p["n_subset"], minimum=2)
    positive_int("n_neighbors", p["n_neighbors"])
    positive_int("n_features", p["n_features"])
    choice("laplacian", p["laplacian"], LAPLACIANS)
    choice("extension", p["extension"], EXTENSIONS)
    positive_float("delta", p["delta"])
    positive_float("ridge", p["ridge"], allow_zero=True)
    if p["sigma"] is not None:
        p["sigma"] = positive_float("sigma", p["sigma"])
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    sub_name = METHODS[method]
    basis: Basis
    subset_size: int | None
    if sub_name is None:
        if p["rbf"] == "lspi-pendulum":
            if samples.state_dim != 2:
                raise DataError("the lspi-pendulum RBF grid is for 2-D states (angle, rate)")
            basis = RBFBasis.lspi_pendulum()
        elif p["rbf"] == "grid":
            basis = RBFBasis.grid(samples.states)
        else:
            raise DataError(f"rbf must be 'grid' or 'lspi-pendulum', got {p['rbf']!r}")
        subset_size = None
        used = {"rbf": p["rbf"]}
    else:
        scaler = StateScaler(p["scale"]).fit(samples.states)
        z = scaler.transform(samples.states)
        if subsampler is None:
            subsampler = make_subsampler(sub_name, **_subset_params(sub_name, p, seed))
        elif subsampler.name != sub_name:
            raise DataError(f"method {method} needs a {sub_name} subsampler, got {subsampler.name}")
        subsampler.fit(z, scaler=scaler)
        subset = samples.states[subsampler.subset_indices_]
        if p["add_absorbing"] and samples.absorbing.any():
            subset = np.unique(np.vstack([subset, samples.next_states[samples.absorbing]]), axis=0)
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
            for k in ("n_subset", "n_neighbors", "laplacian", "extension", "scale", "add_absorbing")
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
        warnings.warn(w.message, w.category, stacklevel=2)
    timings["lspi_s"] = time.perf_counter() - t2
    used.update({k: p[k] for k in ("gamma", "ridge", "max_iter", "tol", "constant")})
    used["seed"] = seed
    info: dict[str, Any] = {
        "method": method,
        "samples": len(samples),
        "subset_size": subset_size,
        "features": int(phi.shape[1]),
        "lspi_iterations": result.n_iter,
        "converged": result.converged,
        "seconds": round(time.perf_counter() - t0, 6),
        **{k: round(v, 6) for k, v in timings.items()},
    }
    policy = Policy(
        basis,
        result.weights,
        constant=bool(p["constant"]),
        method=method,
        params=used,
        training=info,
        task=task,
    )
    return policy, info
