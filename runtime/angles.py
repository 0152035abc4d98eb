"""Angles: the one wrap to [-pi, pi) that every model, controller and transform uses."""
from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Angle(s) in rad wrapped to [-pi, pi): a float for a number, an array for an array."""
    if isinstance(a, (int, float)):
        w = math.fmod(a + math.pi, TWO_PI)
        if w < 0.0:
            w += TWO_PI
        w -= math.pi
        # fmod can round up to exactly +pi for inputs just below an odd multiple of pi.
        return -math.pi if w >= math.pi else w
    arr = np.asarray(a, dtype=float)
    w = np.mod(arr + math.pi, TWO_PI) - math.pi
    w = np.where(w >= math.pi, -math.pi, w)
    return w if w.ndim else float(w)
