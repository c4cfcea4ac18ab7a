"""The vectorised LSPI inverted pendulum."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.plants.pendulum import LSPIPendulum, balance_steps, collect_random_episodes

NO_FORCE = 1
QUIET = LSPIPendulum(noise=0.0)


def test_collect_random_episodes_is_deterministic_given_the_seed():
    a = collect_random_episodes(12, np.random.default_rng(7))
    b = collect_random_episodes(12, np.random.default_rng(7))
    c = collect_random_episodes(12, np.random.default_rng(8))
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert a["states"].shape != c["states"].shape or not np.array_equal(a["states"], c["states"])


def test_step_is_deterministic_given_the_seed():
    plant = LSPIPendulum()
    s = plant.reset(5, np.random.default_rng(0))
    a = np.array([0, 1, 2, 1, 0])
    n1, r1, f1 = plant.step(s, a, np.random.default_rng(3))
    n2, r2, f2 = plant.step(s, a, np.random.default_rng(3))
    np.testing.assert_array_equal(n1, n2)
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(f1, f2)
    n3, _, _ = plant.step(s, a, np.random.default_rng(4))
    assert not np.array_equal(n1, n3), "the force noise must come from the generator"


def test_without_noise_the_batched_step_equals_stepping_each_row_alone():
    rng = np.random.default_rng(1)
    s = rng.uniform(-1.0, 1.0, size=(6, 2))
    a = np.array([0, 1, 2, 2, 1, 0])
    nxt, r, fallen = QUIET.step(s, a, np.random.default_rng(0))
    for i in range(len(s)):
        ni, ri, fi = QUIET.step(s[i : i + 1], a[i : i + 1], np.random.default_rng(0))
        np.testing.assert_allclose(nxt[i], ni[0], rtol=1e-13, atol=1e-15)
        assert r[i] == ri[0] and fallen[i] == fi[0]


@settings(max_examples=40, deadline=None)
@given(theta=st.floats(-1.5, 1.5), omega=st.floats(-3.0, 3.0), action=st.integers(0, 2))
def test_without_noise_the_dynamics_are_mirror_symmetric(theta, omega, action):
    """Flipping the angle, the rate and the force direction mirrors the next state."""
    s = np.array([[theta, omega]])
    n1, _, _ = QUIET.step(s, np.array([action]), np.random.default_rng(0))
    n2, _, _ = QUIET.step(-s, np.array([2 - action]), np.random.default_rng(0))
    np.testing.assert_allclose(n2, -n1, rtol=1e-12, atol=1e-12)


def test_upright_at_rest_with_no_force_stays_upright():
    s = np.zeros((1, 2))
    rng = np.random.default_rng(0)
    for _ in range(100):
        s, r, fallen = QUIET.step(s, np.array([NO_FORCE]), rng)
        assert r[0] == 0.0 and not fallen[0]
    np.testing.assert_array_equal(s, 0.0)


@pytest.mark.parametrize("theta0", [0.3, -0.3], ids=["right", "left"])
def test_released_at_an_angle_it_falls_with_reward_minus_one(theta0):
    s = np.array([[theta0, 0.0]])
    rng = np.random.default_rng(0)
    prev = abs(theta0)
    fell_at = None
    for step in range(1, 31):  # 3 s: far longer than a fall from 0.3 rad takes
        s, r, fallen = QUIET.step(s, np.array([NO_FORCE]), rng)
        assert np.sign(s[0, 0]) == np.sign(theta0)
        assert abs(s[0, 0]) > prev, "with no force the pole only accelerates away"
        prev = abs(s[0, 0])
        if fallen[0]:
            fell_at = step
            break
        assert r[0] == 0.0
    assert fell_at is not None, "the pole did not fall within 30 steps"
    assert fell_at >= 3, "a 0.3 rad release cannot fall in a couple of 0.1 s steps"
    assert abs(s[0, 0]) > np.pi / 2
    assert r[0] == -1.0


def test_force_towards_the_lean_slows_the_fall():
    s = np.array([[0.2, 0.0], [0.2, 0.0]])
    nxt, _, _ = QUIET.step(s, np.array([NO_FORCE, 2]), np.random.default_rng(0))
    assert nxt[1, 1] < nxt[0, 1]  # +50 N opposes a positive lean


def test_step_rejects_out_of_range_actions():
    with pytest.raises(ValueError, match="actions"):
        QUIET.step(np.zeros((2, 2)), np.array([0, 3]), np.random.default_rng(0))


def test_collect_random_episodes_shapes_and_episode_structure():
    n_episodes = 25
    d = collect_random_episodes(n_episodes, np.random.default_rng(5), max_steps=3000)
    n = len(d["actions"])
    assert d["states"].shape == (n, 2) and d["next_states"].shape == (n, 2)
    for key in ("actions", "rewards", "absorbing", "episode"):
        assert d[key].shape == (n,), key
    assert d["actions"].dtype.kind == "i" and d["episode"].dtype.kind == "i"
    assert d["absorbing"].dtype == np.bool_
    assert set(np.unique(d["actions"])) <= {0, 1, 2}
    np.testing.assert_array_equal(np.unique(d["episode"]), np.arange(n_episodes))
    assert np.all(np.diff(d["episode"]) >= 0), "episodes come in order"
    # Reward -1 exactly on the transitions that fall, which are the absorbing ones.
    np.testing.assert_array_equal(d["rewards"], np.where(d["absorbing"], -1.0, 0.0))
    np.testing.assert_array_equal(d["absorbing"], np.abs(d["next_states"][:, 0]) > np.pi / 2)
    for e in range(n_episodes):
        rows = np.nonzero(d["episode"] == e)[0]
        assert np.all(np.diff(rows) == 1), "an episode is contiguous"
        absorbing = d["absorbing"][rows]
        assert absorbing.sum() == 1 and absorbing[-1], f"episode {e} must end with its fall"
        # The trajectory is chained: each next state is the following state.
        np.testing.assert_array_equal(d["next_states"][rows[:-1]], d["states"][rows[1:]])
        assert np.all(np.abs(d["states"][rows[0]]) <= 0.1), "starts near upright"


def test_collect_random_episodes_stops_at_max_steps():
    d = collect_random_episodes(4, np.random.default_rng(0), max_steps=2)
    counts = np.bincount(d["episode"], minlength=4)
    assert np.all(counts <= 2) and np.all(counts >= 1)


def pd_controller(state: np.ndarray) -> int:
    """Push towards the lean (+50 N opposes a positive angle), with some rate damping."""
    return 2 if state[0] + 0.3 * state[1] > 0 else 0


def test_balance_steps_counts_until_each_pendulum_falls():
    steps = balance_steps(
        [pd_controller, lambda s: NO_FORCE, lambda s: 2], np.random.default_rng(0), max_steps=400
    )
    assert steps.shape == (3,)
    assert steps[0] == 400, "a PD controller keeps the pole up"
    assert 0 < steps[1] < 400 and 0 < steps[2] < 400
    assert steps[2] < steps[0]


def test_the_node_pendulum_noise_is_held_a_period_however_the_time_is_cut():
    """A realtime node integrates in 1 ms pieces, lockstep in whole periods: the same noise
    process both ways (one draw per 0.1 s of plant time), so the states agree to the
    integrator's tolerance and the generators end in the same state."""
    from firmware_sim.plants.pendulum import Pendulum

    whole = Pendulum(rng=np.random.default_rng(5))
    pieces = Pendulum(rng=np.random.default_rng(5))
    for p in (whole, pieces):
        p.reset([0.05, 0.0])
    for _ in range(5):
        whole.step(10.0, 0.1)
        for _ in range(100):
            pieces.step(10.0, 0.001)
    np.testing.assert_allclose(pieces.state, whole.state, atol=1e-6)
    assert whole._rng.bit_generator.state == pieces._rng.bit_generator.state
