"""Cart-pole: linear Kalman filter on the model linearised about upright.

:class:`CartPoleModel` is what the filter knows of the rig (constants, encoder quanta, noise);
:class:`CartPoleEstimator` is the filter, with the commanded force as its control input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from numpy.typing import NDArray

from hil.estimation.base import Estimator, check_params, zoh_discretise
from hil.protocol import counts_per_turn, signal_scale
from hil.protocol.units import TWO_PI
from hil.tasks import CARTPOLE

_CARTPOLE_CONSTANTS = (
    "cart_mass",
    "rotor_mass",
    "pole_mass",
    "pole_com",
    "pole_inertia",
    "g",
    "cart_friction",
    "pivot_friction",
    "max_force",
    "cart_m_per_count",
    "pole_counts_per_rev",
)


@dataclass(frozen=True)
class CartPoleModel:
    """What the cart-pole filter knows of the plant: constants, encoders, noise.

    The physical constants and encoder resolutions are the emulated rig's (Quanser IP02 with
    the long pendulum; docs/plants.md). The field names are those of
    ``firmware_sim.plants.cartpole.CartPoleParams``, so a plant's params can be passed as
    well (``hil`` does not import ``firmware_sim``). The last three fields are the filter's
    tuning, derived in docs/estimation.md.
    """

    cart_mass: float = 0.57  # kg
    rotor_mass: float = 3.71**2 * 3.90e-7 / 6.35e-3**2  # kg, rotor inertia seen at the cart
    pole_mass: float = 0.230  # kg
    pole_com: float = 0.3302  # m, pivot to centre of gravity
    pole_inertia: float = 7.88e-3  # kg m^2, about the centre of gravity
    g: float = 9.81  # m/s^2
    cart_friction: float = 4.3  # N/(m/s)
    pivot_friction: float = 0.0024  # N m/(rad/s)
    max_force: float = 10.0  # N, the amplifier's saturation
    # The encoders' quanta are the CartPoleEncoders frame's, read from the DBC (56-tooth
    # pinion on a 6.01 teeth/cm rack, 4096 counts a turn: 22.75 um; 4096 counts a turn).
    cart_m_per_count: float = signal_scale("CartPoleEncoders", "cart_position")  # m/count
    pole_counts_per_rev: int = counts_per_turn("CartPoleEncoders", "pole_angle")
    force_noise_std: float = 0.1  # N, actuation noise, held over each period
    model_accel_std: tuple[float, float] = (0.05, 0.3)  # m/s^2, rad/s^2: linearisation margin
    quantum_margin: float = 2.0  # R = quantum_margin * q^2 / 12
    start_velocity_std: tuple[float, float] = (0.5, 2.0)  # m/s, rad/s: P0 after a reset

    def __post_init__(self) -> None:
        check_params(
            self,
            "CartPoleModel",
            ("g", "cart_friction", "pivot_friction", "force_noise_std", "model_accel_std"),
        )
        if self.quantum_margin < 1:
            raise ValueError(
                f"CartPoleModel.quantum_margin must be >= 1, got {self.quantum_margin}"
            )

    @classmethod
    def from_params(cls, params: Any) -> CartPoleModel:
        """A model from any object with the constants as attributes (e.g. a plant's
        ``CartPoleParams``); tuning fields it lacks keep their defaults."""
        if isinstance(params, CartPoleModel):
            return params
        given = {f.name: getattr(params, f.name) for f in fields(cls) if hasattr(params, f.name)}
        physical = [n for n in _CARTPOLE_CONSTANTS if n not in given]
        if physical:
            raise TypeError(
                f"params must carry the cart-pole constants; {type(params).__name__} lacks "
                f"{', '.join(physical)}"
            )
        return cls(**given)

    @property
    def pole_rad_per_count(self) -> float:
        return TWO_PI / self.pole_counts_per_rev

    def continuous(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(A, B) of x' = A x + B F, the equations of motion linearised about upright.

        With a = M + m, c = m l, I = J + m l^2 and sin(theta) ~ theta, cos(theta) ~ 1,
        theta'^2 sin(theta) ~ 0 (all second order about upright at rest), the plant's

            a x''  + c theta'' = F - b_c x'
            c x''  + I theta'' = m g l theta - b_p theta'

        solve by Cramer's rule (D = a I - c^2 > 0) to

            x''     = (I (F - b_c x') - c (m g l theta - b_p theta')) / D
            theta'' = (a (m g l theta - b_p theta') - c (F - b_c x')) / D
        """
        big_m = self.cart_mass + self.rotor_mass
        a = big_m + self.pole_mass
        c = self.pole_mass * self.pole_com
        inertia = self.pole_inertia + self.pole_mass * self.pole_com**2
        mgl = self.pole_mass * self.g * self.pole_com
        d = a * inertia - c * c
        bc, bp = self.cart_friction, self.pivot_friction
        A = np.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [0.0, -inertia * bc / d, -c * mgl / d, c * bp / d],
                [0.0, 0.0, 0.0, 1.0],
                [0.0, c * bc / d, a * mgl / d, -a * bp / d],
            ]
        )
        B = np.array([[0.0], [inertia / d], [0.0], [-c / d]])
        return A, B


class CartPoleEstimator(Estimator):
    """Kalman filter for the cart-pole: (x, x_dot, theta, theta_dot) from the encoders.

    The model is the plant linearised about upright (:meth:`CartPoleModel.continuous`),
    discretised exactly for a force held over the period, with the commanded force
    (saturated at ``max_force``, as the amplifier does) as control input::

        x_k+1 = F x_k + G u_k + w_k,   z_k = H x_k + v_k,   H picks (x, theta)

    Q = force_noise_std^2 G G^T (the plant's actuation noise: a force error held over each
    period enters exactly like u) plus a white-acceleration margin for the linearisation
    error; R = quantum_margin * q^2 / 12 per encoder. docs/estimation.md derives the numbers.

    Parameters
    ----------
    period : float
        The control period (s).
    params : CartPoleModel or an object with its constant fields, optional
        E.g. the plant's ``CartPoleParams``; the IP02 rig's constants when omitted.
    max_predict_only : int
        The most consecutive cycles without a measurement before :class:`EstimatorStale`.
    """

    task_name = CARTPOLE.name
    state_names = ("x", "x_dot", "theta", "theta_dot")
    filter_state_names = state_names
    policy_state_names = state_names
    measurement_names = ("cart_position", "pole_angle")
    command_names = ("force",)

    def __init__(
        self, period: float = 0.05, *, params: Any = None, max_predict_only: int = 3
    ) -> None:
        self.model = CartPoleModel() if params is None else CartPoleModel.from_params(params)
        super().__init__(period, max_predict_only=max_predict_only)
        md = self.model
        A, B = md.continuous()
        F, G = zoh_discretise(A, B, self.period)
        kf = self.kf
        kf.F = F
        kf.B = G
        kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        # Q = sigma_F^2 G G^T: the actuation noise is a force error held over each period
        # (zero-order hold on the plant's clock), so it passes through the same G as u;
        # plus the linearisation margin, a piecewise-constant white acceleration on each
        # of x and theta (filterpy's discrete white-noise model, order (pos, vel)).
        q_force = md.force_noise_std**2 * (G @ G.T)
        q_model = np.zeros((4, 4))
        for i, std in enumerate(md.model_accel_std):
            q_model[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = Q_discrete_white_noise(
                2, dt=self.period, var=std**2
            )
        kf.Q = q_force + q_model
        # R: rounding to the nearest count leaves an error uniform on [-q/2, q/2], of
        # variance q^2/12; the margin covers its correlation from cycle to cycle.
        self.quanta = (md.cart_m_per_count, md.pole_rad_per_count)
        kf.R = np.diag([md.quantum_margin * q * q / 12.0 for q in self.quanta])
        self._u = np.zeros((1, 1))
        self.reset()

    def _rest_command(self) -> tuple[float, ...]:
        return (0.0,)

    def _saturate(self, command: tuple[float, ...]) -> tuple[float, ...]:
        limit = self.model.max_force
        return (min(max(command[0], -limit), limit),)

    def _initialise(self, z: tuple[float, ...] | None) -> None:
        sv = self.model.start_velocity_std
        if z is None:
            # Nothing known: zeros, with the position spread of the track (+-0.5 m) and of
            # a full turn of the pole.
            self._set_filter_start([0.0, 0.0, 0.0, 0.0], [0.5, sv[0], math.pi, sv[1]])
        else:
            r = np.sqrt(np.diag(self.kf.R))
            self._set_filter_start([z[0], 0.0, z[1], 0.0], [r[0], sv[0], r[1], sv[1]])

    def _predict(self, command: tuple[float, ...]) -> None:
        self._u[0, 0] = command[0]
        # x = F x + G u, P = F P F' + Q: filterpy's predict with the commanded force.
        self.kf.predict(u=self._u)

    def _update(self, z: tuple[float, ...]) -> None:
        self._update_angle(z, angle_row=2)

    def policy_state(self) -> NDArray[np.float64]:
        """(x, x_dot, theta, theta_dot): the cart-pole task sees the full state."""
        return self.state
