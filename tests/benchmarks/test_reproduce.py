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


def test_p3at_track_reports_steps_and_a_path_that_ends_on_the_goal() -> None:
    from benchmarks.reproduce import P3AT_CAP, _Fixed, p3at_track

    steps, path = p3at_track(_Fixed(0), seed=0)
    assert steps is not None and 0 < steps < P3AT_CAP
    assert len(path) == steps + 1 and path[0] == (0.0, 0.0)
    assert abs(path[-1][1] - 1.0) < 0.005  # in the band at the end
    assert path[-1][0] > 1.0  # it drove on along x at v = 0.2 m/s
    slow, _ = p3at_track(_Fixed(2), seed=0)
    assert slow is None or slow > steps  # the most damped gain set gets there later


@pytest.mark.slow
def test_quick_reproduction_runs_and_prints_its_json(cli_env) -> None:
    """The benchmark itself, as CI's slow marker runs it (about 4 minutes on 2 cores)."""
    import json
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.reproduce", "--quick", "--no-write"],
        capture_output=True,
        text=True,
        env=cli_env,
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["params"]["quick"] and out["params"]["runs"] == 10
    for s in out["summary"].values():
        assert s["runs"] == 10 and len(s["median"]) == len(out["params"]["episodes"])
    assert set(out["p3at"]) >= {"crpi-kmeans Z=342", "rpi-random Z=692"}
