"""hil.learning.p3at: the Dyna model fit, determinism, the goal's number, resuming a run.

A kinematic unicycle rig (no lag, no noise, no filter) stands in for the P3-AT so that the
tests stay fast; benchmarks/learn_sim_p3at.py runs the learner on the emulated robot.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from hil.learning import Budget, EpisodeRequest, EpisodeResult, RecordedEpisode, learn
from hil.learning.p3at import (
    FixedGains,
    GainModel,
    P3atLearner,
    PerturbedPolicy,
    best_fixed_steps,
    make_p3at_learner,
)
from hil.tasks import P3AT

SMALL: dict[str, Any] = {
    "n_subset": 40,
    "n_features": 10,
    "n_neighbors": 10,
    "max_steps": 1500,
    "dyna_states": 300,
    "dyna_rollouts": 4,
    "dyna_rollout_steps": 50,
}


def _step(pose: np.ndarray, action: int) -> np.ndarray:
    x, y, th = pose
    w = P3AT.command(action, np.array([y, th]))["omega"]
    h = P3AT.period
    th2 = th + w * h
    mid = th + 0.5 * w * h
    return np.array([x + P3AT.v * h * math.cos(mid), y + P3AT.v * h * math.sin(mid), th2])


class KinematicRig:
    """Runs episodes of a noise-free unicycle under the task's PD law."""

    def __init__(self) -> None:
        self.calls = 0

    def run_episode(self, request: EpisodeRequest) -> EpisodeResult:
        self.calls += 1
        pose = np.zeros(3) if request.start is None else np.asarray(request.start, float)
        s, a, s2 = [], [], []
        reached = None
        steps = 0
        while True:
            ps = P3AT.policy_state(pose)
            if P3AT.absorbing(ps):
                reached = steps
                break
            if steps >= request.max_steps:
                break
            act = int(request.policy.act(ps))
            pose = _step(pose, act)
            s.append(ps)
            a.append(act)
            s2.append(P3AT.policy_state(pose))
            steps += 1
        n = len(a)
        samples = {
            "states": np.array(s).reshape(n, 2),
            "actions": np.array(a, dtype=np.int64),
            "rewards": np.array([P3AT.reward(x) for x in s2]),
            "next_states": np.array(s2).reshape(n, 2),
            "absorbing": np.array([P3AT.absorbing(x) for x in s2], dtype=bool),
        }
        outcome = {} if reached is None else {"cycles_to_path": reached}
        return EpisodeResult(samples, steps, steps + 3, (steps + 3) * P3AT.period,
                             [float(v) for v in request.start if request.start is not None]
                             if request.start is not None else None, outcome)  # fmt: skip


def _random_transitions(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    s = np.column_stack([rng.uniform(-1, 3, n), rng.uniform(-math.pi, math.pi, n)])
    a = rng.integers(0, 3, n)
    s2 = np.array([P3AT.policy_state(_step(np.array([0.0, y, th]), int(act)))
                   for (y, th), act in zip(s, a, strict=True)])  # fmt: skip
    return s, a, s2


def test_gain_model_recovers_a_linear_model_exactly() -> None:
    rng = np.random.default_rng(1)
    s = np.column_stack([rng.uniform(-1, 3, 500), rng.uniform(-1.5, 1.5, 500)])
    a = rng.integers(0, 3, 500)
    coef = rng.normal(0, 0.01, (7, 2))
    d = GainModel.features(s, a) @ coef
    s2 = s + d
    model = GainModel(ridge=0.0).fit(s, a, s2)
    assert model.coef is not None
    np.testing.assert_allclose(model.coef, coef, atol=1e-9)
    np.testing.assert_allclose(model.predict(s, a), s2, atol=1e-9)


def test_gain_model_predicts_unicycle_steps_and_generalises_across_actions() -> None:
    s, a, s2 = _random_transitions(2000, 2)
    # Fit on actions 0 and 1 only; action 2 enters only through its PD command.
    seen = a != 2
    model = GainModel().fit(s[seen], a[seen], s2[seen])
    ts, ta, _ = _random_transitions(500, 3)
    pred = model.predict(ts, np.full(len(ta), 2))
    true = np.array([P3AT.policy_state(_step(np.array([0.0, y, th]), 2)) for y, th in ts])
    dth_true = (true[:, 1] - ts[:, 1] + math.pi) % (2 * math.pi) - math.pi
    err_th = (pred[:, 1] - true[:, 1] + math.pi) % (2 * math.pi) - math.pi
    # The heading increment is up to 0.12 rad a step; the model must be far better than that.
    assert np.abs(dth_true).max() > 0.1
    assert np.sqrt(np.mean(err_th**2)) < 0.01
    assert np.sqrt(np.mean((pred[:, 0] - true[:, 0]) ** 2)) < 1e-3


def test_best_fixed_steps_only_counts_fixed_sets_from_the_pose() -> None:
    def rec(label: str, start: list[float], steps: int | None) -> RecordedEpisode:
        out = {} if steps is None else {"cycles_to_path": steps}
        return RecordedEpisode(0, "explore", label, EpisodeResult({}, 0, 0, 0.0, start, out))

    eps = [
        rec("fixed gains 0", [0.0, 0.0, 0.0], 514),
        rec("fixed gains 1", [0.0, 0.0, 0.0], 1227),
        rec("fixed gains 2", [0.0, 0.0, 0.0], None),
        rec("fixed gains 0", [0.0, 1.5, 0.0], 100),  # another pose
        rec("explore 1.0", [0.0, 0.0, 0.0], 300),  # not a fixed set
    ]
    assert best_fixed_steps(eps) == 514
    assert best_fixed_steps(eps, (0.0, 1.5, 0.0)) == 100
    assert best_fixed_steps(eps[2:3]) is None


def test_explore_requests_are_deterministic_and_fixed_sets_come_first() -> None:
    a, b, c = (make_p3at_learner(seed=s, **SMALL) for s in (3, 3, 4))
    first = a.explore_requests(0, [])
    assert [r.label for r in first] == ["fixed gains 0", "fixed gains 1", "fixed gains 2"]
    assert all(isinstance(r.policy, FixedGains) for r in first)
    assert [r.policy.act(None) for r in first] == [0, 1, 2]

    def plan(learner: P3atLearner, it: int) -> list[tuple[str, list[float]]]:
        return [(r.label, np.asarray(r.start).tolist()) for r in learner.explore_requests(it, [])]

    for it in (1, 2, 5):
        assert plan(a, it) == plan(b, it)
    assert [plan(a, it) for it in (1, 2, 3, 4)] != [plan(c, it) for it in (1, 2, 3, 4)]


def test_perturbed_policy_plays_its_block() -> None:
    p = PerturbedPolicy(FixedGains(0), start=2, length=3, action=1)
    assert [p.act(None) for _ in range(7)] == [0, 0, 1, 1, 1, 0, 0]


def test_learn_is_deterministic_and_resumes_from_its_history() -> None:
    rig = KinematicRig()
    opts = {**SMALL, "reward": "shaped"}
    budget = Budget(max_resets=10, max_rig_seconds=1e9)
    full = learn(rig, make_p3at_learner(seed=0, **opts), budget, period=P3AT.period)
    assert full.episodes[0].label == "fixed gains 0"
    # The goal's number: the best fixed set from (0, 0, 0) on this rig.
    fixed = [e.result.outcome.get("cycles_to_path") for e in full.episodes[:3]]
    assert full.rows[0]["training"]["target_steps"] == min(f for f in fixed if f is not None)
    again = learn(KinematicRig(), make_p3at_learner(seed=0, **opts), budget, period=P3AT.period)
    assert [e.label for e in again.episodes] == [e.label for e in full.episodes]
    assert [r["evaluation"] for r in again.rows] == [r["evaluation"] for r in full.rows]
    # Resume after the first two iterations: the replayed fits give the same run.
    n_rows = 2
    assert len(full.rows) > n_rows, full.rows
    resumed = learn(
        KinematicRig(),
        make_p3at_learner(seed=0, **opts),
        budget,
        period=P3AT.period,
        history=[e for e in full.episodes if e.iteration < n_rows],
        rows=full.rows[:n_rows],
    )
    assert [r["evaluation"] for r in resumed.rows] == [r["evaluation"] for r in full.rows]
    grid = np.column_stack([np.linspace(-1, 3, 30), np.linspace(-1, 1, 30)])
    np.testing.assert_array_equal(resumed.policy.q_values(grid), full.policy.q_values(grid))


def test_goal_needs_fewer_steps_than_the_best_fixed_set() -> None:
    learner = make_p3at_learner(**SMALL)
    rig = KinematicRig()
    eps = [RecordedEpisode(0, "explore", r.label, rig.run_episode(r))
           for r in learner.explore_requests(0, [])]  # fmt: skip
    learner.fit(0, eps)
    target = best_fixed_steps(eps)
    assert target is not None

    def result(steps: int | None) -> EpisodeResult:
        return EpisodeResult({}, 0, 0, 0.0, [0.0, 0.0, 0.0],
                             {} if steps is None else {"cycles_to_path": steps})  # fmt: skip

    assert learner.goal_reached(result(target - 1))
    assert not learner.goal_reached(result(target))
    assert not learner.goal_reached(result(None))
    assert learner.score(result(target - 1)) > learner.score(result(target))


def test_unknown_option_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown P3-AT learner option"):
        make_p3at_learner(gama=0.9)
