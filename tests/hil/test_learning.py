"""The cart-pole learner of hil.learning: determinism, the model fit, the budget, resuming."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from hil.estimation import CartPoleModel, zoh_discretise
from hil.learning import Budget, EpisodeRequest, EpisodeResult, learn, make_learner
from hil.learning.cartpole import CartPoleLearner
from hil.learning.model import (
    BatchFilter,
    fit_arx_model,
    fit_linear_model,
    synthetic_episodes,
)
from hil.tasks import CARTPOLE

# Small settings so that a fit takes a fraction of a second.
SMALL: dict[str, Any] = {
    "train": {"n_subset": 40, "n_neighbors": 8, "n_features": 8},
    "dyna_episodes": 200,
    "candidates": 2,
    "select_starts": 4,
    "select_steps": 60,
    "first_explore": 3,
    "explore_steps": 40,
    "eval_steps": 60,
}


class LinearRig:
    """A fast stand-in rig: the cart-pole linearised about upright (the filter's model),
    observed exactly, with seeded process noise; episode i draws from (seed, i) only."""

    def __init__(self, seed: int = 0, period: float = 0.05) -> None:
        A, B = CartPoleModel().continuous()
        self.F, self.G = zoh_discretise(A, B, period)
        self.seed, self.period, self.count = seed, period, 0

    def run_episode(self, request: EpisodeRequest) -> EpisodeResult:
        rng = np.random.default_rng([self.seed, self.count])
        self.count += 1
        s = np.array([rng.uniform(-0.1, 0.1), 0.0, rng.uniform(-0.05, 0.05), 0.0])
        rows = []
        for _ in range(request.max_steps):
            a = int(request.policy.act(s))
            u = CARTPOLE.forces[a]
            nxt = self.F @ s + self.G[:, 0] * u + rng.normal(0, [1e-4, 1e-3, 1e-4, 1e-3])
            done = CARTPOLE.absorbing(nxt)
            rows.append((s, a, CARTPOLE.reward(nxt), nxt, done))
            s = nxt
            if done:
                break
        names = ("states", "actions", "rewards", "next_states", "absorbing")
        samples = {n: np.array(c) for n, c in zip(names, zip(*rows, strict=True), strict=True)}
        steps = len(rows)
        ok = steps - int(rows[-1][4])
        return EpisodeResult(
            samples,
            steps,
            steps + 3,
            (steps + 3) * self.period,
            outcome={"cycles_balanced": ok, "longest_balanced_run": ok},
        )


def _episodes(seed: int = 0, n: int = 4) -> list[Any]:
    from hil.learning import RecordedEpisode
    from hil.learning.policies import RandomPolicy

    rig = LinearRig(seed)
    return [
        RecordedEpisode(
            0,
            "explore",
            f"e{i}",
            rig.run_episode(EpisodeRequest("explore", RandomPolicy(3, (seed, i)), 40)),
        )
        for i in range(n)
    ]


def test_fit_is_deterministic_in_seed_and_episodes() -> None:
    eps = _episodes()
    p1, i1 = make_learner(CARTPOLE, seed=3, **SMALL).fit(0, eps)
    p2, i2 = make_learner(CARTPOLE, seed=3, **SMALL).fit(0, eps)
    np.testing.assert_array_equal(p1.weights, p2.weights)
    assert i1["train_seed"] == i2["train_seed"] and i1["model_scores"] == i2["model_scores"]
    p3, _ = make_learner(CARTPOLE, seed=4, **SMALL).fit(0, eps)
    assert p3.weights.shape != p1.weights.shape or not np.array_equal(p3.weights, p1.weights)


def test_exploration_requests_are_deterministic() -> None:
    a = make_learner(CARTPOLE, seed=1, **SMALL).explore_requests(0, [])
    b = make_learner(CARTPOLE, seed=1, **SMALL).explore_requests(0, [])
    s = np.zeros(4)
    assert [[r.policy.act(s) for _ in range(20)] for r in a] == [
        [r.policy.act(s) for _ in range(20)] for r in b
    ]
    assert len(a) == SMALL["first_explore"]


def test_model_fit_recovers_a_known_linear_system() -> None:
    rng = np.random.default_rng(0)
    A, B = CartPoleModel().continuous()
    F, G = zoh_discretise(A, B, 0.05)
    c = np.array([1e-3, -2e-3, 5e-4, 1e-3])
    s = rng.uniform(-0.2, 0.2, (3000, 4))
    u = rng.choice([-8.0, 0.0, 8.0], 3000)
    std = np.array([1e-4, 2e-3, 1e-4, 3e-3])
    nxt = s @ F.T + u[:, None] * G[:, 0] + c + rng.normal(0, std, (3000, 4))
    m = fit_linear_model(s, u, nxt, ridge=0.0)
    np.testing.assert_allclose(m.A, F, atol=5e-3)
    np.testing.assert_allclose(m.B[:, 0], G[:, 0], rtol=2e-2, atol=1e-4)
    np.testing.assert_allclose(m.c, c, atol=3e-4)
    np.testing.assert_allclose(np.sqrt(np.diag(m.noise_cov)), std, rtol=0.1)
    # and its synthetic episodes end where the task is absorbing
    syn = synthetic_episodes(
        m,
        n_episodes=50,
        starts=lambda r, n: r.uniform(-0.1, 0.1, (n, 4)),
        action_input=np.array([-8.0, 0.0, 8.0]),
        reward=lambda x: np.where(np.abs(x[:, 2]) <= CARTPOLE.angle_limit, 0.0, -1.0),
        absorbing=lambda x: np.abs(x[:, 2]) > CARTPOLE.angle_limit,
        rng=np.random.default_rng(1),
        max_steps=500,
    )
    assert syn["absorbing"].sum() == 50 and np.all(np.diff(syn["episode"]) >= 0)


def test_arx_fit_recovers_a_known_plant_and_the_batch_filter_is_the_loops() -> None:
    from hil.estimation import CartPoleEstimator

    A, B = CartPoleModel(cart_friction=0.5, pole_mass=0.3).continuous()
    F, G = zoh_discretise(A, B, 0.05)
    rng = np.random.default_rng(2)
    positions, inputs, states = [], [], []
    for _ in range(40):
        s = np.concatenate([rng.uniform(-0.05, 0.05, 1), [0.0], rng.uniform(-0.05, 0.05, 1), [0.0]])
        qs, us = [s[[0, 2]]], []
        for _ in range(15):
            u = float(rng.choice([-8.0, 0.0, 8.0]))
            s = F @ s + G[:, 0] * u
            qs.append(s[[0, 2]])
            us.append(u)
        positions.append(np.array(qs))
        inputs.append(np.array(us))
        states.append(s)
    m = fit_arx_model(positions, inputs, ridge=0.0)
    assert m is not None
    # noise-free data: the one-step prediction from (q, q_prev, u, u_prev) is exact
    q, us3 = positions[3], inputs[3]
    pred = m.predict(q[1:-1], q[:-2], us3[1:], us3[:-1])
    np.testing.assert_allclose(pred, q[2:], atol=1e-7)
    assert np.all(np.sqrt(np.diag(m.noise_cov)) < 1e-6)
    # the batch filter is the loop's CartPoleEstimator, step for step
    est = CartPoleEstimator(0.05)
    bf = BatchFilter(est)
    z = np.array([[0.01, 0.02]])
    est.reset({"cart_position": 0.01, "pole_angle": 0.02})
    x = bf.reset(z)
    for t in range(1, 25):
        f = float(rng.choice([-8.0, 0.0, 8.0]))
        z = z + rng.normal(0, 0.003, 2)
        est.step({"cart_position": z[0, 0], "pole_angle": z[0, 1]}, command={"force": f})
        x = bf.step(x, z, np.array([f]), t)
    np.testing.assert_allclose(x[0], est.state, atol=1e-12)


@pytest.mark.parametrize(("resets", "seconds"), [(5, 600.0), (50, 9.0), (6, 8.0)])
def test_budget_is_never_exceeded(resets: int, seconds: float) -> None:
    budget = Budget(resets, seconds)
    res = learn(LinearRig(0), make_learner(CARTPOLE, seed=0, **SMALL), budget, period=0.05)
    assert res.resets <= budget.max_resets
    assert res.rig_seconds <= budget.max_rig_seconds + 1e-9
    assert res.stopped in ("resets", "rig time", "goal")
    assert res.goal_reached or res.policy is not None or res.stopped


class _Stop(Exception):
    pass


@pytest.mark.parametrize("stop_after", [2, 5])
def test_resume_from_history_equals_an_uninterrupted_run(stop_after: int) -> None:
    budget = Budget(7, 600.0)
    full = learn(LinearRig(5), make_learner(CARTPOLE, seed=2, **SMALL), budget, period=0.05)

    rig = LinearRig(5)
    seen: list[Any] = []
    rows: list[dict[str, Any]] = []

    def on_episode(rec: Any) -> None:
        seen.append(rec)
        if len(seen) == stop_after:
            raise _Stop

    with pytest.raises(_Stop):
        learn(
            rig,
            make_learner(CARTPOLE, seed=2, **SMALL),
            budget,
            period=0.05,
            on_episode=on_episode,
            on_iteration=lambda row, _p: rows.append(row),
        )
    resumed = learn(
        rig, make_learner(CARTPOLE, seed=2, **SMALL), budget, period=0.05, history=seen, rows=rows
    )
    assert resumed.resets == full.resets
    assert [e.label for e in resumed.episodes] == [e.label for e in full.episodes]
    assert [e.result.steps for e in resumed.episodes] == [e.result.steps for e in full.episodes]
    assert [r["score"] for r in resumed.rows] == [r["score"] for r in full.rows]
    assert resumed.best_iteration == full.best_iteration
    np.testing.assert_array_equal(resumed.policy.weights, full.policy.weights)


def test_unknown_option_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown learner option"):
        CartPoleLearner(CARTPOLE, bogus=1)


def _eval(iteration: int, steps: int, fell: bool) -> Any:
    from hil.learning import RecordedEpisode

    outcome = {"cycles_balanced": steps, "longest_balanced_run": steps, "fell": fell}
    result = EpisodeResult({}, steps, steps + 4, 0.05 * (steps + 4), None, outcome)
    return RecordedEpisode(iteration, "evaluate", f"evaluate {iteration}", result)


@pytest.mark.parametrize("confirm", [0, 1, 2])
def test_a_passed_evaluation_is_confirmed_from_new_starts_before_the_goal(confirm: int) -> None:
    learner = make_learner(CARTPOLE, seed=0, eval_steps=100, confirm=confirm)
    assert isinstance(learner, CartPoleLearner)
    episodes = [_eval(0, 100, False)]  # iteration 0 ran out its cap
    # Iteration 1 re-evaluates iteration 0's policy (no exploration, no retraining) while
    # confirmations are due; with confirm = 0 it trains anew.
    learner._policies[0] = object()  # what fit(0) left
    assert learner._confirming(1, episodes) is (confirm >= 1)
    assert (learner.explore_requests(1, episodes) == []) is (confirm >= 1)
    if confirm >= 1:
        policy, info = learner.fit(1, episodes)
        assert policy is learner._policies[0] and info["confirmation"] == 1
        # A second pass completes the goal only when one confirmation was asked for.
        assert learner.goal_reached(_eval(1, 100, False).result) is (confirm == 1)
        assert not learner.goal_reached(_eval(1, 60, True).result)
        episodes.append(_eval(1, 100, False))
        assert learner._confirming(2, episodes) is (confirm == 2)
        # A failed confirmation sends the learner back to training.
        assert not learner._confirming(2, [episodes[0], _eval(1, 60, True)])
