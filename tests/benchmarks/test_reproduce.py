"""benchmarks.reproduce: the same sweep on joblib and on a local Dask cluster; the cart-pole
and rig sections at tiny sizes; ``--sections``."""

from __future__ import annotations

import os

import numpy as np
import pytest

from benchmarks.reproduce import run_sweep, summarise, variants

distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed")


def small_jobs() -> list:
    chosen = [v for v in variants(quick=True) if v[1] in ("crpi-kmeans", "lspi-rbf")][:2]
    return [(seed, label, method, kw, (20, 50)) for label, method, kw in chosen for seed in (0, 1)]


def test_dask_cluster_gives_the_same_results_as_joblib(monkeypatch, repo_root) -> None:
    jobs = small_jobs()
    assert {j[2] for j in jobs} == {"crpi-kmeans", "lspi-rbf"} and len(jobs) == 4
    # One cart-pole job too (its 6-tuple form), on the same cluster.
    fcm = next(v for v in variants(True, task="cartpole") if v[1] == "crpi-fcm")
    jobs.append((0, *fcm, (10, 20), "cartpole-box"))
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
    assert remote[-1]["task"] == "cartpole-box" and remote[-1]["samples"] == local[-1]["samples"]
    summary = summarise(local[:4], (20, 50))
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
    """The benchmark itself, as CI's slow marker runs it (about 7 minutes on 2 cores)."""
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
    assert set(out["cartpole"]["summary"]) == {"cartpole-paper", "cartpole-box"}
    assert out["rig"]["params"]["runs"] == 4 and len(out["rig"]["summary"]) == 4


# ------------------------------------------------------------- the cart-pole and rig sections
def test_cartpole_curves_at_tiny_size_summarise_and_render(tmp_path) -> None:
    from benchmarks.reproduce import (
        CARTPOLE_CAP,
        cartpole_figure,
        cartpole_section,
        cartpole_table,
    )

    cp = cartpole_section(2, True, n_jobs=1, protocols=("cartpole-paper",), episodes=(10, 20))
    labels = [v[0] for v in variants(True, task="cartpole")]
    assert list(cp["summary"]["cartpole-paper"]) == labels
    assert "lspi-rbf (3^4 grid + constant)" in labels  # the 4-D grid, not the pendulum's basis
    assert len(cp["runs"]) == 2 * len(labels)
    for r in cp["runs"]:
        assert r["task"] == "cartpole-paper" and len(r["steps"]) == 2
        assert all(0 <= s <= CARTPOLE_CAP for s in r["steps"])
        n10, n20 = r["samples"]
        assert 10 <= n10 < n20  # at least one transition per episode, more with more episodes
    # The paper's +-0.05 starts: a random episode lasts a few steps, not ~30.
    assert 10 * 3 < cp["mean_samples"]["cartpole-paper"][1] < 20 * 30
    for s in cp["summary"]["cartpole-paper"].values():
        assert s["runs"] == 2 and s["q25"][0] <= s["median"][0] <= s["q75"][0]
    # Seeded: the same job gives the same curve.
    from benchmarks.reproduce import _job

    again = _job(
        (1, labels[0], variants(True, task="cartpole")[0][1], variants(True, task="cartpole")[0][2],
         (10, 20), "cartpole-paper")
    )  # fmt: skip
    first = next(r for r in cp["runs"] if r["seed"] == 1 and r["variant"] == labels[0])
    assert again["steps"] == first["steps"] and again["samples"] == first["samples"]
    cp["command"] = "python -m benchmarks.reproduce --test"
    cp["seconds"] = 1.0
    md = cartpole_table(cp, "figures/x.png")
    assert "seeds 0-1" in md and "--test" in md and md.count("\n| ") == len(labels) + 1
    cartpole_figure(cp, tmp_path / "cp.png")
    assert (tmp_path / "cp.png").stat().st_size > 10_000


def _hand_balancer(state) -> int:
    """A bang-bang state feedback that balances the emulated rig (checked by the test)."""
    v = float(np.dot((2.0, 2.0, 30.0, 4.0), state))
    return 2 if v > 0.05 else (0 if v < -0.05 else 1)


def test_rig_episode_measures_variance_only_while_balancing() -> None:
    from benchmarks.reproduce import RIG_MIN_STEPS, RIG_TRANSIENT, rig_episode
    from firmware_sim.plants.cartpole import CartPoleParams

    good = rig_episode(_hand_balancer, seed=2, cap=300)
    assert good["steps"] == 300 and len(good["x"]) == len(good["theta"]) == 300
    assert good["var_theta"] == pytest.approx(np.var(good["theta"][RIG_TRANSIENT:]))
    assert 0 < good["var_theta"] < (np.pi / 15) ** 2 and 0 < good["var_x"] < 0.4**2
    q = CartPoleParams().cart_m_per_count  # what is recorded went through the encoders
    counts = np.asarray(good["x"]) / q
    assert np.allclose(counts, np.round(counts), atol=1e-6)
    idle = rig_episode(lambda s: 1, seed=2, cap=300)  # no force: the pole falls
    assert idle["steps"] < RIG_MIN_STEPS and idle["var_theta"] is None
    assert idle["theta"] and max(abs(t) for t in idle["theta"]) <= np.pi / 15


def test_sections_option_runs_one_section_and_keeps_the_others(
    tmp_path, monkeypatch, capsys
) -> None:
    import json

    import benchmarks._report as report
    import benchmarks.reproduce as rep
    import benchmarks.reproduce.cli as cli
    import benchmarks.reproduce.rig as rig_module

    results, docs = tmp_path / "results", tmp_path / "docs"
    results.mkdir()
    monkeypatch.setattr(report, "RESULTS_DIR", results)
    monkeypatch.setattr(report, "RESULTS_MD", docs / "RESULTS.md")
    monkeypatch.setattr(cli, "ROOT", tmp_path)
    # Small sizes for speed; the code path is the full one.
    monkeypatch.setattr(rig_module, "RIG_EPISODES", 40)  # about 260 samples
    monkeypatch.setattr(rig_module, "RIG_CAP", 100)
    small = {"n_subset": 60, "n_neighbors": 10, "n_features": 10}
    monkeypatch.setattr(rig_module, "RIG_SETTINGS", (("small (K=60)", small),))
    earlier = {"summary": {"crpi-kmeans K=50": {"median": [1, 2]}}, "p3at": {"summary": {}}}
    (results / "reproduce.json").write_text(json.dumps(earlier))
    assert rep.main(["--sections", "rig", "--rig-runs", "1", "--jobs", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sections"] == ["rig"] and "summary" not in out and "p3at" not in out
    saved = json.loads((results / "reproduce.json").read_text())
    assert saved["summary"] == earlier["summary"] and saved["p3at"] == earlier["p3at"]
    rig = saved["rig"]
    assert set(rig["summary"]) == {
        f"{m}, {s}" for m in rig_module.RIG_METHODS for s, _ in rig_module.RIG_SETTINGS
    }
    for s in rig["summary"].values():
        assert s["runs"] == 1 and 0 <= s["median_steps"] <= 100
    assert rig["command"] == "python -m benchmarks.reproduce --sections rig --rig-runs 1 --jobs 1"
    assert saved["timing"]["rig"] > 0 and "pendulum" not in saved["timing"]
    text = (docs / "RESULTS.md").read_text()
    assert "<!-- BEGIN reproduce-rig -->" in text and "seeds 0-0" in text
    assert "<!-- BEGIN reproduce -->" not in text  # the pendulum section was not rewritten
    assert (tmp_path / "docs" / "figures" / "reproduce-rig.png").exists()


def test_sections_option_rejects_an_unknown_section(capsys) -> None:
    from benchmarks.reproduce import main

    with pytest.raises(SystemExit) as exc:
        main(["--sections", "cartpole,bogus", "--no-write"])
    assert exc.value.code == 2
    assert "unknown section(s) bogus" in capsys.readouterr().err
