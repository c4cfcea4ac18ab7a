"""State estimators of the real-time loop: Kalman filters from the encoder frames.

Each control cycle (0.05 s) the loop receives one measurement frame, or none when it was lost or
corrupt, and needs the policy's state vector. An :class:`Estimator` turns the stream of
quantised encoder readings and the commands the controller sent into that vector:

* :class:`CartPoleEstimator` - a linear :class:`filterpy.kalman.KalmanFilter` on the cart-pole
  linearised about upright, with the commanded force as its control input; it estimates
  (x, x_dot, theta, theta_dot) from the quantised ``cart_position`` and ``pole_angle``.
* :class:`P3atEstimator` - an extended Kalman filter (the same filterpy class, relinearised
  each cycle) on the robot's unicycle kinematics with the wheels' first-order lag and the
  commanded (v, omega) as input; it estimates (y, y_dot, theta, theta_dot) from the odometry
  ``y`` and ``theta``, unwrapping theta at +-pi.

The same objects serve the 20 Hz loop and the offline rebuilding of states from recorded CAN
logs: they are deterministic (no randomness at all) and cheap (tens of microseconds a step;
docs/estimation.md has the measurement). ``docs/estimation.md`` derives every noise model and
number used here.

The cycle and the command's timing
----------------------------------
At Sync k the node samples its encoders; the controller estimates, decides u_k and sends it;
the node applies u_k from then until the next command, so the plant moves under u_k over
[t_k, t_k+1]. Hence at cycle k+1::

    state = estimator.step(measurement_k+1, command=u_k)   # u_k: the command sent last cycle

``step`` predicts over one period with ``command`` in force, then updates with the
measurement. ``command=None`` means the previous command is still in force (the node holds
it); before any command it is zero force for the cart-pole and the task's (v, 0) for the P3-AT.
A command with ``enable`` = 0 is a resting actuator, as on the node.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray
from scipy.linalg import expm

from hil.protocol import counts_per_turn, signal_scale
from hil.protocol.units import wrap_angle
from hil.tasks import CARTPOLE, P3AT, PENDULUM

__all__ = [
    "CartPoleEstimator",
    "CartPoleModel",
    "Estimator",
    "EstimatorStale",
    "P3atEstimator",
    "P3atModel",
    "PendulumEstimator",
    "make_estimator",
    "wrap_angle",
]

TWO_PI = 2.0 * math.pi


class EstimatorStale(RuntimeError):
    """More consecutive cycles without a measurement than ``max_predict_only``.

    The estimate is then a pure open-loop prediction; the caller goes to its safe state
    (FAULT) and calls :meth:`Estimator.reset` before using the estimator again.
    """


def _check_params(obj: Any, name: str, may_be_zero: tuple[str, ...]) -> None:
    """Every field of the dataclass ``obj`` a finite number (or a tuple of them), > 0, or
    >= 0 for the fields in ``may_be_zero``."""
    for f in fields(obj):
        value = getattr(obj, f.name)
        items = value if isinstance(value, tuple) else (value,)
        bound = ">= 0" if f.name in may_be_zero else "> 0"
        for v in items:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name}.{f.name} must be finite numbers, got {value!r}")
            if v < 0 or (v == 0 and f.name not in may_be_zero):
                raise ValueError(f"{name}.{f.name} must be {bound}, got {value!r}")


# ---------------------------------------------------------------------------------------------
# The base class: validation, missing frames and the staleness bound, shared by both filters.
# ---------------------------------------------------------------------------------------------


class Estimator:
    """The interface of the loop's state estimators; a template method around a Kalman filter.

    :meth:`step` does the shared work (validates its input, counts missing frames, raises
    :class:`EstimatorStale`) and calls the subclass's ``_predict`` / ``_update``.

    Attributes
    ----------
    state_names : tuple of str
        The names of the full state vector that :meth:`step` returns, in order.
    policy_state_names : tuple of str
        The names of the task's state vector, :meth:`policy_state`.
    measurement_names : tuple of str
        The measurement signals read (DBC signal names).
    command_names : tuple of str
        The command signals read (DBC signal names).
    period : float
        The control period (s) one :meth:`step` predicts over.
    max_predict_only : int
        The most consecutive predict-only cycles allowed; one more raises
        :class:`EstimatorStale`.
    predict_only_count : int
        Consecutive predict-only cycles so far (0 after an update or a reset).
    kf : filterpy.kalman.KalmanFilter
        The filter itself, in the filter's own coordinates (``filter_state_names``).
    """

    state_names: tuple[str, ...]
    filter_state_names: tuple[str, ...]
    policy_state_names: tuple[str, ...]
    measurement_names: tuple[str, ...]
    other_measurement_names: tuple[str, ...] = ()
    command_names: tuple[str, ...]
    task_name: str

    def __init__(self, period: float, *, max_predict_only: int = 3) -> None:
        period = float(period)
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive finite number of seconds, got {period}")
        if isinstance(max_predict_only, bool) or not isinstance(max_predict_only, int):
            raise TypeError(
                f"max_predict_only must be an int, got {type(max_predict_only).__name__}"
            )
        if max_predict_only < 0:
            raise ValueError(f"max_predict_only must be >= 0, got {max_predict_only}")
        self.period = period
        self.max_predict_only = max_predict_only
        self.predict_only_count = 0
        dim_z = len(self.measurement_names)
        self.kf = KalmanFilter(dim_x=len(self.filter_state_names), dim_z=dim_z)
        self._command = self._rest_command()
        self._z = np.zeros((dim_z, 1))  # measurement buffer, reused every cycle

    # -- the public interface -------------------------------------------------------------

    def reset(self, measurement: Mapping[str, float] | None = None) -> None:
        """Start afresh: from a first ``measurement`` (velocities 0), or at zero when None.

        Also forgets the last command (back to :meth:`_initial_command`: zero force for the
        cart-pole, the task's (v, 0) for the P3-AT) and zeroes :attr:`predict_only_count`.

        Raises
        ------
        ValueError
            If the measurement lacks a signal or holds NaN or inf (the estimator is unchanged).
        """
        z = None if measurement is None else self._read_measurement(measurement)
        self._initialise(z)
        self._command = self._initial_command()
        self.predict_only_count = 0

    def step(
        self,
        measurement: Mapping[str, float] | None,
        command: Mapping[str, float] | None = None,
    ) -> NDArray[np.float64]:
        """One cycle: predict over one period with ``command`` in force, then update.

        Parameters
        ----------
        measurement : mapping of str to float, or None
            This cycle's frame, by DBC signal name; None for a missing or corrupt frame
            (predict only).
        command : mapping of str to float, or None
            The command in force over the period just ended, i.e. the one sent last cycle.
            None: the previous command still holds.

        Returns
        -------
        ndarray of shape (4,)
            The full estimated state, :attr:`state_names`.

        Raises
        ------
        ValueError
            If the measurement or the command lacks a signal or holds NaN or inf.
        EstimatorStale
            If this would be predict-only cycle number ``max_predict_only + 1`` in a row.

        After either error the estimator is exactly as it was before the call.
        """
        # Everything is validated before the filter is touched, so a bad frame or a stale
        # estimator leaves the state as it was and no NaN can enter the filter.
        z = None if measurement is None else self._read_measurement(measurement)
        u = self._command if command is None else self._read_command(command)
        if z is None and self.predict_only_count >= self.max_predict_only:
            raise EstimatorStale(
                f"{self.task_name}: {self.predict_only_count + 1} consecutive cycles without a "
                f"measurement, more than max_predict_only={self.max_predict_only}"
            )
        self._command = u
        self._predict(u)
        if z is None:
            # filterpy's own convention for a missing measurement: update(None) copies the
            # prior into x_post / P_post.
            self.kf.update(None)
            self.predict_only_count += 1
        else:
            self._update(z)
            self.predict_only_count = 0
        return self.state

    @property
    def state(self) -> NDArray[np.float64]:
        """The current full estimate, :attr:`state_names` (a copy)."""
        return self._output(self.kf.x[:, 0])

    def policy_state(self) -> NDArray[np.float64]:
        """The task's state vector from the current estimate, :attr:`policy_state_names`."""
        raise NotImplementedError

    @property
    def x_prior(self) -> NDArray[np.float64]:
        """The last prediction, in filter coordinates (a 1-D copy of ``kf.x_prior``)."""
        return np.array(self.kf.x_prior[:, 0])

    @property
    def x_post(self) -> NDArray[np.float64]:
        """The estimate after the last step, in filter coordinates (a 1-D copy of
        ``kf.x_post``; after a predict-only step it equals the prior)."""
        return np.array(self.kf.x_post[:, 0])

    @property
    def P(self) -> NDArray[np.float64]:
        """The current covariance, in filter coordinates (a copy of ``kf.P``)."""
        return np.array(self.kf.P)

    # -- validation -----------------------------------------------------------------------

    def _read(self, what: str, values: Mapping[str, float], names: tuple[str, ...]) -> list[float]:
        if not isinstance(values, Mapping):
            raise TypeError(
                f"{self.task_name} {what} must be a mapping of signal name to value, "
                f"got {type(values).__name__}"
            )
        missing = [n for n in names if n not in values]
        if missing:
            raise ValueError(
                f"{self.task_name} {what} lacks {', '.join(missing)}; expected signals "
                f"{', '.join(names)}, got {', '.join(map(str, values)) or 'none'}"
            )
        out = []
        for n in names:
            try:
                v = float(values[n])
            except (TypeError, ValueError):
                raise ValueError(
                    f"{self.task_name} {what} signal {n} must be a number, got {values[n]!r}"
                ) from None
            if not math.isfinite(v):
                raise ValueError(f"{self.task_name} {what} signal {n} must be finite, got {v}")
            out.append(v)
        return out

    def _read_measurement(self, measurement: Mapping[str, float]) -> tuple[float, ...]:
        z = tuple(self._read("measurement", measurement, self.measurement_names))
        # Signals the filter does not use are still checked: a NaN anywhere in the frame
        # means the frame is corrupt.
        extra = tuple(n for n in self.other_measurement_names if n in measurement)
        self._read("measurement", measurement, extra)
        return z

    def _read_command(self, command: Mapping[str, float]) -> tuple[float, ...]:
        values = self._read("command", command, self.command_names)
        if "enable" in command:
            enable = self._read("command", command, ("enable",))[0]
            if not enable:
                return self._rest_command()
        return self._saturate(tuple(values))

    # -- what a subclass provides ---------------------------------------------------------

    def _rest_command(self) -> tuple[float, ...]:
        """The command of a resting actuator (``enable`` = 0)."""
        raise NotImplementedError

    def _initial_command(self) -> tuple[float, ...]:
        """The command assumed in force until one is given."""
        return self._rest_command()

    def _saturate(self, command: tuple[float, ...]) -> tuple[float, ...]:
        return command

    def _initialise(self, z: tuple[float, ...] | None) -> None:
        raise NotImplementedError

    def _predict(self, command: tuple[float, ...]) -> None:
        raise NotImplementedError

    def _update(self, z: tuple[float, ...]) -> None:
        raise NotImplementedError

    def _output(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array(x, dtype=np.float64)

    def _set_filter_start(self, x0: list[float], p0_std: list[float]) -> None:
        kf = self.kf
        kf.x = np.array(x0, dtype=np.float64).reshape(-1, 1)
        kf.P = np.diag(np.square(p0_std))
        kf.x_prior = kf.x.copy()
        kf.P_prior = kf.P.copy()
        kf.x_post = kf.x.copy()
        kf.P_post = kf.P.copy()

    def _update_angle(self, z: tuple[float, ...], angle_row: int) -> None:
        """The Kalman update with the angle measurement z[1] unwrapped relative to the
        prediction, so that an encoder's wrap at +-pi is not an innovation of 2 pi."""
        kf = self.kf
        predicted = float(kf.x[angle_row, 0])
        self._z[0, 0] = z[0]
        # z_theta := theta_prior + wrap(z_theta - theta_prior): the same reading, as the
        # multiple of 2 pi nearest the prediction, so the residual y = z - H x stays small.
        self._z[1, 0] = predicted + wrap_angle(z[1] - predicted)
        kf.update(self._z)


# ---------------------------------------------------------------------------------------------
# Cart-pole: linear Kalman filter on the model linearised about upright.
# ---------------------------------------------------------------------------------------------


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
        _check_params(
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


def zoh_discretise(
    A: NDArray[np.float64], B: NDArray[np.float64], dt: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(F, G) of x_k+1 = F x_k + G u_k for x' = A x + B u with u held over dt.

    exp([[A, B], [0, 0]] dt) = [[F, G], [0, I]]: the exact zero-order-hold discretisation
    (Van Loan), F = e^(A dt) and G = int_0^dt e^(A s) ds B, in one matrix exponential.
    """
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = A
    block[:n, n:] = B
    e = expm(block * dt)
    return e[:n, :n], e[:n, n:]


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


# ---------------------------------------------------------------------------------------------
# P3-AT: extended Kalman filter on the unicycle with lagged wheels, in odometry coordinates.
# ---------------------------------------------------------------------------------------------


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
        _check_params(self, "P3atModel", ("wheel_speed_noise_std",))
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


# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Pendulum: extended Kalman filter on the LSPI pendulum's own equations.
# ---------------------------------------------------------------------------------------------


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


def make_estimator(task: Any, period: float = 0.05) -> Estimator:
    """The estimator of ``task`` (a ``hil.tasks`` task or its name) with its defaults:
    ``Task.make_estimator``."""
    from hil.tasks import get_task

    return (
        get_task(task).make_estimator(period)
        if isinstance(task, str)
        else task.make_estimator(period)
    )


E2E_SIGNALS = frozenset({"sync_counter", "alive_counter", "crc", "enable"})


def signals_of(values: Mapping[str, float]) -> dict[str, float]:
    """The physical signals of a decoded frame: its E2E fields and ``enable`` left out."""
    return {n: float(v) for n, v in values.items() if n not in E2E_SIGNALS}


class CycleFilter:
    """What the controller does with its estimator each cycle, in one place, so that the
    online loop and the replay of a CAN log (``hil.logs``) compute the same states from the
    same frames, bit for bit.

    The first valid measurement (after construction or :meth:`restart`) starts the filter
    (``estimator.reset``, velocities 0); every later cycle is ``estimator.step(measured,
    command)`` with ``measured`` None for a missing frame (predict-only) and ``command`` the
    command in force over the period just ended, as decoded from its frame.
    """

    def __init__(self, estimator: Any) -> None:
        self.estimator = estimator
        self.valid_frames = 0

    def restart(self) -> None:
        """Forget the state: the next valid measurement starts the filter again."""
        self.valid_frames = 0

    def cycle(
        self, measured: Mapping[str, float] | None, command: Mapping[str, float]
    ) -> NDArray[np.float64] | None:
        """This cycle's full estimate, or None while no measurement has come yet. Raises
        what ``estimator.reset`` / ``estimator.step`` raise (ValueError, EstimatorStale)."""
        if self.valid_frames == 0:
            if measured is None:
                return None
            self.estimator.reset(measured)
            self.valid_frames = 1
            return np.asarray(self.estimator.state)
        est = self.estimator.step(measured, command)
        if measured is not None:
            self.valid_frames += 1
        return np.asarray(est)
