"""The cart-pole plant (Quanser IP02 with the long pendulum).

The reference values here are derived in the tests from the parameters, independently of the
plant's code, from the Lagrangian

    T = (M + m) x'^2 / 2 + m l cos(theta) x' theta' + I theta'^2 / 2,  V = m g l cos(theta)

with theta = 0 upright, M the translating cart mass, I = J + m l^2 the pole about its pivot.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.plants.cartpole import CartPole, CartPoleParams
from hil.protocol.units import wrap_angle

P = CartPoleParams()
M = P.cart_mass + P.rotor_mass
m = P.pole_mass
l_ = P.pole_com
I_PIVOT = P.pole_inertia + m * l_**2
DT = 0.05  # the rig's control period

# Linearising the equations of motion about hanging (theta = pi + phi) and about upright
# (theta = phi) with F = 0 and no friction gives, with the cart free,
#     (M + m) x'' -+ m l phi'' = 0,   -+ m l x'' + I phi'' = -+ m g l phi     (hanging: upper)
# Eliminating x'' = +- m l phi'' / (M + m):
#     (I - m^2 l^2 / (M + m)) phi'' = -+ m g l phi
# so both the hanging frequency and the upright divergence rate are
#     omega^2 = lambda^2 = (M + m) m g l / ((M + m) I - m^2 l^2).
# With the cart held still (x'' = 0) it is the fixed-pivot pendulum, omega^2 = m g l / I.
OMEGA2_FREE = (M + m) * m * P.g * l_ / ((M + m) * I_PIVOT - (m * l_) ** 2)
OMEGA2_HELD = m * P.g * l_ / I_PIVOT


def quiet(params: CartPoleParams = P) -> CartPole:
    """No friction, no noise: the conservative rig."""
    return CartPole(params, friction=False, noise=False)


def test_the_derived_rates_are_those_of_this_rig():
    # A guard on the algebra above (numbers for the IP02 long pendulum): 5.27 rad/s free,
    # 4.75 rad/s held; if either moved, the parameters changed under the tests.
    assert math.sqrt(OMEGA2_FREE) == pytest.approx(5.275, abs=1e-3)
    assert math.sqrt(OMEGA2_HELD) == pytest.approx(4.755, abs=1e-3)


@pytest.mark.parametrize(
    "theta0",
    [math.pi - 0.3, 2.0, 0.5],
    ids=["hanging-small-swing", "hanging-large-swing", "released-near-upright-swings-round"],
)
def test_energy_is_conserved_without_friction_and_noise(theta0):
    """|E(t) - E(0)| <= 1e-6 |E(0)| over 10 s (RK4 at 1 ms gives about 1e-11)."""
    plant = quiet()
    plant.reset([0.0, 0.0, theta0, 0.0])
    e0 = plant.energy()
    assert abs(e0) > 0.1
    for _ in range(int(10.0 / DT)):
        plant.step(0.0, DT)
        assert not plant.at_track_end, "the test must keep the cart off the stops"
        assert abs(plant.energy() - e0) <= 1e-6 * abs(e0)
    assert abs(wrap_angle(plant.state[2] - theta0)) > 1e-3, "the pole did move"


@settings(max_examples=30, deadline=None)
@given(
    x0=st.floats(-0.1, 0.1),
    v0=st.floats(-0.1, 0.1),
    theta0=st.floats(-math.pi, math.pi),
    omega0=st.floats(-1.5, 1.5),
)
def test_energy_and_momentum_are_conserved_from_any_start(x0, v0, theta0, omega0):
    """With F = 0 and no friction, E and the horizontal momentum
    p = (M + m) x' + m l cos(theta) theta' are constants (1 s, bounds chosen so that the
    centre of mass cannot carry the cart to a stop)."""
    plant = quiet()
    plant.reset([x0, v0, theta0, omega0])

    def momentum(s: np.ndarray) -> float:
        return (M + m) * s[1] + m * l_ * math.cos(s[2]) * s[3]

    e0, p0 = plant.energy(), momentum(plant.state)
    for _ in range(20):
        plant.step(0.0, DT)
    assert not plant.at_track_end
    scale = m * P.g * l_ + abs(e0)
    assert abs(plant.energy() - e0) <= 1e-8 * scale
    assert abs(momentum(plant.state) - p0) <= 1e-8 * (M + m)


def test_friction_only_ever_removes_energy():
    start = [0.0, 0.3, 2.0, 1.0]
    plant, lossless = CartPole(noise=False), quiet()
    plant.reset(start)
    lossless.reset(start)
    e_prev = plant.energy()
    for _ in range(60):
        plant.step(0.0, DT)
        lossless.step(0.0, DT)
        e = plant.energy()
        assert e <= e_prev + 1e-12
        e_prev = e
    assert e_prev < lossless.energy() - 0.1, "3 s of IP02 friction dissipates a lot"


def upward_crossings(times: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Times where phi crosses zero upwards, linearly interpolated."""
    idx = np.nonzero((phi[:-1] < 0) & (phi[1:] >= 0))[0]
    return times[idx] - phi[idx] * (times[idx + 1] - times[idx]) / (phi[idx + 1] - phi[idx])


@pytest.mark.parametrize(
    ("held", "omega2"),
    [(False, OMEGA2_FREE), (True, OMEGA2_HELD)],
    ids=["cart-free", "cart-held-against-the-stop"],
)
def test_small_oscillations_of_the_hanging_pole_have_the_linearised_frequency(held, omega2):
    """The period of a 0.01 rad swing about theta = pi is 2 pi / omega within 0.1 %.

    Held: a full force pushes the cart into the right-hand stop, where it stays.
    """
    plant = quiet()
    force = P.max_force if held else 0.0
    x0 = P.track_limit if held else 0.0
    plant.reset([x0, 0.0, math.pi + 0.01, 0.0])
    dt = 0.01
    times, phi = [0.0], [0.01]
    for k in range(1, 1001):  # 10 s, about 8 periods
        plant.step(force, dt)
        assert plant.at_track_end == held
        times.append(k * dt)
        phi.append(wrap_angle(plant.state[2] - math.pi))
    crossings = upward_crossings(np.array(times), np.array(phi))
    assert len(crossings) >= 7
    period = float(np.mean(np.diff(crossings)))
    assert period == pytest.approx(2 * math.pi / math.sqrt(omega2), rel=1e-3)


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["leaning-right", "leaning-left"])
def test_a_pole_released_near_upright_falls_in_the_linearised_time(sign):
    """From 0.05 rad at rest with no force the linear model gives
    theta(t) = theta0 cosh(lambda t); the pole passes pi/15 at acosh(theta_f/theta0)/lambda
    (0.400 s here). The nonlinear fall agrees within 2 %, and the cart recoils."""
    theta0, theta_f = 0.05, math.pi / 15
    t_pred = math.acosh(theta_f / theta0) / math.sqrt(OMEGA2_FREE)
    plant = quiet()
    plant.reset([0.0, 0.0, sign * theta0, 0.0])
    dt = 0.001
    prev = sign * theta0
    t_cross = None
    for k in range(1, 2001):
        plant.step(0.0, dt)
        th = plant.state[2]
        if abs(th) >= theta_f:
            t_cross = (k - 1) * dt + (theta_f - abs(prev)) / (abs(th) - abs(prev)) * dt
            break
        prev = th
    assert t_cross is not None, "the pole did not fall within 2 s"
    assert t_cross == pytest.approx(t_pred, rel=0.02)
    assert np.sign(plant.state[0]) == -sign, "the cart moves away from the falling pole"


def test_upright_at_rest_is_an_equilibrium():
    plant = quiet()
    plant.reset([0.1, 0.0, 0.0, 0.0])
    for _ in range(20):
        plant.step(0.0, DT)
    np.testing.assert_array_equal(plant.state, [0.1, 0.0, 0.0, 0.0])


def test_force_towards_the_lean_rights_the_pole():
    a, b = quiet(), quiet()
    a.reset([0.0, 0.0, 0.1, 0.0])
    b.reset([0.0, 0.0, 0.1, 0.0])
    a.step(0.0, DT)
    b.step(5.0, DT)
    assert b.state[3] < a.state[3]
    assert b.state[1] > 0


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-0.2, 0.2),
    xd=st.floats(-1.0, 1.0),
    th=st.floats(-math.pi, math.pi),
    thd=st.floats(-5.0, 5.0),
    force=st.floats(-10.0, 10.0),
)
def test_the_dynamics_are_mirror_symmetric(x, xd, th, thd, force):
    a, b = CartPole(noise=False), CartPole(noise=False)
    a.reset([x, xd, th, thd])
    b.reset([-x, -xd, -th, -thd])
    a.step(force, DT)
    b.step(-force, DT)
    np.testing.assert_allclose(b.state, -a.state, rtol=1e-12, atol=1e-12)


# -- track ends ------------------------------------------------------------------------------


def test_the_track_end_stops_the_cart_and_holds_it_while_pushed():
    plant = CartPole(noise=False)
    plant.reset([0.3, 0.0, math.pi, 0.0])
    for _ in range(40):  # 2 s at full force: without the stop it would be far past 0.5 m
        plant.step(P.max_force, DT)
        assert plant.state[0] <= P.track_limit
    assert plant.at_track_end
    assert plant.state[0] == P.track_limit and plant.state[1] == 0.0
    plant.step(-P.max_force, DT)
    assert not plant.at_track_end
    assert plant.state[0] < P.track_limit and plant.state[1] < 0


def test_the_left_end_stops_the_cart_too():
    plant = CartPole(noise=False)
    plant.reset([-0.3, -1.0, math.pi, 0.0])
    for _ in range(40):
        plant.step(-P.max_force, DT)
    assert plant.at_track_end
    assert plant.state[0] == -P.track_limit and plant.state[1] == 0.0


@pytest.mark.parametrize("v", [0.8, -0.8], ids=["into-the-right-stop", "into-the-left-stop"])
def test_at_the_impact_the_pole_keeps_its_angular_momentum_about_the_pivot(v):
    """Without gravity, a cart coasting into a stop with a tilted, still pole: the stop's
    impulse acts at the cart, so theta' jumps to m l cos(theta) v / I and then stays (the
    pivot is fixed, no torque); the kinetic energy of the cart's motion is lost. The pole
    leans towards the stop, so its centripetal pull keeps the cart against it."""
    params = CartPoleParams(g=0.0)
    plant = quiet(params)
    theta = float(np.sign(v)) * 0.3
    plant.reset([np.sign(v) * (P.track_limit - 0.02), v, theta, 0.0])
    e_before = plant.energy()
    plant.step(0.0, DT)  # reaches the stop after 25 ms
    assert plant.at_track_end
    expected_rate = m * l_ * math.cos(theta) * v / I_PIVOT
    assert plant.state[3] == pytest.approx(expected_rate, rel=1e-12)
    assert np.sign(plant.state[3]) == np.sign(v), "the pole is thrown towards the stop"
    assert plant.energy() < e_before


def test_a_swinging_pole_pulls_the_cart_off_the_stop():
    """Resting against the stop with no force, a pole swinging away drags the cart along."""
    plant = quiet()
    plant.reset([P.track_limit, 0.0, math.pi + 0.5, 0.0])
    left = False
    for _ in range(40):
        plant.step(0.0, DT)
        assert plant.state[0] <= P.track_limit
        left = left or not plant.at_track_end
    assert left


def test_reset_rejects_bad_states():
    plant = CartPole()
    with pytest.raises(ValueError, match="shape"):
        plant.reset([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        plant.reset([0.0, float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError, match="beyond the track"):
        plant.reset([0.6, 0.0, 0.0, 0.0])


def test_step_rejects_bad_inputs():
    plant = CartPole()
    with pytest.raises(ValueError, match="force"):
        plant.step(float("inf"), DT)
    with pytest.raises(ValueError, match="dt"):
        plant.step(0.0, 0.0)
    with pytest.raises(ValueError, match="dt"):
        plant.step(0.0, float("nan"))


def test_params_are_validated():
    with pytest.raises(ValueError, match="pole_mass"):
        CartPoleParams(pole_mass=0.0)
    with pytest.raises(ValueError, match="track_limit"):
        CartPoleParams(track_limit=float("inf"))
    with pytest.raises(TypeError, match="Generator"):
        CartPole(rng=3)  # type: ignore[arg-type]


def test_the_track_is_longer_than_the_task_allows():
    assert P.track_limit > 0.4


# -- saturation, noise, determinism ----------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(excess=st.floats(1.0, 1e6), sign=st.sampled_from([1.0, -1.0]))
def test_the_force_saturates(excess, sign):
    start = [0.0, 0.2, 0.1, -0.3]
    a, b, c = CartPole(noise=False), CartPole(noise=False), CartPole(noise=False)
    for plant in (a, b, c):
        plant.reset(start)
    a.step(sign * P.max_force * excess, DT)
    b.step(sign * P.max_force, DT)
    c.step(sign * P.max_force * 0.5, DT)
    np.testing.assert_array_equal(a.state, b.state)
    assert a.applied_force == sign * P.max_force
    assert not np.array_equal(b.state, c.state)


def test_noise_is_deterministic_given_the_seed():
    def run(seed: int) -> np.ndarray:
        plant = CartPole(rng=np.random.default_rng(seed))
        plant.reset([0.0, 0.0, 0.05, 0.0])
        for _ in range(10):
            plant.step(1.0, DT)
        return plant.state

    np.testing.assert_array_equal(run(4), run(4))
    assert not np.array_equal(run(4), run(5))


def test_the_noise_is_held_over_its_period_whatever_the_caller_slices():
    """One 0.05 s call and five 0.01 s calls see the same noise sample."""
    a = CartPole(rng=np.random.default_rng(1))
    b = CartPole(rng=np.random.default_rng(1))
    a.reset([0.0, 0.0, 0.1, 0.0])
    b.reset([0.0, 0.0, 0.1, 0.0])
    a.step(2.0, 0.05)
    for _ in range(5):
        b.step(2.0, 0.01)
    np.testing.assert_allclose(a.state, b.state, rtol=1e-12, atol=1e-14)
    assert a.applied_force == b.applied_force != 2.0


def test_the_force_noise_has_the_documented_spread():
    plant = CartPole(rng=np.random.default_rng(0), friction=False)
    plant.reset([0.0, 0.0, math.pi, 0.0])
    errors = []
    for _ in range(400):
        plant.step(0.0, P.noise_period)
        errors.append(plant.applied_force)
    assert np.std(errors) == pytest.approx(P.force_noise_std, rel=0.15)
    assert abs(np.mean(errors)) < 4 * P.force_noise_std / math.sqrt(400)


def test_without_noise_the_generator_is_never_used():
    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    plant = CartPole(rng=rng, noise=False)
    plant.reset([0.0, 0.0, 0.1, 0.0])
    for _ in range(5):
        plant.step(3.0, DT)
    assert rng.bit_generator.state == before


# -- encoders ---------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-P.track_limit, P.track_limit), theta=st.floats(-20.0, 20.0))
def test_measure_is_quantised_to_whole_counts_within_half_a_count(x, theta):
    plant = CartPole(noise=False)
    plant.reset([x, 0.0, theta, 0.0])
    position, angle = plant.measure()
    res_x = 56 * (0.01 / 6.01) / 4096  # IP02 cart: 56-tooth pinion, 6.01 teeth/cm rack
    res_th = 2 * math.pi / 4096
    assert P.cart_m_per_count == pytest.approx(res_x, rel=1e-15)
    counts_x, counts_th = position / res_x, angle / res_th
    assert abs(counts_x - round(counts_x)) < 1e-6
    assert abs(counts_th - round(counts_th)) < 1e-6
    assert abs(position - x) <= res_x / 2 * (1 + 1e-9)
    assert abs(wrap_angle(angle - theta)) <= res_th / 2 * (1 + 1e-9)
    assert -math.pi <= angle < math.pi


def test_measure_reports_the_count_not_the_truth():
    plant = CartPole(noise=False)
    res_th = P.pole_rad_per_count
    plant.reset([1e-6, 0.0, 0.4 * res_th, 0.0])
    assert plant.measure() == (0.0, 0.0)
    plant.reset([0.0, 0.0, 0.6 * res_th, 0.0])
    assert plant.measure()[1] == res_th
    assert plant.encoder_counts() == (0, 1)
    assert plant.state[2] == 0.6 * res_th


def test_state_is_a_copy():
    plant = CartPole(noise=False)
    plant.reset([0.1, 0.0, 0.2, 0.0])
    s = plant.state
    s[0] = 99.0
    assert plant.state[0] == 0.1
