"""Fuzzy C-means (Bezdek), vectorised: eqs. 16-20 of Xu et al. (2014), Algorithm 3."""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from crpi._threads import one_blas_thread
from crpi._validation import as_2d_float, positive_float, positive_int
from crpi.errors import ConvergenceWarning, DataError

__all__ = ["FCMResult", "fcm_objective", "fuzzy_cmeans", "memberships"]

# Squared distances are floored at _EPS**2 so that a point sitting on a centre gets a
# finite, dominant membership instead of a division by zero; scikit-fuzzy floors the same way.
_EPS = np.finfo(np.float64).eps
# Rows per block are chosen so that a (block, c) float64 temporary holds about this many
# elements (256 KiB), small enough to stay in a core's L2 cache.
_BLOCK_ELEMS = 65536


@dataclass
class FCMResult:
    """The outcome of :func:`fuzzy_cmeans`.

    Attributes
    ----------
    centers : array of shape (c, d)
        The centres v_k of eq. 18 from which the final memberships were computed.
    u : array of shape (c, N)
        The final fuzzy partition U, columns summing to 1 (eq. 17).
    objective : list of float
        J(U(j), v(j)) of eq. 16 at every iteration, for the partition U(j) computed from the
        centres v(j); it never increases. The last entry is J(u, centers).
    n_iter : int
        Iterations run.
    converged : bool
        True when ||U(j+1) - U(j)||_F fell below the tolerance before ``max_iter``.
    """

    centers: NDArray[np.float64]
    u: NDArray[np.float64]
    objective: list[float] = field(default_factory=list)
    n_iter: int = 0
    converged: bool = False


def _sq_distances(
    x: NDArray[np.float64],
    xx: NDArray[np.float64],
    v: NDArray[np.float64],
    out: NDArray[np.float64],
) -> NDArray[np.float64]:
    """||x_i - v_k||^2 into ``out`` (N, c) through the expansion |x|^2 - 2 x.v + |v|^2.

    The expansion is one BLAS call; cancellation can make a tiny distance negative, so the
    result is floored at eps^2 (see _EPS).
    """
    np.matmul(x, v.T, out=out)
    out *= -2.0
    out += xx[:, None]
    out += np.einsum("ij,ij->i", v, v)[None, :]
    np.maximum(out, _EPS * _EPS, out=out)
    return out


def _memberships_from_sq(d2: NDArray[np.float64], b: float, out: NDArray[np.float64]) -> None:
    """Eqs. 19-20: u_ki = 1 / sum_j (d_ki / d_ji)^(2/(b-1)), written as a normalised power.

    With d2 = d^2, (d_ki/d_ji)^(2/(b-1)) = (d2_ki/d2_ji)^(1/(b-1)), so
    u_ki = d2_ki^(-1/(b-1)) / sum_j d2_ji^(-1/(b-1)). For b = 2 the power is a reciprocal,
    which is several times cheaper than a general power.
    """
    if b == 2.0:
        np.reciprocal(d2, out=out)
    else:
        np.power(d2, -1.0 / (b - 1.0), out=out)
    out /= out.sum(axis=1, keepdims=True)


def memberships(x: ArrayLike, centers: ArrayLike, b: float = 2.0) -> NDArray[np.float64]:
    """The FCM memberships (c, N) of points ``x`` (N, d) to fixed ``centers`` (c, d)."""
    xa = as_2d_float("x", x)
    v = as_2d_float("centers", centers, n_cols=xa.shape[1])
    d2 = np.empty((xa.shape[0], v.shape[0]))
    _sq_distances(xa, np.einsum("ij,ij->i", xa, xa), v, d2)
    u = np.empty_like(d2)
    _memberships_from_sq(d2, float(b), u)
    return u.T.copy()


def fcm_objective(x: ArrayLike, u: ArrayLike, centers: ArrayLike, b: float = 2.0) -> float:
    """J(U, v) = sum_i sum_k u_ki^b ||x_i - v_k||^2 (eq. 16), with u of shape (c, N)."""
    xa = as_2d_float("x", x)
    v = as_2d_float("centers", centers, n_cols=xa.shape[1])
    ua = np.asarray(u, dtype=np.float64)
    d2 = np.empty((xa.shape[0], v.shape[0]))
    _sq_distances(xa, np.einsum("ij,ij->i", xa, xa), v, d2)
    return float(np.sum(ua.T**b * d2))


def fuzzy_cmeans(
    x: ArrayLike,
    n_clusters: int,
    *,
    b: float = 2.0,
    tol: float = 1e-5,
    max_iter: int = 300,
    init: ArrayLike | None = None,
    init_centers: ArrayLike | None = None,
    seed: int | np.random.Generator | None = None,
) -> FCMResult:
    """Fuzzy C-means clustering.

    Parameters
    ----------
    x : array of shape (N, d)
        The points (already scaled).
    n_clusters : int
        c, the number of clusters.
    b : float, default 2.0
        The weighting exponent, 1 < b.
    tol : float, default 1e-5
        mu: stop when the Frobenius norm ||U(j+1) - U(j)|| falls below it (scikit-fuzzy's
        ``error`` is the same test).
    max_iter : int, default 300
        T, the iteration limit; reaching it warns with :class:`ConvergenceWarning`.
    init : array of shape (c, N), optional
        An initial partition U(0); columns are normalised to sum to 1.
    init_centers : array of shape (c, d), optional
        Initial centres (the warm start from a previous fit); U(0) is their memberships.
    seed : int or Generator, optional
        Draws a random U(0) when neither ``init`` nor ``init_centers`` is given.
    """
    return _fuzzy_cmeans(
        x,
        n_clusters,
        b=b,
        tol=tol,
        max_iter=max_iter,
        init=init,
        init_centers=init_centers,
        seed=seed,
        keep_u=True,
    )


def _fuzzy_cmeans(x: ArrayLike, n_clusters: int, **kw: Any) -> FCMResult:
    """:func:`_fcm` with BLAS on one thread: its products are small ((block, d + 2) by
    (d + 2, c)), a second thread gains little on them, and on a loaded machine OpenBLAS's
    threads wait on each other (measured: 100 iterations on 25,000 x 2 points, c=100,
    4.2 s with 2 threads and 2.7 s with 1, with the 2 cores shared). Results do not change."""
    with one_blas_thread():
        return _fcm(x, n_clusters, **kw)


def _fcm(
    x: ArrayLike,
    n_clusters: int,
    *,
    b: float,
    tol: float,
    max_iter: int,
    init: ArrayLike | None,
    init_centers: ArrayLike | None,
    seed: int | np.random.Generator | None,
    keep_u: bool,
) -> FCMResult:
    """:func:`fuzzy_cmeans`; with ``keep_u=False`` the (c, N) final partition is not formed
    (``u`` is then empty, shape (c, 0)) and memory stays O(N d + c d) throughout."""
    xa = as_2d_float("x", x)
    n, d = xa.shape
    c = positive_int("n_clusters", n_clusters)
    if c > n:
        raise DataError(f"n_clusters={c} exceeds the number of points {n}")
    b = positive_float("b", b)
    if b <= 1.0:
        raise DataError(f"the FCM exponent b must be > 1, got {b}")
    tol = positive_float("tol", tol)
    max_iter = positive_int("max_iter", max_iter)
    if init is not None and init_centers is not None:
        raise DataError("give init or init_centers, not both")

    xx = np.einsum("ij,ij->i", xa, xa)
    # U(0) is never stored whole: it is read twice (for the first centres, and for the first
    # change ||U(1) - U(0)||), so u0_rows makes any block of its rows, (N, c) transposed,
    # from the given partition, from the initial centres, or by replaying the random stream.
    u0: NDArray[np.float64] | None = None
    v0: NDArray[np.float64] | None = None
    rng: np.random.Generator | None = None
    if init is not None:
        u0 = np.asarray(init, dtype=np.float64)
        if u0.shape != (c, n):
            raise DataError(f"init must have shape ({c}, {n}), got {u0.shape}")
        if np.any(u0 < 0) or not np.all(np.isfinite(u0)):
            raise DataError("init must hold finite non-negative memberships")
    elif init_centers is not None:
        v0 = as_2d_float("init_centers", init_centers, n_cols=d)
        if v0.shape[0] != c:
            raise DataError(f"init_centers must have {c} rows, got {v0.shape[0]}")
    else:
        rng = np.random.default_rng(seed)
    replay = None if rng is None else copy.deepcopy(rng)

    def u0_rows(s0: int, e0: int, out: NDArray[Any], gen: np.random.Generator | None) -> None:
        """Rows s0:e0 of U(0) (transposed, rows summing to 1) into ``out``; random rows come
        from ``gen``, which must be at row s0 of the stream."""
        if u0 is not None:
            out[:] = u0[:, s0:e0].T
            out /= np.maximum(out.sum(axis=1, keepdims=True), _EPS)
        elif v0 is not None:
            _memberships_from_sq(_sq_distances(xa[s0:e0], xx[s0:e0], v0, out), b, out)
        else:
            if gen is None:  # pragma: no cover - an internal invariant
                raise RuntimeError("U(0) rows asked without their random stream")
            out[:] = gen.random((e0 - s0, c))
            out /= out.sum(axis=1, keepdims=True)

    # The iteration keeps memberships unnormalised: u_ki = r_ki / S_i with
    # r_ki = d2_ki^(-1/(b-1)) and S_i = sum_k r_ki (eqs. 19-20). Everything the next steps
    # need follows from r and S without ever dividing the (N, c) array:
    #   eq. 18 sums:  sum_i u_ki^b x_i = (r^b)^T (x / S^b),  sum_i u_ki^b = (r^b)^T (1 / S^b);
    #   eq. 16:       J(U(j+1), v(j+1)) = sum_i sum_k u_ki^b d2_ki = sum_i S_i^(1-b),
    #                 because r^b d2 = r; so the objective costs nothing per iteration;
    #   the change:   ||U(j+1) - U(j)||^2 = sum U(j+1)^2 - 2 U(j+1).U(j) + sum U(j)^2, where
    #                 for b = 2 sum U(j+1)^2 is the sum of the eq. 18 weights.
    # Rows go in blocks whose (block, c) temporaries stay in cache, and squared distances come
    # from one matmul of augmented rows [x, |x|^2, 1] . [-2v, 1, |v|^2]. J(U(j+1), v(j+1))
    # never increases: each half-step of the alternation minimises J in one argument.
    #
    # No (N, c) array is kept between iterations: U(j-1), needed only for the change, is
    # recomputed block by block from the previous centres, in cache. That costs less than
    # streaming a stored copy through memory, and memory stays O(N + c) beyond U(0).
    s_old = np.ones(n)  # U(0) is normalised: S = 1
    s_new = np.empty_like(s_old)
    blk = max(64, min(n, _BLOCK_ELEMS // c))
    bounds = [(s0, min(s0 + blk, n)) for s0 in range(0, n, blk)]
    xaug = np.empty((n, d + 2))
    xaug[:, :d] = xa
    xaug[:, d] = xx
    xaug[:, d + 1] = 1.0
    vaug = np.empty((d + 2, c))
    ones_c = np.ones(c)
    # Squared distances are floored at eps^2 (distances at eps), as scikit-fuzzy does: a
    # point on a centre gets a finite, dominant membership, and r = 1/d2 stays finite.
    floor = _EPS**2
    xw = xa
    rn_buf = np.empty((min(blk, n), c))
    ro_buf = np.empty_like(rn_buf)
    u0_buf = np.empty_like(rn_buf)
    rhs_buf = np.empty((min(blk, n), d + 1))
    vaug_old = np.empty_like(vaug)

    def inv_sq_dist(s0: int, e0: int, va: NDArray[Any], out: NDArray[Any]) -> NDArray[Any]:
        """r = d2^(-1/(b-1)) (eqs. 19-20 before normalising) for rows s0:e0, into ``out``."""
        np.matmul(xaug[s0:e0], va, out=out)
        np.maximum(out, floor, out=out)
        if b == 2.0:
            return np.reciprocal(out, out=out)
        return np.power(out, -1.0 / (b - 1.0), out=out)

    def powb(src: NDArray[Any], out: NDArray[Any]) -> NDArray[Any]:
        return np.multiply(src, src, out=out) if b == 2.0 else np.power(src, b, out=out)

    def accumulate(rb: NDArray[Any], sb: NDArray[Any], s0: int, sums: NDArray[Any]) -> None:
        """sums (c, d+1) += (r^b)^T [x / S^b, 1 / S^b] over one block."""
        m = rb.shape[0]
        rhs = rhs_buf[:m]
        inv = 1.0 / sb**b
        np.multiply(xw[s0 : s0 + m], inv[:, None], out=rhs[:, :d])
        rhs[:, d] = inv
        sums += rb.T @ rhs

    def sweep(from_u0: bool) -> tuple[float, float, float, NDArray[np.float64]]:
        """v(j) -> U(j), block by block: (J, the cross term U(j).U(j-1), sum U(j)^2, and
        the eq. 18 sums for v(j+1))."""
        gen = copy.deepcopy(replay) if from_u0 else None
        jval = cross = sum_u2 = 0.0
        sums = np.zeros((c, d + 1), dtype=np.float64)
        for s0, e0 in bounds:
            m = e0 - s0
            rn = inv_sq_dist(s0, e0, vaug, rn_buf[:m])
            sn = s_new[s0:e0]
            np.matmul(rn, ones_c, out=sn)
            jval += float(np.sum(sn ** (1.0 - b)))
            # U(j).U(j-1) row by row: (r_new . r_old)_i / (S_new_i S_old_i).
            if from_u0:
                ro = ro_buf[:m]
                u0_rows(s0, e0, ro, gen)
            else:
                ro = inv_sq_dist(s0, e0, vaug_old, ro_buf[:m])
            rowdot = np.einsum("ij,ij->i", rn, ro)
            cross += float(np.dot(rowdot, 1.0 / (sn * s_old[s0:e0])))
            rb = powb(rn, ro_buf[:m])
            if b != 2.0:
                sum_u2 += float(np.dot(np.einsum("ij,ij->i", rn, rn), 1.0 / sn**2))
            accumulate(rb, sn, s0, sums)
        if b == 2.0:
            sum_u2 = float(sums[:, d].sum())
        return jval, cross, sum_u2, sums

    sums0 = np.zeros((c, d + 1), dtype=np.float64)
    sum_u2_old = 0.0
    for s0, e0 in bounds:
        ub = u0_buf[: e0 - s0]
        u0_rows(s0, e0, ub, rng)
        sum_u2_old += float(np.dot(ub.ravel(), ub.ravel()))
        rb0 = powb(ub, rn_buf[: e0 - s0])
        accumulate(rb0, s_old[s0:e0], s0, sums0)
    objective: list[float] = []
    converged = False
    n_iter = 0
    centers = sums0[:, :d] / np.maximum(sums0[:, d], floor)[:, None]
    for n_iter in range(1, max_iter + 1):
        vaug[:d] = -2.0 * centers.T
        vaug[d] = 1.0
        vaug[d + 1] = np.einsum("ij,ij->i", centers, centers)
        jval, cross, sum_u2_new, next_sums = sweep(n_iter == 1)
        objective.append(jval)
        # The identity's rounding is ~1e-16 of sum U^2, far under any useful tolerance.
        change = np.sqrt(max(sum_u2_new - 2.0 * cross + sum_u2_old, 0.0))
        vaug_old[...] = vaug
        s_old, s_new = s_new, s_old
        sum_u2_old = sum_u2_new
        if change < tol:
            converged = True
            break
        if n_iter == max_iter:
            break  # keep the centres that produced the final memberships
        centers = next_sums[:, :d] / np.maximum(next_sums[:, d], floor)[:, None]
    # The final memberships, from the centres that produced them (one more pass, block by
    # block into the (c, N) result).
    u_out = np.empty((c, n if keep_u else 0))
    if keep_u:
        for s0, e0 in bounds:
            ub = u0_buf[: e0 - s0]
            _memberships_from_sq(_sq_distances(xa[s0:e0], xx[s0:e0], centers, ub), b, ub)
            u_out[:, s0:e0] = ub.T
    if not converged:
        warnings.warn(
            f"fuzzy C-means stopped at max_iter={max_iter} before the membership change fell "
            f"below tol={tol}; raise max_iter or tol",
            ConvergenceWarning,
            stacklevel=2,
        )
    return FCMResult(
        centers=np.asarray(centers, dtype=np.float64),
        u=u_out,
        objective=objective,
        n_iter=n_iter,
        converged=converged,
    )
