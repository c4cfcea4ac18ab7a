"""P3-AT: extended Kalman filter on the unicycle with lagged wheels, in odometry coordinates.

:class:`P3atModel` is what the filter knows of the robot (limits, wheel lag, frame quanta,
noise); :class:`P3atEstimator` is the filter, with the commanded (v, omega) as its input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.estimation.base import Estimator, check_params
from hil.protocol import counts_per_turn, signal_scale
from hil.protocol.units import TWO_PI, wrap_angle
from hil.tasks import P3AT


@dataclass(frozen=True)
class P3atModel:
    """What the P3-AT filter knows of the robot: limits, wheel lag, frame quanta, noise.

    The robot constants are the emulated P3-AT's (docs/plants.md; the field names are those of
    ``firmware_sim.plants.p3at.P3atParams``). The quanta are the ``P3atOdometry`` frame's
    (docs/protocol.md). The fields from ``quantum_margin`` on are the filter's tuning
    (docs/estimation.md).
    """

    effective_track: float = 0.588  # m, B: omega = (v_r - v_l) / B
    max_speed: float = 0.7  # m/s, command saturation
    max_rot_speed: float = math.radians(140.0)  # rad/s, command saturation
    wheel_max_speed: float = 1.2  # m/s, each wheel's set-point saturation
    wheel_time_constant: float = 0.1  # s, tau of each wheel's speed loop
    wheel_speed_noise_std: float = 0.01  # m/s, actuation noise per wheel, held per period
    y_quantum: float = signal_scale("P3atOdometry", "y")  # m, from the DBC
    theta_quantum: float = TWO_PI / counts_per_turn("P3atOdometry", "theta")  # rad, the DBC's
    quantum_margin: float = 2.0  # R = quantum_margin * q^2 / 12
    noise_margin: float = 1.0  # Q = noise_margin * G Sigma_u G^T
    start_y_std: float = 10.0  # m, P0 after a reset without a measurement
    start_speed_std: float = 0.7  # m/s, P0 of the forward speed after a reset
    start_rate_std: float = math.radians(140.0)  # rad/s, P0 of theta_dot after a reset

    def __post_init__(self) -> None:
        check_params(self, "P3atModel", ("wheel_speed_noise_std",))
        if self.quantum_margin < 1 or self.noise_margin < 1:
            raise ValueError(
                "P3atModel.quantum_margin and noise_margin must be >= 1, got "
                f"{self.quantum_margin} and {self.noise_margin}"
            )

    @classmethod
    def from_params(cls, params: Any) -> P3atModel:
        """A model from any object with (some of) the fields as attributes, e.g. a robot's
        ``P3atParams``; fields it lacks keep their defaults."""
        if isinstance(params, P3atModel):
            return params
        given = {f.name: getattr(params, f.name) for f in fields(cls) if hasattr(params, f.name)}
        return cls(**given)


# Simpson's rule on 4 intervals for the integral of y' = s sin(theta) over one period; its
# error, (h/4)^4 h max|f''''| / 180, is below 1e-10 m for any motion the robot can make.
_SIMPSON = (1.0, 4.0, 2.0, 4.0, 1.0)


class P3atEstimator(Estimator):
    """Extended Kalman filter for the P3-AT: (y, y_dot, theta, theta_dot) from the odometry.

    The filter runs on (y, s, theta, theta_dot), s being the robot's forward speed, with the
    robot's own kinematics and wheel lag and the commanded (v, omega) as input::

        y' = s sin(theta),   s' = (v_c - s) / tau,   theta' = theta_dot,
        theta_dot' = (omega_c - theta_dot) / tau,

    (v_c, omega_c) being the command after the robot's saturations. It returns
    y_dot = s sin(theta). Each cycle it predicts the mean through the exact solution of this
    model over the period (Simpson's rule for the y integral) and the covariance through its
    Jacobian; the measurement (y, theta) is linear. Theta is kept in [-pi, pi) and the
    measured theta is unwrapped relative to the prediction before the update.

    Everything is in the odometry's frame: the odometry drifts from the true pose by wheel
    slip, which no estimator that sees only the odometry can undo, and the task's goal y = 1
    is in the same frame. Q comes from the wheels' actuation noise, R from the frame's
    quantisation (docs/estimation.md).

    Parameters
    ----------
    period : float
        The control period (s).
    v : float
        The forward speed (m/s) assumed commanded while no command has been given (the
        task's constant speed); omega is then 0.
    params : P3atModel or an object with its fields, optional
        E.g. the robot's ``P3atParams``; the P3-AT's constants when omitted.
    max_predict_only : int
        The most consecutive cycles without a measurement before :class:`EstimatorStale`.
    """

    task_name = P3AT.name
    state_names = ("y", "y_dot", "theta", "theta_dot")
    filter_state_names = ("y", "speed", "theta", "theta_dot")
    policy_state_names = ("y", "theta")
    measurement_names = ("y", "theta")
    other_measurement_names = ("x",)
    command_names = ("v", "omega")

    def __init__(
        self,
        period: float = 0.05,
        *,
        v: float = 0.2,
        params: Any = None,
        max_predict_only: int = 3,
    ) -> None:
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"v must be finite, got {v}")
        self.v = v
        self.model = P3atModel() if params is None else P3atModel.from_params(params)
        super().__init__(period, max_predict_only=max_predict_only)
        md = self.model
        tau, h = md.wheel_time_constant, self.period
        self._decay = math.exp(-h / tau)
        # The Simpson nodes t_j over the period and what of the lag is known there:
        # E(t) = e^(-t/tau) and g(t) = tau (1 - E(t)), the response of theta to theta_dot.
        self._nodes = [h * j / 4.0 for j in range(5)]
        self._weights = [w * h / 12.0 for w in _SIMPSON]
        self._lag = [math.exp(-t / tau) for t in self._nodes]
        self._kf_b = np.eye(4)
        self._c = np.zeros((4, 1))
        self._jac = np.eye(4)
        self._g_u = np.zeros((4, 2))
        # Sigma_u: the two wheels' set-point errors n_l, n_r (iid, std sigma_w) are, in
        # command terms, v-noise (n_l + n_r)/2 and omega-noise (n_r - n_l)/B: independent, of
        # variances sigma_w^2 / 2 and 2 sigma_w^2 / B^2.
        sw, track = md.wheel_speed_noise_std, md.effective_track
        self._sigma_u = np.diag([sw * sw / 2.0, 2.0 * sw * sw / track**2]) * md.noise_margin
        self.kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        self.quanta = (md.y_quantum, md.theta_quantum)
        # R: the frame rounds y and theta to whole quanta, an error uniform on [-q/2, q/2]
        # of variance q^2/12; the margin covers its correlation from cycle to cycle.
        self.kf.R = np.diag([md.quantum_margin * q * q / 12.0 for q in self.quanta])
        self.reset()

    # -- the model ------------------------------------------------------------------------

    def _rest_command(self) -> tuple[float, ...]:
        return (0.0, 0.0)

    def _initial_command(self) -> tuple[float, ...]:
        # Until a command is given the task's constant forward speed is assumed commanded.
        return self._saturate((self.v, 0.0))

    def _saturate(self, command: tuple[float, ...]) -> tuple[float, ...]:
        """(forward speed, yaw rate) that the wheels are actually asked for: (v, omega)
        saturated at the robot's limits, turned into wheel set-points, each clipped at the
        wheels' limit, and back, as the robot does."""
        md = self.model
        v = min(max(command[0], -md.max_speed), md.max_speed)
        w = min(max(command[1], -md.max_rot_speed), md.max_rot_speed)
        half = 0.5 * w * md.effective_track
        lim = md.wheel_max_speed
        left = min(max(v - half, -lim), lim)
        right = min(max(v + half, -lim), lim)
        return 0.5 * (left + right), (right - left) / md.effective_track

    def _initialise(self, z: tuple[float, ...] | None) -> None:
        md = self.model
        if z is None:
            self._set_filter_start(
                [0.0, 0.0, 0.0, 0.0],
                [md.start_y_std, md.start_speed_std, math.pi, md.start_rate_std],
            )
        else:
            r = np.sqrt(np.diag(self.kf.R))
            self._set_filter_start(
                [z[0], 0.0, wrap_angle(z[1]), 0.0],
                [r[0], md.start_speed_std, r[1], md.start_rate_std],
            )

    def _predict(self, command: tuple[float, ...]) -> None:
        md = self.model
        tau, h, e = md.wheel_time_constant, self.period, self._decay
        vc, wc = command
        x = self.kf.x
        y0, s0, th0, w0 = float(x[0, 0]), float(x[1, 0]), float(x[2, 0]), float(x[3, 0])
        # The exact solution of the lags and the heading over [0, h]:
        #   s(t) = v_c + (s0 - v_c) E(t),   theta_dot(t) = omega_c + (w0 - omega_c) E(t),
        #   theta(t) = theta0 + omega_c t + (w0 - omega_c) g(t),  g(t) = tau (1 - E(t)),
        # and y(h) = y0 + int_0^h s(t) sin(theta(t)) dt by Simpson's rule. The Jacobian
        # rows of y come from differentiating under the integral:
        #   dy/ds0 = int E sin(theta), dy/dtheta0 = int s cos(theta),
        #   dy/dw0 = int s cos(theta) g, and for the inputs (the noise's entry point)
        #   dy/dv_c = int (1 - E) sin(theta), dy/domega_c = int s cos(theta) (t - g).
        dy = dy_ds = dy_dth = dy_dw = dy_dv = dy_dwc = 0.0
        for t, wt, lag in zip(self._nodes, self._weights, self._lag, strict=True):
            g = tau * (1.0 - lag)
            s = vc + (s0 - vc) * lag
            th = th0 + wc * t + (w0 - wc) * g
            sin_t, cos_t = math.sin(th), math.cos(th)
            dy += wt * s * sin_t
            dy_ds += wt * lag * sin_t
            dy_dth += wt * s * cos_t
            dy_dw += wt * s * cos_t * g
            dy_dv += wt * (1.0 - lag) * sin_t
            dy_dwc += wt * s * cos_t * (t - g)
        g_h = tau * (1.0 - e)
        f = (
            y0 + dy,
            vc + (s0 - vc) * e,
            th0 + wc * h + (w0 - wc) * g_h,
            wc + (w0 - wc) * e,
        )
        jac = self._jac  # rows and columns (y, s, theta, theta_dot); fixed entries are set here
        jac[0, 1], jac[0, 2], jac[0, 3] = dy_ds, dy_dth, dy_dw
        jac[1, 1] = e
        jac[2, 3] = g_h
        jac[3, 3] = e
        g_u = self._g_u  # d f / d (v_c, omega_c)
        g_u[0, 0], g_u[0, 1] = dy_dv, dy_dwc
        g_u[1, 0] = 1.0 - e
        g_u[2, 1] = h - g_h
        g_u[3, 1] = 1.0 - e
        # Q = G_u Sigma_u G_u^T: the wheels' set-point errors are held over the period and
        # enter exactly as the command does, so they pass through the same Jacobian.
        q = g_u @ self._sigma_u @ g_u.T
        # The EKF's prediction in filterpy's x = F x + B u form: with F the Jacobian, B = I
        # and u = f(x) - F x, the mean becomes f(x) (the nonlinear prediction, not its
        # linearisation), while P = F P F' + Q is the EKF's first-order covariance step.
        c = self._c
        for i in range(4):
            c[i, 0] = f[i] - float(jac[i] @ x[:, 0])
        self.kf.predict(u=c, B=self._kf_b, F=jac, Q=q)
        self._wrap_theta(self.kf.x_prior)

    def _wrap_theta(self, also: NDArray[np.float64]) -> None:
        """Keep theta in [-pi, pi) in the state and in the saved prior/posterior: the heading
        is periodic, and the model uses it only through sin and cos."""
        th = wrap_angle(float(self.kf.x[2, 0]))
        self.kf.x[2, 0] = th
        also[2, 0] = th

    def _update(self, z: tuple[float, ...]) -> None:
        self._update_angle(z, angle_row=2)
        self._wrap_theta(self.kf.x_post)

    def _output(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(y, y_dot, theta, theta_dot) from the filter's (y, s, theta, theta_dot):
        y_dot = s sin(theta)."""
        return np.array([x[0], x[1] * math.sin(x[2]), x[2], x[3]], dtype=np.float64)

    def policy_state(self) -> NDArray[np.float64]:
        """(y, theta), theta in [-pi, pi): the P3-AT task's state vector."""
        x = self.kf.x
        return np.array([x[0, 0], x[2, 0]], dtype=np.float64)

    @property
    def y_rate(self) -> float:
        """dy/dt, for the controller's PD law: s sin(theta)."""
        return float(self.state[1])
