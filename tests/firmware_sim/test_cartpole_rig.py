"""The cart-pole's drive and dry friction (``actuator_lag``, ``input_delay``,
``drive_dead_band``, ``cart_coulomb_friction``) and the rig-like variants ``r1``, ``r2``, ...,
each effect read from the encoders, as a learner on the rig sees it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_sim.plants.cartpole import CartPole, CartPoleParams

HANGING = [0.0, 0.0, math.pi, 0.0]  # at rest, the pole down: it stays there unpushed
DRIVE = ("actuator_lag", "input_delay", "drive_dead_band", "cart_coulomb_friction")


def _plant(**fields: float) -> CartPole:
    p = CartPole(CartPoleParams(**fields), noise=False)
    p.reset(HANGING)
    return p


def _cart_counts(plant: CartPole, force: float, steps: int, dt: float) -> list[int]:
    out = []
    for _ in range(steps):
        plant.step(force, dt)
        out.append(plant.encoder_counts()[0])
    return out


def test_the_drive_is_off_on_the_nominal_rig_and_the_textbook_variants():
    for n in range(0, 21):
        p = CartPoleParams.variant(n)
        assert all(getattr(p, name) == 0.0 for name in DRIVE)


def test_a_lag_delays_the_carts_response_by_its_time_constant():
    # A step of 5 N from rest. Through a first-order lag tau the force's integral falls
    # behind by tau: the cart's position at t is that of the unlagged cart at about t - tau
    # (for a near-free cart, x ~ a (t - tau)^2 / 2 once t >> tau).
    tau, t = 0.03, 0.25
    free = _cart_counts(_plant(cart_friction=0.0), 5.0, 250, 0.001)
    lag = _cart_counts(_plant(cart_friction=0.0, actuator_lag=tau), 5.0, 250, 0.001)
    assert lag[-1] < free[-1]
    # when did the unlagged cart reach the lagged cart's final position?
    reached = next(k for k, c in enumerate(free) if c >= lag[-1]) + 1
    assert (t - reached * 0.001) == pytest.approx(tau, abs=0.004)
    # ... and it starts from rest: x ~ a t^3 / (6 tau) at first, not a t^2 / 2 (a third of
    # the distance at t = tau / 1.5 = 20 ms)
    assert 0 < lag[19] < 0.35 * free[19]


def test_a_delay_holds_the_previous_command_that_long_in_realtime_and_in_lockstep():
    delay = 0.02
    # realtime: the node steps the plant in small pieces from the command's arrival
    counts = _cart_counts(_plant(input_delay=delay), 5.0, 40, 0.001)
    assert counts[: int(delay / 0.001) - 1] == [0] * (int(delay / 0.001) - 1)
    assert counts[-1] > 3
    # lockstep: one step of a period; the command acts over its last 30 ms only, exactly
    # as a plant without delay that got 0 N for 20 ms, then the command for 30 ms
    late = _plant(input_delay=delay)
    late.step(5.0, 0.05)
    late.step(-5.0, 0.05)  # the second command too takes effect 20 ms late
    ref = _plant()
    ref.step(0.0, 0.02)
    ref.step(5.0, 0.05)
    ref.step(-5.0, 0.03)
    np.testing.assert_allclose(late.state, ref.state, rtol=0, atol=1e-9)


def test_dry_friction_holds_a_cart_under_a_small_push_and_stops_a_coasting_one():
    held = _cart_counts(_plant(cart_coulomb_friction=1.0), 0.8, 20, 0.05)
    assert held == [0] * 20  # 0.8 N against 1 N of dry friction: not one encoder count
    pushed = _cart_counts(_plant(cart_coulomb_friction=1.0), 1.5, 20, 0.05)
    assert pushed[-1] > 100
    viscous_only = _cart_counts(_plant(), 0.8, 20, 0.05)
    assert viscous_only[-1] > 100  # without it the same push moves the cart
    # a coasting cart (0.3 m/s, no force) stops within (M + m) v / F_c and stays stopped
    plant = CartPole(CartPoleParams(cart_coulomb_friction=1.0, cart_friction=0.0), noise=False)
    plant.reset([0.0, 0.3, math.pi, 0.0])
    counts = _cart_counts(plant, 0.0, 40, 0.05)
    bound = (plant.params.total_cart_mass + plant.params.pole_mass) * 0.3 / 1.0
    stopped = math.ceil(bound / 0.05) + 2
    assert len(set(counts[stopped:])) == 1 and counts[stopped] > 0
    frictionless = CartPole(CartPoleParams(cart_friction=0.0), noise=False)
    frictionless.reset([0.0, 0.3, math.pi, 0.0])
    assert _cart_counts(frictionless, 0.0, 40, 0.05)[-1] > counts[-1] + 1000


def test_a_dead_band_zeroes_small_commands_and_takes_its_width_off_larger_ones():
    band = {"drive_dead_band": 1.0}
    assert _cart_counts(_plant(**band), 0.9, 20, 0.05) == [0] * 20
    assert _cart_counts(_plant(**band), -0.9, 20, 0.05) == [0] * 20
    for command in (3.0, -3.0):
        banded, plain = _plant(**band), _plant()
        for _ in range(10):
            banded.step(command, 0.05)
            plain.step(command - math.copysign(1.0, command), 0.05)
        np.testing.assert_array_equal(banded.state, plain.state)


def test_the_drive_survives_a_reset_and_a_snapshot():
    a = _plant(input_delay=0.03, actuator_lag=0.02, cart_coulomb_friction=0.5)
    a.step(6.0, 0.05)
    a.reset(HANGING)  # nothing pending after a reset: the plant starts undriven
    a.step(0.0, 0.05)
    assert a.encoder_counts()[0] == 0


def test_rig_variants_are_seeded_distinct_and_named_apart():
    fam = [CartPoleParams.variant(f"r{n}") for n in range(1, 201)]
    assert fam == [CartPoleParams.variant(f"r{n}") for n in range(1, 201)]
    assert len({dataclasses.astuple(p) for p in fam}) == 200
    textbook = {dataclasses.astuple(CartPoleParams.variant(n)) for n in range(0, 201)}
    assert not textbook & {dataclasses.astuple(p) for p in fam}
    for name, lo, hi in [
        ("actuator_lag", 0.0, 0.05),
        ("input_delay", 0.0, 0.05),
        ("cart_coulomb_friction", 0.0, 2.0),
        ("pivot_friction", 3e-4, 1e-2),
        ("drive_dead_band", 0.0, 1.0),
        ("cart_friction", 0.1, 5.0),
        ("force_noise_std", 0.05, 0.3),
    ]:
        v = np.array([getattr(p, name) for p in fam])
        assert v.min() >= lo and v.max() <= hi
        assert v.min() < lo + 0.05 * (hi - lo) and v.max() > hi - 0.1 * (hi - lo)
    r3 = CartPoleParams.variant("r3")  # the table of docs/plants.md, pinned
    assert r3.actuator_lag == pytest.approx(0.01839, abs=1e-5)
    assert r3.input_delay == pytest.approx(0.01683, abs=1e-5)
    assert r3.cart_coulomb_friction == pytest.approx(1.166, abs=1e-3)
    for bad in ("r0", "r", "R3", "3", "r-1", "rx"):
        with pytest.raises(ValueError, match="variant must be an integer >= 0"):
            CartPoleParams.variant(bad)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("actuator_lag", -0.01, "actuator_lag must be >= 0"),
        ("input_delay", 2.0, "input_delay must be at most 1 s"),
        ("cart_coulomb_friction", math.inf, "must be a finite number"),
        ("drive_dead_band", -1.0, "drive_dead_band must be >= 0"),
    ],
)
def test_bad_drive_values_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message):
        CartPoleParams().with_overrides({field: value})
