"""The cart-pole's constants (:class:`CartPoleParams`) and its two seeded families of variants.

The physics that uses them is :mod:`firmware_sim.plants.cartpole`; ``docs/plants.md`` lists
every constant with its source. Two families share the constants' ranges:

* the textbook variants ``variant(n)``, n >= 1: other masses, pole length, cart friction and
  force noise, the same equations;
* the rig-like variants ``variant("rN")``, N >= 1: the same kinds of constants drawn from a
  seed of their own, plus what a driven bench rig has and the textbook equations do not (a
  lag and a delay of the drive, its dead band, dry friction on the cart, another pivot
  friction).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import ClassVar

import numpy as np

from firmware_sim.plants.params import check_variant, log_uniform, with_overrides
from hil.protocol import counts_per_turn, signal_scale

__all__ = [
    "CARTPOLE_RIG_VARIANT_SEED",
    "CARTPOLE_VARIANT_SEED",
    "CartPoleParams",
    "rig_variant_number",
]

#: Variant n >= 1 is drawn from ``np.random.default_rng(CARTPOLE_VARIANT_SEED + n)``.
CARTPOLE_VARIANT_SEED = 20_140_000
#: Rig-like variant "rN" is drawn from ``np.random.default_rng(CARTPOLE_RIG_VARIANT_SEED + N)``.
CARTPOLE_RIG_VARIANT_SEED = 20_142_800

_RIG = re.compile(r"r([1-9][0-9]*)")

#: The fields that may be zero (every other number must be positive).
_MAY_BE_ZERO = (
    "g",
    "cart_friction",
    "pivot_friction",
    "force_noise_std",
    "actuator_lag",
    "input_delay",
    "cart_coulomb_friction",
    "drive_dead_band",
)


def rig_variant_number(n: object) -> int | None:
    """N for a rig-like variant name ``"rN"`` (N >= 1), None for anything else."""
    if isinstance(n, str):
        m = _RIG.fullmatch(n.strip())
        if m:
            return int(m.group(1))
    return None


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants of the rig (Quanser IP02 cart with the long single pendulum).

    The translating mass is ``cart_mass + rotor_mass``: the motor rotor's inertia as seen at
    the cart through the gearbox and pinion, Kg^2 Jm / r_mp^2 = 3.71^2 * 3.90e-7 / 6.35e-3^2.

    The drive: the command takes effect ``input_delay`` seconds after it arrives; the drive
    gives no force for a command within +-``drive_dead_band`` and the command less the band
    beyond it; the force follows that with a first-order lag of time constant
    ``actuator_lag``. ``cart_coulomb_friction`` is the cart's dry friction (it holds a cart at
    rest against a smaller push). All four are 0 on the nominal rig and the textbook variants.

    Variants (:meth:`variant`): ``variant(0)`` is this nominal rig; ``variant(n)``, n >= 1, is
    drawn from ``np.random.default_rng(CARTPOLE_VARIANT_SEED + n)``, in this order:

    * ``cart_mass`` times a factor log-uniform in [0.5, 2] (another cart, extra weights);
    * ``pole_mass`` times a factor k_m log-uniform in [0.5, 2];
    * ``pole_com`` times a factor k_l uniform in [0.7, 1.3];
    * ``pole_inertia`` times k_m k_l^2: J of a rigid body scales with mass x length^2, so the
      variant is the nominal pole's shape, heavier or lighter and scaled in length, and
      J / (m l^2) stays that of the nominal pole;
    * ``cart_friction`` log-uniform in [0.1, 5] N s/m (a free-running to a sticky cart);
    * ``force_noise_std`` uniform in [0.05, 0.3] N.

    ``variant("rN")``, N >= 1, the rig-like family, is drawn from
    ``np.random.default_rng(CARTPOLE_RIG_VARIANT_SEED + N)``: the six above in the same order
    and ranges, then ``actuator_lag`` uniform in [0, 0.05] s, ``input_delay`` uniform in
    [0, 0.05] s (up to one control period), ``cart_coulomb_friction`` uniform in [0, 2] N,
    ``pivot_friction`` log-uniform in [3e-4, 1e-2] N m s/rad and ``drive_dead_band`` uniform
    in [0, 1] N.

    Everything else is the nominal rig's, in particular ``rotor_mass`` (the same motor and
    gearbox), the track, the force limit and the encoders. :meth:`with_overrides` sets fields
    by name (validated) on top; ``firmware-sim plants --plant cartpole --variants 10`` (and
    ``--variants r10``) prints the tables of docs/plants.md.
    """

    #: How variant n >= 1 differs from the nominal rig, by field (the CLI's listing).
    VARIATION: ClassVar[dict[str, str]] = {
        "cart_mass": "x [0.5, 2], log-uniform",
        "pole_mass": "x k_m, k_m in [0.5, 2], log-uniform",
        "pole_com": "x k_l, k_l in [0.7, 1.3], uniform",
        "pole_inertia": "x k_m k_l^2 (the same pole shape)",
        "cart_friction": "[0.1, 5] N s/m, log-uniform",
        "force_noise_std": "[0.05, 0.3] N, uniform",
    }
    #: How rig-like variant rN differs from the nominal rig, by field.
    RIG_VARIATION: ClassVar[dict[str, str]] = {
        **VARIATION,
        "actuator_lag": "[0, 0.05] s, uniform",
        "input_delay": "[0, 0.05] s, uniform",
        "cart_coulomb_friction": "[0, 2] N, uniform",
        "pivot_friction": "[3e-4, 1e-2] N m s/rad, log-uniform",
        "drive_dead_band": "[0, 1] N, uniform",
    }

    cart_mass: float = 0.57  # kg, IP02 cart with its cable connectors, no extra weight
    rotor_mass: float = 3.71**2 * 3.90e-7 / 6.35e-3**2  # kg, = 0.1331, reflected rotor inertia
    pole_mass: float = 0.230  # kg, long pendulum with its T-fitting
    pole_com: float = 0.3302  # m, pivot to the pole's centre of gravity
    pole_inertia: float = 7.88e-3  # kg m^2, about the pole's centre of gravity
    g: float = 9.81  # m/s^2
    cart_friction: float = 4.3  # N/(m/s), IP02 equivalent viscous damping at the pinion
    pivot_friction: float = 0.0024  # N m/(rad/s), viscous damping at the pendulum axis
    track_limit: float = 0.5  # m, half-length of the travel: hard stops at +-track_limit
    max_force: float = 10.0  # N, saturation (motor stall force at its 6 V nominal: 10.3 N)
    substep: float = 1e-3  # s, largest RK4 substep (50 per 0.05 s control period)
    # The encoders' resolutions are the CartPoleEncoders frame's, read from the DBC: the pole
    # encoder has 1024 lines in quadrature (4096 counts a turn); the cart's 56-tooth pinion
    # on a 6.01 teeth/cm rack turns a 4096-count encoder (2.2749e-5 m a count).
    pole_counts_per_rev: int = counts_per_turn("CartPoleEncoders", "pole_angle")
    cart_m_per_count: float = signal_scale("CartPoleEncoders", "cart_position")  # m/count
    force_noise_std: float = 0.1  # N, Gaussian actuation noise (1 % of max_force)
    noise_period: float = 0.05  # s, the noise is redrawn every noise_period of plant time
    # The drive and the dry friction (0: the textbook rig)
    actuator_lag: float = 0.0  # s, time constant of the force's first-order lag
    input_delay: float = 0.0  # s, from a command's arrival to its taking effect
    cart_coulomb_friction: float = 0.0  # N, dry friction on the cart
    drive_dead_band: float = 0.0  # N, commands within +-this give no force

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"CartPoleParams.{f.name} must be a finite number, got {value!r}")
            may_be_zero = f.name in _MAY_BE_ZERO
            if value < 0 or (value == 0 and not may_be_zero):
                bound = ">= 0" if may_be_zero else "> 0"
                raise ValueError(f"CartPoleParams.{f.name} must be {bound}, got {value!r}")
        if self.pole_counts_per_rev % 2:
            raise ValueError(
                f"CartPoleParams.pole_counts_per_rev must be even, got {self.pole_counts_per_rev}"
            )
        if self.input_delay > 1.0:
            raise ValueError(
                f"CartPoleParams.input_delay must be at most 1 s, got {self.input_delay!r}"
            )

    @classmethod
    def variant(cls, n: int | str) -> CartPoleParams:
        """Member ``n`` of a seeded family of rigs (see the class docstring): 0 is the
        nominal rig, n >= 1 a textbook variant, ``"rN"`` (N >= 1) a rig-like one; the same
        draw on every machine. ValueError for anything else."""
        rig = rig_variant_number(n)
        if rig is not None:
            return cls._draw(CARTPOLE_RIG_VARIANT_SEED + rig, rig_like=True)
        n = check_variant(n)
        return cls() if n == 0 else cls._draw(CARTPOLE_VARIANT_SEED + n, rig_like=False)

    @classmethod
    def _draw(cls, seed: int, *, rig_like: bool) -> CartPoleParams:
        nominal = cls()
        rng = np.random.default_rng(seed)
        k_cart = log_uniform(rng, 0.5, 2.0)
        k_m = log_uniform(rng, 0.5, 2.0)
        k_l = float(rng.uniform(0.7, 1.3))
        friction = log_uniform(rng, 0.1, 5.0)
        noise_std = float(rng.uniform(0.05, 0.3))
        out = replace(
            nominal,
            cart_mass=nominal.cart_mass * k_cart,
            pole_mass=nominal.pole_mass * k_m,
            pole_com=nominal.pole_com * k_l,
            pole_inertia=nominal.pole_inertia * k_m * k_l**2,
            cart_friction=friction,
            force_noise_std=noise_std,
        )
        if not rig_like:
            return out
        return replace(
            out,
            actuator_lag=float(rng.uniform(0.0, 0.05)),
            input_delay=float(rng.uniform(0.0, 0.05)),
            cart_coulomb_friction=float(rng.uniform(0.0, 2.0)),
            pivot_friction=log_uniform(rng, 3e-4, 1e-2),
            drive_dead_band=float(rng.uniform(0.0, 1.0)),
        )

    def with_overrides(self, overrides: Mapping[str, object]) -> CartPoleParams:
        """A copy with the named fields set (numbers or strings); ValueError for an unknown
        name (listing the valid ones) or a bad value. Nothing else follows an override."""
        return with_overrides(self, overrides)

    @property
    def total_cart_mass(self) -> float:
        """M, everything that translates with the cart (kg)."""
        return self.cart_mass + self.rotor_mass

    @property
    def pole_inertia_pivot(self) -> float:
        """I = J + m l^2, the pole's inertia about the pivot (kg m^2)."""
        return self.pole_inertia + self.pole_mass * self.pole_com**2

    @property
    def pole_rad_per_count(self) -> float:
        """Pole encoder resolution (rad/count)."""
        return 2.0 * math.pi / self.pole_counts_per_rev
