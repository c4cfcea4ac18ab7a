"""What the controller does with its estimator each cycle (:class:`CycleFilter`), shared by
the online loop (``hil.loop``) and the replay of CAN logs (``hil.logs``), and the physical
signals of a decoded frame (:func:`signals_of`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.protocol import E2E_SIGNALS

# What a decoded measurement or command frame carries besides its physical signals.
_NOT_PHYSICAL = E2E_SIGNALS | {"enable"}


def signals_of(values: Mapping[str, float]) -> dict[str, float]:
    """The physical signals of a decoded frame: its E2E fields and ``enable`` left out."""
    return {n: float(v) for n, v in values.items() if n not in _NOT_PHYSICAL}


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
