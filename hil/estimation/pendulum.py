"""Pendulum: extended Kalman filter on the LSPI pendulum's own equations
(:class:`PendulumEstimator`)."""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_discrete_white_noise
from numpy.typing import NDArray

from hil.estimation.base import Estimator
from hil.protocol import counts_per_turn
from hil.protocol.units import TWO_PI, wrap_angle
from hil.tasks import PENDULUM


class PendulumEstimator(Estimator):
    """(theta, theta_dot) of the LSPI pendulum from its angle encoder and the force command.

    An extended Kalman filter: the prediction integrates the pendulum's equation with the
    commanded force over one period (RK4, the plant's constants: Lagoudakis & Parr's), its
    Jacobians F = d x'/d x and G = d x'/d u come from central differences. The force noise,
    uniform in +-``force_noise`` N and held over a period, gives Q = (force_noise^2 / 3) G G^T
    plus a small margin; R is the encoder's quantum (from the DBC) as for the other tasks."""

    task_name = PENDULUM.name
    state_names = ("theta", "theta_dot")
    filter_state_names = state_names
    policy_state_names = state_names
    measurement_names = ("pole_angle",)
    command_names = ("force",)

    def __init__(
        self,
        period: float = 0.1,
        *,
        force_noise: float = 10.0,
        accel_margin: float = 0.2,
        quantum_margin: float = 2.0,
        max_predict_only: int = 3,
    ) -> None:
        super().__init__(period, max_predict_only=max_predict_only)
        # The plant's constants (Lagoudakis & Parr): g, pole and cart mass, half length.
        self.g, self.m, self.M, self.l = 9.8, 2.0, 8.0, 0.5
        self.force_noise = float(force_noise)
        self.accel_margin = float(accel_margin)
        q = TWO_PI / counts_per_turn(PENDULUM.measurement_message, "pole_angle")
        self.kf.H = np.array([[1.0, 0.0]])
        self.kf.R = np.array([[quantum_margin * q * q / 12.0]])
        self._q_model = Q_discrete_white_noise(2, dt=self.period, var=self.accel_margin**2)
        self.reset()

    def _accel(self, th: float, om: float, u: float) -> float:
        a = 1.0 / (self.m + self.M)
        num = self.g * math.sin(th) - a * self.m * self.l * om * om * math.sin(2 * th) / 2
        num -= a * math.cos(th) * u
        return num / (4 * self.l / 3 - a * self.m * self.l * math.cos(th) ** 2)

    def _flow(self, th: float, om: float, u: float) -> tuple[float, float]:
        n = max(1, math.ceil(self.period / 0.01 - 1e-9))
        h = self.period / n
        f = self._accel
        for _ in range(n):
            k1t, k1o = om, f(th, om, u)
            k2t, k2o = om + h / 2 * k1o, f(th + h / 2 * k1t, om + h / 2 * k1o, u)
            k3t, k3o = om + h / 2 * k2o, f(th + h / 2 * k2t, om + h / 2 * k2o, u)
            k4t, k4o = om + h * k3o, f(th + h * k3t, om + h * k3o, u)
            th += h / 6 * (k1t + 2 * k2t + 2 * k3t + k4t)
            om += h / 6 * (k1o + 2 * k2o + 2 * k3o + k4o)
        return th, om

    def _rest_command(self) -> tuple[float, ...]:
        return (0.0,)

    def _initialise(self, z: tuple[float, ...] | None) -> None:
        if z is None:
            self._set_filter_start([0.0, 0.0], [math.pi, 2.0])
        else:
            r = math.sqrt(float(self.kf.R[0, 0]))
            self._set_filter_start([z[0], 0.0], [r, 2.0])

    def _predict(self, command: tuple[float, ...]) -> None:
        kf = self.kf
        th, om, u = float(kf.x[0, 0]), float(kf.x[1, 0]), float(command[0])
        x1 = np.array(self._flow(th, om, u))
        eps = 1e-6
        F = np.empty((2, 2))
        for j, (dth, dom) in enumerate(((eps, 0.0), (0.0, eps))):
            plus = np.array(self._flow(th + dth, om + dom, u))
            minus = np.array(self._flow(th - dth, om - dom, u))
            F[:, j] = (plus - minus) / (2 * eps)
        du = 1e-3
        G = (np.array(self._flow(th, om, u + du)) - np.array(self._flow(th, om, u - du))) / (2 * du)
        Q = (self.force_noise**2 / 3.0) * np.outer(G, G) + self._q_model
        kf.x = x1.reshape(2, 1)
        kf.P = F @ kf.P @ F.T + Q
        kf.x_prior = kf.x.copy()
        kf.P_prior = kf.P.copy()

    def _update(self, z: tuple[float, ...]) -> None:
        kf = self.kf
        predicted = float(kf.x[0, 0])
        self._z[0, 0] = predicted + wrap_angle(z[0] - predicted)
        kf.update(self._z)

    def policy_state(self) -> NDArray[np.float64]:
        """(theta, theta_dot): the task sees the whole state."""
        return self.state
