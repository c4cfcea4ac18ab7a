"""The contract's conventions that every side computes with: angles in radians, wrapped to
[-pi, pi) (``P3atOdometry.theta``, ``PendulumEncoder.pole_angle``; docs/protocol.md)."""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np

__all__ = ["TWO_PI", "wrap_angle"]

TWO_PI = 2.0 * math.pi

A = TypeVar("A", float, np.ndarray)


def wrap_angle(angle: A) -> A:
    """``angle`` (a number or an array) wrapped to [-pi, pi); a number already there is
    returned as it is."""
    if isinstance(angle, float | int) and -math.pi <= angle < math.pi:
        return angle
    return (angle + math.pi) % TWO_PI - math.pi
