"""Fixtures of the crpi tests: spies on what the clustering subsamplers start from."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from sklearn.cluster import KMeans

import crpi.subsampling


@pytest.fixture
def cluster_inits(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every initialisation the K-means and FCM subsamplers hand to their solver, in order:
    the ``init`` KMeans was fitted with (a copy of the array, or "k-means++") and the
    ``init_centers`` given to FCM (a copy, or None)."""
    seen: list[Any] = []

    class SpyKMeans(KMeans):
        def fit(self, X: Any, y: Any = None, sample_weight: Any = None) -> Any:
            init = self.init
            seen.append(init if isinstance(init, str) else np.array(init, copy=True))
            return super().fit(X, y, sample_weight)

    real_fcm = crpi.subsampling._fuzzy_cmeans

    def spy_fcm(*args: Any, **kwargs: Any) -> Any:
        init = kwargs.get("init_centers")
        seen.append(None if init is None else np.array(init, copy=True))
        return real_fcm(*args, **kwargs)

    monkeypatch.setattr(crpi.subsampling, "KMeans", SpyKMeans)
    monkeypatch.setattr(crpi.subsampling, "_fuzzy_cmeans", spy_fcm)
    return seen
