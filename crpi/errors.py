"""Exceptions and warnings raised by :mod:`crpi`.

The tree is short on purpose (as cantools does it): every error the library raises on bad
input is a :class:`CRPIError`, and each concrete error also inherits the built-in that
describes it best, so callers may catch either.
"""

from __future__ import annotations

from sklearn.exceptions import ConvergenceWarning as _SklearnConvergenceWarning

__all__ = [
    "CRPIError",
    "ConvergenceWarning",
    "DataError",
    "DisconnectedGraphWarning",
    "PolicyFileError",
    "SingularExtensionWarning",
]


class CRPIError(Exception):
    """Base class of every error raised by crpi on bad input."""


class DataError(CRPIError, ValueError):
    """Samples, states or parameters that do not have the expected shape or values."""


class PolicyFileError(CRPIError, ValueError):
    """A policy or samples file that cannot be read: missing, truncated, wrong version, ..."""


class ConvergenceWarning(_SklearnConvergenceWarning):
    """An iterative solver (LSPI, FCM) stopped at its iteration limit without converging.

    It subclasses scikit-learn's warning so that one filter silences both.
    """


class DisconnectedGraphWarning(UserWarning):
    """The k-NN graph has more than one connected component.

    Its Laplacian then has one zero eigenvalue per component, and the smoothest
    eigenvectors are component indicators rather than smooth functions.
    """


class SingularExtensionWarning(RuntimeWarning):
    """The combinatorial Nystrom extension phi(x) = sum_y k(x,y) phi(y) / (d(x) - lambda) met
    a state whose degree d(x) equals an eigenvalue lambda (to a relative 1e-8), where the
    formula divides zero by zero; those features took the documented safe value instead (see
    :class:`crpi.PVFBasis`). Issued once per evaluation call.
    """
