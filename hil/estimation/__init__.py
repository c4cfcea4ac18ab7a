"""State estimators of the real-time loop: Kalman filters from the encoder frames.

Each control cycle (0.05 s) the loop receives one measurement frame, or none when it was lost or
corrupt, and needs the policy's state vector. An :class:`Estimator` turns the stream of
quantised encoder readings and the commands the controller sent into that vector.

Layout, one module per responsibility; each imports only :mod:`~hil.estimation.base` of this
package (and ``hil.protocol``, ``hil.tasks``):

- :mod:`~hil.estimation.base`, what every filter shares: the :class:`Estimator` base class (a
  template method around a :class:`filterpy.kalman.KalmanFilter`: validation, missing frames,
  the staleness bound), :class:`EstimatorStale`, and the helpers :func:`zoh_discretise` and
  :func:`~hil.estimation.base.check_params`;
- :mod:`~hil.estimation.cartpole`, :class:`CartPoleModel` and :class:`CartPoleEstimator`: a
  linear Kalman filter on the cart-pole linearised about upright, with the commanded force as
  its control input; it estimates (x, x_dot, theta, theta_dot) from the quantised
  ``cart_position`` and ``pole_angle``;
- :mod:`~hil.estimation.p3at`, :class:`P3atModel` and :class:`P3atEstimator`: an extended
  Kalman filter (the same filterpy class, relinearised each cycle) on the robot's unicycle
  kinematics with the wheels' first-order lag and the commanded (v, omega) as input; it
  estimates (y, y_dot, theta, theta_dot) from the odometry ``y`` and ``theta``, unwrapping
  theta at +-pi;
- :mod:`~hil.estimation.pendulum`, :class:`PendulumEstimator`: an extended Kalman filter on
  the LSPI pendulum's equations, (theta, theta_dot) from the quantised ``pole_angle``;
- :mod:`~hil.estimation.cycle`, :class:`CycleFilter` (what the loop and the replay of a CAN
  log do with the estimator each cycle) and :func:`signals_of`.

A new task's filter is one module here, a subclass of :class:`Estimator`, referenced from its
``hil.tasks`` task (``Task.make_estimator`` builds it). No module here holds a task's name as a
string: a filter's ``task_name`` comes from its ``hil.tasks`` task. Everything public is
re-exported here, with :func:`make_estimator`; import it from ``hil.estimation``.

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

from typing import Any

from hil.estimation.base import Estimator, EstimatorStale, zoh_discretise
from hil.estimation.cartpole import CartPoleEstimator, CartPoleModel
from hil.estimation.cycle import CycleFilter, signals_of
from hil.estimation.p3at import P3atEstimator, P3atModel
from hil.estimation.pendulum import PendulumEstimator

__all__ = [
    "CartPoleEstimator",
    "CartPoleModel",
    "CycleFilter",
    "Estimator",
    "EstimatorStale",
    "P3atEstimator",
    "P3atModel",
    "PendulumEstimator",
    "make_estimator",
    "signals_of",
    "zoh_discretise",
]


def make_estimator(task: Any, period: float | None = None) -> Estimator:
    """The estimator of ``task`` (a ``hil.tasks`` task or its name) with its defaults:
    ``Task.make_estimator``, for ``period`` (s; None: the task's own period)."""
    from hil.tasks import get_task

    return (
        get_task(task).make_estimator(period)
        if isinstance(task, str)
        else task.make_estimator(period)
    )
