"""What one fit of :class:`crpi.CRPI` did: :class:`TrainInfo`, ``CRPI.info_``, and the info
dict of :func:`crpi.train` (``TrainInfo.as_dict``), also stored as ``Policy.training``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, dataclass, fields
from typing import Any

from crpi.errors import DataError

__all__ = ["TrainInfo"]


@dataclass(frozen=True, kw_only=True)
class TrainInfo:
    """What one fit did: :attr:`CRPI.info_`, and the record behind ``train()``'s info dict.

    ``as_dict()`` is that dict (JSON-safe; method, samples, subset_size, features,
    lspi_iterations, converged, seconds, then the timings of the stages; also stored as
    ``Policy.training``). ``subset_size``, ``subsample_s`` and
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
