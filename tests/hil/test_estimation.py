"""The loop's state estimators against the emulator's plants.

The filters are fed what the node would send (quantised encoders, quantised odometry) and
compared with what the plant knows: the true cart-pole state, and for the P3-AT the firmware's
unquantised odometry (see ``test_p3at_tracks_the_odometry_better_than_finite_differences``
for why that, and not the true pose, is the reference). Each plant has its own seeded
generator; nothing touches a global RNG.
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest

from firmware_sim.plants.cartpole import CartPole, CartPoleParams
from firmware_sim.plants.p3at import P3at, P3atParams
from hil.estimation import (
    CartPoleEstimator,
    CartPoleModel,
    Estimator,
    EstimatorStale,
    P3atEstimator,
    P3atModel,
    make_estimator,
)
from hil.protocol import Codec
from hil.protocol.units import wrap_angle
from hil.tasks import P3AT

PERIOD = 0.05
CODEC = Codec()
CART_Q = CODEC.message("CartPoleEncoders").get_signal_by_name("cart_position").scale
POLE_Q = CODEC.message("CartPoleEncoders").get_signal_by_name("pole_angle").scale
Y_Q = CODEC.message("P3atOdometry").get_signal_by_name("y").scale
THETA_Q = CODEC.message("P3atOdometry").get_signal_by_name("theta").scale

# A stabilising state feedback F = -K s for the test's own driving of the cart-pole: the
# discrete LQR gain of the linearised rig for weights diag(20, 1, 50, 1) on the state and 1
# on the force, rounded. It acts on the TRUE state, so the estimator cannot help it.
LQR_GAIN = np.array([-3.36, -9.77, -37.8, -7.51])


def rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


def cartpole_frame(plant):
    x, theta = plant.measure()
    return {"cart_position": x, "pole_angle": theta}


def p3at_frame(plant, counter=0):
    """The P3atOdometry frame for the plant's odometry, quantised as the node does it:
    theta wrapped in whole counts, then encoded and decoded through the DBC."""
    ox, oy, oth = (float(v) for v in plant.odometry)
    counts = (round(oth / THETA_Q) + 2048) % 4096 - 2048
    x_counts = (round(ox / 0.01) + 8192) % 16384 - 8192
    signals = {
        "x": x_counts * 0.01,
        "y": min(max(oy, -8.192), 8.191),
        "theta": counts * THETA_Q,
        "sync_counter": counter % 256,
        "alive_counter": counter % 256,
    }
    _, decoded = CODEC.decode(CODEC.encode("P3atOdometry", signals))
    return {k: decoded[k] for k in ("x", "y", "theta")}


def odometry_rates(plant):
    """(dy/dt, dtheta/dt) of the firmware's odometry: it integrates the rim travel, so its
    rates are the mean rim speed along the odometry heading and the rim speed difference
    over the track."""
    left, right = plant.wheel_speeds
    theta = float(plant.odometry[2])
    track = plant.params.effective_track
    return 0.5 * (left + right) * math.sin(theta), (right - left) / track


# -- cart-pole against the true state --------------------------------------------------------


def run_cartpole(controller, seed, cycles=300, start=(0.05, 0.0, 0.08, 0.0)):
    """Drive the noisy plant with a force from its TRUE state; feed the estimator."""
    plant = CartPole(rng=np.random.default_rng(seed))
    plant.reset(start)
    est = CartPoleEstimator(PERIOD)
    frame = cartpole_frame(plant)
    est.reset(frame)
    truth, estimates, frames = [], [], [frame]
    for _ in range(cycles):
        f = float(-LQR_GAIN @ plant.state)
        force = f if controller == "lqr" else 8.0 * math.copysign(1.0, f) * (abs(f) > 2.0)
        plant.step(force, PERIOD)
        frame = cartpole_frame(plant)
        estimates.append(est.step(frame, {"force": force}))
        truth.append(plant.state)
        frames.append(frame)
    z = np.array([[f["cart_position"], f["pole_angle"]] for f in frames])
    return np.array(truth), np.array(estimates), z


@pytest.mark.parametrize("controller", ["lqr", "three-level"])
@pytest.mark.parametrize("seed", [0, 1])
def test_cartpole_tracks_the_true_state_better_than_finite_differences(controller, seed):
    """``lqr``: a smooth stabilising force; ``three-level``: -8 / 0 / +8 N as the task's
    policy acts. The velocity estimates must beat finite differences of the quantised
    encoders, and the positions be as good as the encoders themselves."""
    truth, est, z = run_cartpole(controller, seed)
    # The premise: the pole stayed up and the cart on the track, where the task lives.
    assert np.all(np.abs(truth[:, 2]) < math.pi / 15) and np.all(np.abs(truth[:, 0]) < 0.4)
    assert np.max(np.abs(truth[:, 3])) > 0.3  # and it did move
    skip = 10  # the first half second: velocities start from 0
    fd = np.diff(z, axis=0) / PERIOD  # the mean rate over each period, ending at the sample
    err = est[skip:] - truth[skip:]
    fd_xdot, fd_thetadot = fd[skip:, 0] - truth[skip:, 1], fd[skip:, 1] - truth[skip:, 3]
    assert rms(err[:, 1]) < 0.5 * rms(fd_xdot)
    assert rms(err[:, 3]) < 0.7 * rms(fd_thetadot)
    # Positions: within what the encoders allow. The reading is off by at most q/2 (RMS
    # q/sqrt(12)); the estimate must be no worse than the reading, and never off by a count.
    meas_err = z[1:][skip:] - truth[skip:][:, [0, 2]]
    for col, meas, q in ((0, meas_err[:, 0], CART_Q), (2, meas_err[:, 1], POLE_Q)):
        assert np.max(np.abs(meas)) <= q / 2 * (1 + 1e-9)
        assert rms(err[:, col]) <= 1.05 * rms(meas)
        assert np.max(np.abs(err[:, col])) < q


def test_cartpole_accepts_the_plant_params_and_matches_them():
    """The filter's constants are the plant's (hil cannot import firmware_sim, so they are
    repeated in CartPoleModel), the quanta are the DBC's, and a plant's params work as
    ``params``."""
    plant_params = CartPoleParams()
    model = CartPoleModel()
    for f in fields(model):
        if hasattr(plant_params, f.name):
            assert getattr(model, f.name) == pytest.approx(getattr(plant_params, f.name)), f.name
    assert model.cart_m_per_count == pytest.approx(CART_Q, rel=1e-9)
    assert model.pole_rad_per_count == pytest.approx(POLE_Q, rel=1e-12)
    a, b = CartPoleEstimator(), CartPoleEstimator(params=plant_params)
    np.testing.assert_array_equal(a.kf.F, b.kf.F)
    np.testing.assert_array_equal(a.kf.Q, b.kf.Q)
    with pytest.raises(TypeError, match="lacks"):
        CartPoleEstimator(params=P3atParams())


def test_cartpole_command_is_saturated_and_enable_zero_rests():
    def predicted(command):
        est = CartPoleEstimator()
        est.reset({"cart_position": 0.0, "pole_angle": 0.0})
        return est.step(None, command)

    np.testing.assert_array_equal(predicted({"force": 100.0}), predicted({"force": 10.0}))
    np.testing.assert_array_equal(predicted({"force": 5.0, "enable": 0}), predicted(None))
    pushed = predicted({"force": 5.0})
    assert pushed[1] > 0 and pushed[3] < 0  # the cart speeds up, the pole lags behind


# -- P3-AT against the odometry ---------------------------------------------------------------


def run_p3at(driver, seed, cycles=300, start=(0.0, -1.0, 0.2), noise=True):
    plant = P3at(rng=np.random.default_rng(seed), noise=noise)
    plant.reset(start)
    est = P3atEstimator(PERIOD, v=P3AT.v)
    frame = p3at_frame(plant)
    est.reset(frame)
    rows = []
    state = est.state
    for k in range(1, cycles + 1):
        if driver == "pd-law":  # the loop itself: the PD law on the estimate
            command = {"v": P3AT.v, "omega": P3AT.omega(1, state[0], state[1])}
        elif driver == "slalom":
            command = {"v": 0.3, "omega": 1.5 * math.sin(2 * math.pi * k * PERIOD / 3.0)}
        elif driver == "circle":
            command = {"v": P3AT.v, "omega": 1.0}
        else:  # "wiggle": the heading swings 6.4 mrad (4 quanta) up from its start and back
            command = {"v": P3AT.v, "omega": 0.01 * math.sin(2 * math.pi * k * PERIOD / 2.0)}
        plant.step(command["v"], command["omega"], PERIOD)
        previous, frame = frame, p3at_frame(plant, k)
        state = est.step(frame, command)
        odo = plant.odometry
        y_rate, theta_rate = odometry_rates(plant)
        rows.append(
            {
                "est": state,
                "ref": np.array([odo[1], y_rate, odo[2], theta_rate]),
                "true_theta": float(plant.state[2]),
                "prior_theta": float(est.x_prior[2]),
                "z": (frame["y"], frame["theta"]),
                "fd": (
                    (frame["y"] - previous["y"]) / PERIOD,
                    wrap_angle(frame["theta"] - previous["theta"]) / PERIOD,
                ),
            }
        )
    return rows


@pytest.mark.parametrize("driver", ["pd-law", "slalom"])
@pytest.mark.parametrize("seed", [0, 1])
def test_p3at_tracks_the_odometry_better_than_finite_differences(driver, seed):
    """The reference is the firmware's own odometry pose before the frame quantises it, and
    its rates (from the rim speeds). The odometry drifts from the true pose through wheel
    slip, which the encoders cannot see: no estimator fed only odometry can follow the
    truth better than the odometry does, and the task's y = 1 is in the odometry's frame.
    Against the truth we check only that filtering adds nothing to the odometry's drift."""
    rows = run_p3at(driver, seed)[5:]
    est = np.array([r["est"] for r in rows])
    ref = np.array([r["ref"] for r in rows])
    z = np.array([r["z"] for r in rows])
    fd = np.array([r["fd"] for r in rows])
    assert np.ptp(ref[:, 2]) > 0.3 and np.max(np.abs(ref[:, 1])) > 0.05  # it did turn
    theta_err = np.array([wrap_angle(a) for a in est[:, 2] - ref[:, 2]])
    # Rates: y_dot feeds the PD law's kd (about 120 s), so its error matters most.
    assert rms(est[:, 1] - ref[:, 1]) < 0.4 * rms(fd[:, 0] - ref[:, 1])
    assert rms(est[:, 3] - ref[:, 3]) < 0.4 * rms(fd[:, 1] - ref[:, 3])
    # Positions: no worse than the frame's own reading, never off by a quantum.
    z_theta_err = np.array([wrap_angle(a) for a in z[:, 1] - ref[:, 2]])
    assert rms(est[:, 0] - ref[:, 0]) <= 1.05 * rms(z[:, 0] - ref[:, 0])
    assert rms(theta_err) <= 1.05 * rms(z_theta_err)
    assert np.max(np.abs(est[:, 0] - ref[:, 0])) < Y_Q
    assert np.max(np.abs(theta_err)) < THETA_Q
    # Against the true heading: the odometry's drift, nothing added by the filter.
    true_theta = np.array([r["true_theta"] for r in rows])
    est_vs_truth = np.array([wrap_angle(a) for a in est[:, 2] - true_theta])
    z_vs_truth = np.array([wrap_angle(a) for a in z[:, 1] - true_theta])
    assert rms(est_vs_truth) <= 1.05 * rms(z_vs_truth)


WIGGLE_START = math.pi - 0.01 / math.pi  # the wiggle's heading is then centred on pi


@pytest.mark.parametrize(
    "driver, start",
    [("circle", (0.0, 0.0, 3.0)), ("wiggle", (0.0, 0.0, WIGGLE_START))],
    ids=["circling-through-pi", "wiggling-about-pi"],
)
def test_p3at_theta_wrap_at_pi_causes_no_jump(driver, start):
    """Circling from theta = 3 rad the heading crosses +-pi every 2 pi seconds. Wiggling
    slowly about pi (with the plant's noise off, which would walk the heading away from
    the cut), the heading keeps crossing the cut with readings close to it, so that the
    prediction is often on the other side of it than the reading (a raw residual of 2 pi).
    Either way the estimate must move smoothly: its steps those of the odometry, its
    errors those of any other cycle, theta always in [-pi, pi)."""
    rows = run_p3at(driver, seed=3, cycles=200, start=start, noise=driver == "circle")
    est = np.array([r["est"] for r in rows])
    ref = np.array([r["ref"] for r in rows])
    z_theta = np.array([r["z"][1] for r in rows])
    prior = np.array([r["prior_theta"] for r in rows])
    crossings = np.flatnonzero(np.abs(np.diff(z_theta)) > math.pi)
    assert len(crossings) >= 2  # the premise: the frame's theta wrapped
    if driver == "wiggle":  # and the prediction and the reading were on either side
        assert np.sum(np.abs(prior - z_theta) > math.pi) >= 2
    assert np.all((est[:, 2] >= -math.pi) & (est[:, 2] < math.pi))
    settled = slice(10, None)  # after the wheels have spun up (tau = 0.1 s)
    steps = np.array([wrap_angle(a) for a in np.diff(est[:, 2])])
    ref_steps = np.array([wrap_angle(a) for a in np.diff(ref[:, 2])])
    assert np.max(np.abs(steps - ref_steps)[settled]) < 0.002
    theta_err = np.array([wrap_angle(a) for a in est[:, 2] - ref[:, 2]])
    assert np.max(np.abs(theta_err[settled])) < THETA_Q
    # A 2 pi jump in the update would show as rates off by radians per second.
    assert np.max(np.abs(est[:, 3] - ref[:, 3])[settled]) < 0.05
    assert np.max(np.abs(est[:, 1] - ref[:, 1])[settled]) < 0.015


def test_p3at_unwraps_relative_to_the_prediction():
    est = P3atEstimator()
    est.reset({"x": 0.0, "y": 0.0, "theta": math.pi - 0.002})
    # A reading just past -pi is 0.006 rad further on, not 2 pi - 0.006 back.
    state = est.step({"x": 0.0, "y": 0.0, "theta": -math.pi + 0.004}, {"v": 0.0, "omega": 0.0})
    assert state[3] > 0  # the heading rate is read as turning left, through pi
    # The estimate lies past pi too, and is reported wrapped.
    assert -math.pi <= state[2] < -math.pi + 0.004
    assert est.x_post[2] == state[2] and -math.pi <= est.policy_state()[1] < math.pi


def test_p3at_model_matches_the_plant_and_the_frame():
    plant_params = P3atParams()
    model = P3atModel()
    for f in fields(model):
        if hasattr(plant_params, f.name):
            assert getattr(model, f.name) == pytest.approx(getattr(plant_params, f.name)), f.name
    assert model.y_quantum == pytest.approx(Y_Q)
    assert model.theta_quantum == pytest.approx(THETA_Q, rel=1e-12)


def test_p3at_commands_are_saturated_like_the_robot():
    def predicted(command):
        est = P3atEstimator()
        est.reset({"x": 0.0, "y": 0.0, "theta": 0.5})
        return est.step(None, command)

    omega_max = math.radians(140.0)
    np.testing.assert_array_equal(
        predicted({"v": 5.0, "omega": 0.0}), predicted({"v": 0.7, "omega": 0.0})
    )
    np.testing.assert_array_equal(
        predicted({"v": 0.0, "omega": 10.0}), predicted({"v": 0.0, "omega": omega_max})
    )
    # Both limits at once: the outer wheel clips at 1.2 m/s, so the robot turns less.
    assert predicted({"v": 0.7, "omega": 10.0})[3] < predicted({"v": 0.0, "omega": 10.0})[3]
    np.testing.assert_array_equal(
        predicted({"v": 0.5, "omega": 1.0, "enable": 0}), predicted({"v": 0.0, "omega": 0.0})
    )


@pytest.mark.parametrize(
    "task, command",
    [("cartpole", {"force": 2.0}), ("p3at", {"v": 0.4, "omega": 1.5})],
    ids=["cartpole", "p3at"],
)
def test_prediction_follows_the_noise_free_plant(task, command):
    """Three predict-only cycles against the plant with its noise off: the model is the
    plant's (cart-pole: linearised about upright; P3-AT: exact, in odometry terms)."""
    if task == "cartpole":
        plant = CartPole(noise=False)
        plant.reset((0.0, 0.0, 7 * POLE_Q, 0.0))  # on a whole count: the reading is exact
        est = CartPoleEstimator()
        est.reset(cartpole_frame(plant))
    else:
        plant = P3at(noise=False)
        plant.reset((0.0, 0.0, 196 * THETA_Q))  # on a whole count: the reading is exact
        est = P3atEstimator()
        est.reset(p3at_frame(plant))
    for _ in range(3):
        if task == "cartpole":
            plant.step(command["force"], PERIOD)
        else:
            plant.step(command["v"], command["omega"], PERIOD)
        state = est.step(None, command)
    if task == "cartpole":
        truth = plant.state
        # Off only by the linearisation's second-order terms over 0.15 s.
        np.testing.assert_allclose(state, truth, rtol=0.005, atol=1e-5)
        assert np.max(np.abs(truth[[1, 3]])) > 0.1  # it did move
    else:
        odo = plant.odometry
        y_rate, theta_rate = odometry_rates(plant)
        truth = np.array([odo[1], y_rate, odo[2], theta_rate])
        # Off only by the odometry's tick quantisation.
        np.testing.assert_allclose(state, truth, rtol=1e-4, atol=1e-5)
        assert abs(truth[3]) > 1.0


# -- missing frames, staleness, bad input, reset: every estimator ----------------------------


def cartpole_case():
    plant = CartPole(rng=np.random.default_rng(5))
    plant.reset((0.0, 0.3, 0.05, 0.4))

    def advance(k):
        force = float(-LQR_GAIN @ plant.state)  # keeps the pole up, and moves the cart
        plant.step(force, PERIOD)
        return cartpole_frame(plant), {"force": force}

    def truth():
        s = plant.state
        return np.array([s[0], s[2]])

    return CartPoleEstimator(), cartpole_frame(plant), advance, truth


def p3at_case():
    plant = P3at(rng=np.random.default_rng(5))
    plant.reset((0.0, 0.0, 0.5))

    def advance(k):
        plant.step(0.4, 1.5, PERIOD)
        return p3at_frame(plant, k), {"v": 0.4, "omega": 1.5}

    def truth():
        o = plant.odometry
        return np.array([o[1], o[2]])

    return P3atEstimator(), p3at_frame(plant), advance, truth


CASES = {"cartpole": cartpole_case, "p3at": p3at_case}
POSITIONS = [0, 2]  # the measured components' rows in either state vector


def snapshot(est: Estimator):
    return (
        est.kf.x.copy(),
        est.kf.P.copy(),
        est.x_prior,
        est.x_post,
        est.predict_only_count,
        est._command,
    )


def assert_same(a, b):
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("task", list(CASES))
def test_missing_frames_predict_count_and_go_stale(task):
    est, first, advance, truth = CASES[task]()
    est.reset(first)
    for k in range(1, 11):
        est.step(*advance(k))
    frozen = est.state[POSITIONS]
    for miss in range(1, est.max_predict_only + 1):
        _, command = advance(10 + miss)
        state = est.step(None, command)
        assert est.predict_only_count == miss
        np.testing.assert_array_equal(est.x_post, est.x_prior)  # nothing but the prediction
    # The prediction followed the motion: far closer to the truth than the last estimate.
    off = np.abs(wrap_angle_pair(state[POSITIONS] - truth()))
    held = np.abs(wrap_angle_pair(frozen - truth()))
    assert np.all(off < 0.1 * held)
    # One miss more is stale; the estimator is left as it was.
    before = snapshot(est)
    with pytest.raises(EstimatorStale, match="max_predict_only=3"):
        est.step(None)
    assert_same(snapshot(est), before)
    assert isinstance(EstimatorStale("x"), RuntimeError)
    # A frame is an update again, and resets the count.
    est.step(*advance(30))
    assert est.predict_only_count == 0
    est.step(None)
    assert est.predict_only_count == 1


def wrap_angle_pair(d):
    return np.array([d[0], wrap_angle(float(d[1]))])


@pytest.mark.parametrize("task", list(CASES))
def test_max_predict_only_zero_refuses_any_miss(task):
    est = make_estimator(task)
    est.max_predict_only = 0
    with pytest.raises(EstimatorStale):
        est.step(None)


BAD_VALUES = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


@pytest.mark.parametrize("value", list(BAD_VALUES))
@pytest.mark.parametrize("task", list(CASES))
def test_non_finite_measurement_raises_and_leaves_the_state(task, value):
    est, first, advance, _ = CASES[task]()
    est.reset(first)
    for k in range(1, 6):
        frame, command = advance(k)
        est.step(frame, command)
    before = snapshot(est)
    frame, command = advance(6)
    for name in frame:
        bad = dict(frame, **{name: BAD_VALUES[value]})
        with pytest.raises(ValueError, match=f"signal {name} must be finite"):
            est.step(bad, command)
        assert_same(snapshot(est), before)
        with pytest.raises(ValueError, match="must be finite"):
            est.reset(bad)
        assert_same(snapshot(est), before)
    bad_command = {k: BAD_VALUES[value] for k in command}
    with pytest.raises(ValueError, match="must be finite"):
        est.step(frame, bad_command)
    assert_same(snapshot(est), before)
    assert np.all(np.isfinite(est.step(frame, command)))


@pytest.mark.parametrize("task", list(CASES))
def test_malformed_input_is_refused(task):
    est, first, _, _ = CASES[task]()
    with pytest.raises(ValueError, match="lacks"):
        est.step({"sync_counter": 1})
    with pytest.raises(ValueError, match="must be a number"):
        est.step({k: "abc" for k in first})
    with pytest.raises(TypeError, match="mapping"):
        est.step([0.0, 0.0])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="command lacks"):
        est.step(first, {"speed": 1.0})


@pytest.mark.parametrize("task", list(CASES))
def test_reset_from_a_first_measurement(task):
    est, first, advance, _ = CASES[task]()
    for k in range(1, 4):  # some history, to be forgotten
        est.step(*advance(k))
    est.step(None)
    est.reset(first)
    names = est.measurement_names
    expected = np.array([first[names[0]], 0.0, first[names[1]], 0.0])
    np.testing.assert_array_equal(est.x_post, expected)
    np.testing.assert_array_equal(est.state, expected)  # velocities 0 in both
    np.testing.assert_allclose(np.diag(est.P)[[0, 2]], np.diag(est.kf.R))
    assert est.predict_only_count == 0
    est.reset()
    np.testing.assert_array_equal(est.state, np.zeros(4))
    assert np.all(np.diag(est.P)[[0, 2]] > 100 * np.diag(est.kf.R))


@pytest.mark.parametrize("task", list(CASES))
def test_same_input_gives_bitwise_the_same_states(task):
    """Online and offline (rebuilding from logs) must agree: the estimator is deterministic."""
    runs = []
    for _ in range(2):
        est, first, advance, _ = CASES[task]()
        est.reset(first)
        runs.append([est.step(*advance(k)) if k % 4 else est.step(None) for k in range(1, 60)])
    np.testing.assert_array_equal(np.array(runs[0]), np.array(runs[1]))


def test_make_estimator_and_policy_state():
    cp = make_estimator("cartpole", 0.05)
    assert isinstance(cp, CartPoleEstimator) and cp.period == 0.05
    assert cp.policy_state().shape == (4,) and cp.policy_state_names == cp.state_names
    p3 = make_estimator("p3at")
    assert isinstance(p3, P3atEstimator) and p3.v == P3AT.v
    p3.reset({"x": 1.0, "y": 0.25, "theta": -1.0})
    np.testing.assert_array_equal(p3.policy_state(), [0.25, -1.0])
    assert p3.policy_state_names == P3AT.state_names
    with pytest.raises(ValueError, match="unknown task"):
        make_estimator("acrobot")
    with pytest.raises(ValueError, match="period"):
        CartPoleEstimator(0.0)
