"""The estimators' shared part: the :class:`Estimator` base class and its helpers.

:class:`Estimator` is a template method around a :class:`filterpy.kalman.KalmanFilter`: it
validates measurements and commands, counts missing frames and raises :class:`EstimatorStale`
past ``max_predict_only``, and calls a task filter's ``_predict`` / ``_update``. Next to it the
helpers the task filters share: :func:`zoh_discretise` (the exact zero-order-hold
discretisation) and :func:`check_params` (the validation of a model dataclass).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray
from scipy.linalg import expm

from hil.protocol.units import wrap_angle


class EstimatorStale(RuntimeError):
    """More consecutive cycles without a measurement than ``max_predict_only``.

    The estimate is then a pure open-loop prediction; the caller goes to its safe state
    (FAULT) and calls :meth:`Estimator.reset` before using the estimator again.
    """


def check_params(obj: Any, name: str, may_be_zero: tuple[str, ...]) -> None:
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


class Estimator(ABC):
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

    @abstractmethod
    def policy_state(self) -> NDArray[np.float64]:
        """The task's state vector from the current estimate, :attr:`policy_state_names`."""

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

    @abstractmethod
    def _rest_command(self) -> tuple[float, ...]:
        """The command of a resting actuator (``enable`` = 0)."""

    def _initial_command(self) -> tuple[float, ...]:
        """The command assumed in force until one is given."""
        return self._rest_command()

    def _saturate(self, command: tuple[float, ...]) -> tuple[float, ...]:
        return command

    @abstractmethod
    def _initialise(self, z: tuple[float, ...] | None) -> None:
        """Set the filter's start from the first measurement (None: no measurement)."""

    @abstractmethod
    def _predict(self, command: tuple[float, ...]) -> None:
        """The filter's prediction over one period under ``command``."""

    @abstractmethod
    def _update(self, z: tuple[float, ...]) -> None:
        """The filter's update with the measurement ``z``."""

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
