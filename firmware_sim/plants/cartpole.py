"""The paper's real rig: a cart on a track carrying a free pole, driven by a horizontal force.

The constants are those of a typical lab linear inverted pendulum, the Quanser IP02 cart with
its long (24 inch) single pendulum, from Quanser's *IP01 and IP02 - Single Inverted Pendulum
(SIP) User Manual* (Table 6, pendulum) and the IP02 model parameters Quanser ships with its
course files (``config_ip02``: cart, motor, gearbox, encoders). ``docs/plants.md`` lists every
constant with its source.

Conventions
-----------
The track runs along x, positive to the right. ``theta`` is the pole's angle from UPRIGHT,
positive when the pole leans towards +x, so the pole's centre of gravity is at
(x + l sin(theta), l cos(theta)). A positive force pushes the cart towards +x. Pushing
towards the lean (F > 0 for theta > 0) rights the pole; theta = pi is hanging down.

Dynamics
--------
With M the translating cart mass, m the pole mass, l the pivot-to-CoG distance, J the pole's
inertia about its CoG and I = J + m l^2 its inertia about the pivot, Lagrange's equations of

    T = (M + m) x'^2 / 2 + m l cos(theta) x' theta' + I theta'^2 / 2,   V = m g l cos(theta)

with viscous friction b_c at the cart and b_p at the pivot are (full nonlinear model)

    (M + m) x''         + m l cos(theta) theta'' = F - b_c x' + m l sin(theta) theta'^2
    m l cos(theta) x''  + I theta''              = m g l sin(theta) - b_p theta'

solved for (x'', theta'') by Cramer's rule; the determinant
(M + m) I - m^2 l^2 cos^2(theta) >= (M + m) J + M m l^2 > 0 never vanishes.

Track ends
----------
The cart hits a hard, perfectly inelastic stop at +-``track_limit``. At the impact the cart's
position is clamped and its velocity zeroed; the stop acts on the cart through an impulse,
which (from the same mass matrix) changes the pole's rate by

    delta theta' = m l cos(theta) x'_before / I,

i.e. the pole's angular momentum about the pivot is conserved through the impact: a cart that
slams into the right-hand stop throws the pole towards +x. While the cart rests against a stop
it is held there (x' = 0) and the pole swings about a fixed pivot,
I theta'' = m g l sin(theta) - b_p theta'; the cart leaves the stop as soon as its free
acceleration (what it would be without the stop) points away from it, that is as soon as the
stop would have to pull instead of push.

Integration and noise
---------------------
Classical Runge-Kutta (RK4) with fixed substeps of at most ``params.substep`` (1 ms: 50 per
0.05 s control period); the force is held over each call of :meth:`CartPole.step` and is
saturated at +-``max_force``. Actuation noise: a Gaussian force error of standard deviation
``force_noise_std`` is added to the command, redrawn every ``noise_period`` of plant time
(zero-order hold, so its statistics do not depend on how the caller slices time); the sum is
saturated. All randomness comes from the ``np.random.Generator`` passed in; with
``noise=False`` the generator is never touched.

Encoders
--------
:meth:`CartPole.measure` returns what the node reports on CAN: the cart position and the pole
angle rounded to whole encoder counts (4096 counts per revolution on the pole, quadrature;
56-tooth pinion on a 6.01 teeth/cm rack and a 4096-count encoder on the cart, 22.75 um per
count). The pole angle is reported wrapped to [-pi, pi).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from firmware_sim.plants.base import NodePlant, PlantSpec
from firmware_sim.plants.params import check_variant, log_uniform, with_overrides
from hil.protocol import counts_per_turn, signal_scale
from hil.tasks import CARTPOLE

__all__ = ["CARTPOLE_VARIANT_SEED", "CartPole", "CartPoleParams"]

#: Variant n >= 1 is drawn from ``np.random.default_rng(CARTPOLE_VARIANT_SEED + n)``.
CARTPOLE_VARIANT_SEED = 20_140_000


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants of the rig (Quanser IP02 cart with the long single pendulum).

    The translating mass is ``cart_mass + rotor_mass``: the motor rotor's inertia as seen at
    the cart through the gearbox and pinion, Kg^2 Jm / r_mp^2 = 3.71^2 * 3.90e-7 / 6.35e-3^2.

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

    Everything else is the nominal rig's, in particular ``rotor_mass`` (the same motor and
    gearbox), the track, the force limit and the encoders. :meth:`with_overrides` sets fields
    by name (validated) on top; ``firmware-sim plants --plant cartpole --variants 10`` prints
    the table of docs/plants.md.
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

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"CartPoleParams.{f.name} must be a finite number, got {value!r}")
            may_be_zero = f.name in ("g", "cart_friction", "pivot_friction", "force_noise_std")
            if value < 0 or (value == 0 and not may_be_zero):
                bound = ">= 0" if may_be_zero else "> 0"
                raise ValueError(f"CartPoleParams.{f.name} must be {bound}, got {value!r}")
        if self.pole_counts_per_rev % 2:
            raise ValueError(
                f"CartPoleParams.pole_counts_per_rev must be even, got {self.pole_counts_per_rev}"
            )

    @classmethod
    def variant(cls, n: int) -> CartPoleParams:
        """Member ``n`` of the seeded family of rigs (see the class docstring): 0 is the
        nominal rig, n >= 1 the same draw on every machine. ValueError for n < 0."""
        n = check_variant(n)
        nominal = cls()
        if n == 0:
            return nominal
        rng = np.random.default_rng(CARTPOLE_VARIANT_SEED + n)
        k_cart = log_uniform(rng, 0.5, 2.0)
        k_m = log_uniform(rng, 0.5, 2.0)
        k_l = float(rng.uniform(0.7, 1.3))
        friction = log_uniform(rng, 0.1, 5.0)
        noise_std = float(rng.uniform(0.05, 0.3))
        return replace(
            nominal,
            cart_mass=nominal.cart_mass * k_cart,
            pole_mass=nominal.pole_mass * k_m,
            pole_com=nominal.pole_com * k_l,
            pole_inertia=nominal.pole_inertia * k_m * k_l**2,
            cart_friction=friction,
            force_noise_std=noise_std,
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


class CartPole:
    """A cart-pole on a finite track, integrated with fixed-step RK4.

    Parameters
    ----------
    params : CartPoleParams, optional
        Physical constants; the IP02 defaults when omitted.
    rng : numpy.random.Generator, optional
        The only source of noise. When omitted (and ``noise`` is on) a fresh, unseeded
        generator is made; pass one for reproducible runs.
    friction : bool
        Viscous friction at the cart and at the pivot (off for conservation tests).
    noise : bool
        Actuation (force) noise. When off the generator is never drawn from.

    Attributes
    ----------
    state : ndarray of shape (4,)
        A copy of the true state (x, x_dot, theta, theta_dot) in m, m/s, rad, rad/s.
    at_track_end : bool
        Whether the cart is resting against one of the hard stops.
    """

    def __init__(
        self,
        params: CartPoleParams | None = None,
        *,
        rng: np.random.Generator | None = None,
        friction: bool = True,
        noise: bool = True,
    ) -> None:
        if params is not None and not isinstance(params, CartPoleParams):
            raise TypeError(f"params must be a CartPoleParams, got {type(params).__name__}")
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.params = params or CartPoleParams()
        self.friction = bool(friction)
        self.noise = bool(noise)
        self._rng = rng if rng is not None else np.random.default_rng()
        p = self.params
        self._M = p.total_cart_mass
        self._m = p.pole_mass
        self._ml = p.pole_mass * p.pole_com
        self._I = p.pole_inertia_pivot
        self._mass = self._M + self._m  # the mass matrix's (M + m), and (M + m) I
        self._mass_inertia = self._mass * self._I
        self._mgl = p.pole_mass * p.g * p.pole_com
        self._bc = p.cart_friction if self.friction else 0.0
        self._bp = p.pivot_friction if self.friction else 0.0
        self._s = [0.0, 0.0, 0.0, 0.0]
        self._pinned = 0  # +1 / -1 while resting against the right / left stop
        self._time = 0.0
        self._noise_index = -1
        self._force_noise = 0.0
        self._applied = 0.0

    # -- state ------------------------------------------------------------------------------

    @property
    def state(self) -> NDArray[np.float64]:
        """A copy of the true state (x, x_dot, theta, theta_dot)."""
        return np.array(self._s, dtype=np.float64)

    @property
    def at_track_end(self) -> bool:
        """Whether the cart is resting against one of the hard stops."""
        return self._pinned != 0

    @property
    def applied_force(self) -> float:
        """The force (N) acting on the cart during the last substep: command plus noise,
        saturated."""
        return self._applied

    @property
    def time(self) -> float:
        """Plant time (s) since the last reset."""
        return self._time

    def reset(self, state: ArrayLike) -> None:
        """Set the true state (x, x_dot, theta, theta_dot); the cart starts free of the stops.

        Raises
        ------
        ValueError
            If ``state`` is not four finite numbers or the cart is beyond the track ends.
        """
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (4,):
            raise ValueError(
                f"state must have shape (4,) (x, x_dot, theta, theta_dot), got {s.shape}"
            )
        if not np.all(np.isfinite(s)):
            raise ValueError(f"state must be finite, got {s.tolist()}")
        if abs(s[0]) > self.params.track_limit:
            raise ValueError(
                f"cart position {s[0]} m lies beyond the track ends +-{self.params.track_limit} m"
            )
        self._s = [float(v) for v in s]
        self._pinned = 0
        self._time = 0.0
        self._noise_index = -1
        self._force_noise = 0.0
        self._applied = 0.0

    # -- dynamics ---------------------------------------------------------------------------

    def _free_accel(self, xd: float, th: float, thd: float, force: float) -> tuple[float, float]:
        """(x'', theta'') of the free cart-pole."""
        s, c = math.sin(th), math.cos(th)
        mlc = self._ml * c
        rhs_x = force - self._bc * xd + self._ml * s * thd * thd
        rhs_t = self._mgl * s - self._bp * thd
        det = self._mass_inertia - mlc * mlc
        return (
            (self._I * rhs_x - mlc * rhs_t) / det,
            (self._mass * rhs_t - mlc * rhs_x) / det,
        )

    def _pinned_accel(self, th: float, thd: float) -> float:
        """theta'' with the cart held still against a stop."""
        return (self._mgl * math.sin(th) - self._bp * thd) / self._I

    def _rk4_free(self, h: float, force: float) -> None:
        accel = self._free_accel
        x, xd, th, thd = self._s
        half = h / 2
        a1, b1 = accel(xd, th, thd, force)
        xd2, thd2 = xd + half * a1, thd + half * b1
        a2, b2 = accel(xd2, th + half * thd, thd2, force)
        xd3, thd3 = xd + half * a2, thd + half * b2
        a3, b3 = accel(xd3, th + half * thd2, thd3, force)
        xd4, thd4 = xd + h * a3, thd + h * b3
        a4, b4 = accel(xd4, th + h * thd3, thd4, force)
        sixth = h / 6
        self._s = [
            x + sixth * (xd + 2 * xd2 + 2 * xd3 + xd4),
            xd + sixth * (a1 + 2 * a2 + 2 * a3 + a4),
            th + sixth * (thd + 2 * thd2 + 2 * thd3 + thd4),
            thd + sixth * (b1 + 2 * b2 + 2 * b3 + b4),
        ]

    def _rk4_pinned(self, h: float) -> None:
        x, _, th, thd = self._s
        b1 = self._pinned_accel(th, thd)
        thd2 = thd + h / 2 * b1
        b2 = self._pinned_accel(th + h / 2 * thd, thd2)
        thd3 = thd + h / 2 * b2
        b3 = self._pinned_accel(th + h / 2 * thd2, thd3)
        thd4 = thd + h * b3
        b4 = self._pinned_accel(th + h * thd3, thd4)
        self._s = [
            x,
            0.0,
            th + h / 6 * (thd + 2 * thd2 + 2 * thd3 + thd4),
            thd + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4),
        ]

    def _hit_stop(self, side: int) -> None:
        """Perfectly inelastic impact at the stop on ``side`` (+1 right, -1 left).

        The stop's impulse P acts on the cart only; from the mass matrix,
        (M + m) dx' + m l cos(theta) dtheta' = P and m l cos(theta) dx' + I dtheta' = 0,
        with dx' = -x'. The second row is the pole's angular momentum about the pivot.
        """
        _, xd, th, thd = self._s
        self._s = [
            side * self.params.track_limit,
            0.0,
            th,
            thd + self._ml * math.cos(th) * xd / self._I,
        ]
        self._pinned = side

    def step(self, force: float, dt: float) -> None:
        """Integrate ``dt`` seconds with the commanded ``force`` (N) held.

        The command is saturated at +-``params.max_force`` (after the actuation noise is
        added). ``dt`` is split into the fewest equal substeps no longer than
        ``params.substep``.

        Raises
        ------
        ValueError
            If ``force`` is not finite or ``dt`` is not a positive finite number.
        """
        force = float(force)
        dt = float(dt)
        if not math.isfinite(force):
            raise ValueError(f"force must be finite, got {force}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt}")
        p = self.params
        limit, max_force = p.track_limit, p.max_force
        noisy = self.noise and p.force_noise_std > 0
        n = max(1, math.ceil(dt / p.substep - 1e-9))
        h = dt / n
        t_start = self._time
        for k in range(n):
            command = force
            if noisy:  # the noise of the substep's start on its time grid
                index = math.floor((t_start + k * h) / p.noise_period + 1e-9)
                if index != self._noise_index:
                    self._noise_index = index
                    self._force_noise = float(self._rng.normal(0.0, p.force_noise_std))
                command = force + self._force_noise
            applied = min(max(command, -max_force), max_force)
            self._applied = applied
            if self._pinned:
                # Leave the stop when the free cart would accelerate away from it.
                xdd, _ = self._free_accel(0.0, self._s[2], self._s[3], applied)
                if xdd * self._pinned < 0:
                    self._pinned = 0
            if self._pinned:
                self._rk4_pinned(h)
            else:
                self._rk4_free(h, applied)
                if abs(self._s[0]) >= limit:
                    self._hit_stop(1 if self._s[0] > 0 else -1)
        self._time = t_start + dt

    # -- outputs ----------------------------------------------------------------------------

    def encoder_counts(self) -> tuple[int, int]:
        """(cart counts, pole counts): the true state rounded to whole encoder counts.

        The pole count is wrapped to [-counts_per_rev / 2, counts_per_rev / 2).
        """
        p = self.params
        cart = math.floor(self._s[0] / p.cart_m_per_count + 0.5)
        half = p.pole_counts_per_rev // 2
        pole = math.floor(self._s[2] / p.pole_rad_per_count + 0.5)
        pole = (pole + half) % p.pole_counts_per_rev - half
        return cart, pole

    def measure(self) -> tuple[float, float]:
        """(cart_position, pole_angle) in m and rad, quantised to the encoder resolutions.

        This is what the node reports on CAN: whole encoder counts times the resolution,
        the pole angle wrapped to [-pi, pi). The true state is :attr:`state`.
        """
        cart, pole = self.encoder_counts()
        return cart * self.params.cart_m_per_count, pole * self.params.pole_rad_per_count

    def energy(self) -> float:
        """Total mechanical energy (J): kinetic plus the pole's potential, zero at the pivot.

        E = (M + m) x'^2 / 2 + m l cos(theta) x' theta' + I theta'^2 / 2 + m g l cos(theta).
        """
        _, xd, th, thd = self._s
        kinetic = (
            0.5 * (self._M + self._m) * xd * xd
            + self._ml * math.cos(th) * xd * thd
            + 0.5 * self._I * thd * thd
        )
        return kinetic + self._mgl * math.cos(th)


class CartPoleNode(NodePlant):
    """The cart-pole behind its CAN node: the force command, the two encoders."""

    command_signals = ("force",)

    def build(self) -> CartPole:
        return CartPole(self.params, rng=self.rng, noise=self.noise)

    def sample(self) -> dict[str, float]:
        x, theta = self.plant.measure()
        return {"pole_angle": float(theta), "cart_position": float(x)}

    @property
    def fault_bits(self) -> int:
        from hil.protocol import FaultBits

        return int(FaultBits.TRACK_END) if self.plant.at_track_end else 0


SPEC = PlantSpec(
    name=CARTPOLE.name,
    description="the paper's cart-pole rig: a cart on a track carrying a pole",
    node_plant=CartPoleNode,
    params_class=CartPoleParams,
)
