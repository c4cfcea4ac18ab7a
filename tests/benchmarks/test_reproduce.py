"""benchmarks.reproduce: the same sweep on joblib and on a local two-worker Dask cluster."""

from __future__ import annotations

import os

import pytest

from benchmarks.reproduce import run_sweep, summarise, variants

distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed")


def small_jobs() -> list:
    chosen = [v for v in variants(quick=True) if v[1] in ("crpi-kmeans", "lspi-rbf")][:2]
    return [(seed, label, method, kw, (20, 50)) for label, method, kw in chosen for seed in (0, 1)]


def test_dask_cluster_gives_the_same_results_as_joblib(monkeypatch, repo_root) -> None:
    jobs = small_jobs()
    assert {j[2] for j in jobs} == {"crpi-kmeans", "lspi-rbf"} and len(jobs) == 4
    local = run_sweep(jobs, n_jobs=2)
    # The workers are separate processes: they import benchmarks.reproduce from the repo.
    monkeypatch.setenv("PYTHONPATH", str(repo_root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        remote = run_sweep(jobs, scheduler=cluster.scheduler_address)
    assert [r["steps"] for r in remote] == [r["steps"] for r in local]
    assert [(r["seed"], r["variant"]) for r in remote] == [(j[0], j[1]) for j in jobs]
    summary = summarise(local, (20, 50))
    for s in summary.values():
        assert s["runs"] == 2 and len(s["median"]) == 2
        assert all(0 <= m <= 3000 for m in s["median"])
