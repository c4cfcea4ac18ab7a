"""benchmarks.perf on tiny inputs: the structure of its JSON and the sanity of its figures."""

from __future__ import annotations

import json

import numpy as np

from benchmarks import perf


def test_samples_are_contiguous_trajectories_with_absorbing_ends():
    s = perf.cartpole_like_samples(5000, seed=0)
    assert len(s) == 5000 and s.states.shape == (5000, 4) and s.n_actions == 3
    assert 0 < s.absorbing.sum() < 5000 // 2
    follows = np.all(s.next_states[:-1] == s.states[1:], axis=1)
    # Inside an episode the next state is the following sample's state.
    assert np.all(follows[~s.absorbing[:-1] & (s.episode[:-1] == s.episode[1:])])
    np.testing.assert_array_equal(s.rewards, np.where(s.absorbing, -1.0, 0.0))


def test_training_points_run_in_their_own_process_and_peak_memory_grows_with_n():
    small = perf.run_point("lspi-rbf", 1_000)
    big = perf.run_point("lspi-rbf", 150_000)
    for p in (small, big):
        assert "error" not in p, p
        assert p["train_seconds"] > 0 and p["lspi_iterations"] >= 1
        assert p["features"] == 3**4 + 1
        assert p["peak_rss_mb"] >= p["rss_before_train_mb"] > 0
        assert p["ru_maxrss_mb"] > 0
    # 150,000 x 82 features and next-state features are ~200 MB: a fresh process per point
    # shows it, where a shared process would report the largest peak for both.
    assert big["peak_rss_mb"] > small["peak_rss_mb"] + 100
    bad = perf.run_point("no-such-method", 1_000)
    assert "error" in bad and "train_seconds" not in bad


def test_peer_figures_have_their_ratio_fields():
    f = perf.bench_fcm(1, 5, n_points=2_000)
    assert f["ratio_skfuzzy_to_ours"] > 0 and f["ours_iterations"] == 5
    assert f["objective_rel_diff"] < 1e-6 and f["center_max_abs_diff"] < 1e-6
    lq = perf.bench_lstdq(2_000, timeout=120)
    assert lq["lstdq"]["ours_seconds"] > 0 and lq["tried"]
    if "peer_seconds" in lq["lstdq"]:
        assert lq["lstdq"]["ratio_peer_to_ours"] > 0
        # The same samples and features: the same LSTDQ solution.
        assert lq["lstdq"]["weights_max_abs_diff"] < 1e-6 * max(1.0, lq["lstdq"]["weights_max_abs"])
    else:  # the peer is not installed (it is in the bench extra, not in dev): say so
        assert "mushroom" in lq["tried"][0]["package"] and lq["tried"][0]["outcome"] != "ran"


def test_latency_kalman_loop_and_lockstep_figures(tmp_path):
    lat = perf.bench_latency((20, 60), n_calls=50)
    assert [row["K"] for row in lat] == [20, 60]
    for row in lat:
        for key in ("act_us", "q_values_1_us"):
            assert 0 < row[key]["p50"] <= row[key]["p99"]
    kf = perf.bench_kalman(300)
    assert set(kf) == {"cartpole", "p3at"} and all(v["p50"] > 0 for v in kf.values())
    loop = perf.loop_figures()
    for name in ("loop", "loop-hog"):
        d = loop[name]
        if "error" not in d:
            assert d["source"].endswith(f"{name}.json") and d["lockstep_cycles_per_s"] > 0
            assert "benchmarks.loop" in d["made_by"]
    virtual = perf.lockstep_virtual(60)
    assert virtual["cycles"] == 60 and virtual["cycles_per_s"] > 0
    assert virtual["state"] == "stopped"
    result = {
        "params": {"quick": True, "repeats": 1},
        "machine": {"cpus": 2, "python": "3", "numpy": "2", "scipy": "1", "sklearn": "1"},
        "seconds": 1.0,
        "scaling": perf.bench_scaling(["rpi-random"], (1_000,), None),
        "fcm": perf.bench_fcm(1, 3, n_points=1_000),
        "lstdq": {
            "samples": 10,
            "features_per_action": 2,
            "lstdq": {"ours_seconds": 0.1},
            "tried": [{"package": "mushroom-rl", "outcome": "import failed"}],
        },
        "latency": lat,
        "kalman": kf,
        "loop": loop,
        "lockstep": {"virtual": virtual},
    }
    json.dumps(result)
    md = perf.table(result)
    assert "`python -m benchmarks.perf --quick`" in md and "| rpi-random |" in md
    assert "mushroom-rl: import failed" in md


def test_lockstep_over_the_slcan_pty():
    s = perf.lockstep_slcan(100)
    assert s["cycles"] == 100 and s["cycles_per_s"] > 0 and s["stale_cycles"] == 0
