"""Ellipse geometry written independently of ``ecu.controllers.ellipse_barrier``, for the unicycle
CLF-CBF-QP tests (both controllers' barriers are checked against it)."""
from __future__ import annotations

import math

import numpy as np


def boundary(cx, cy, yaw, a, b, n):
    """n points on the boundary of the ellipse centred (cx, cy), semi-axes a, b, turned by yaw."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.column_stack((cx + c * x - s * y, cy + s * x + c * y))


def implicit(pts, cx, cy, yaw, a, b):
    """(x/a)^2 + (y/b)^2 of points in the ellipse's own frame (<= 1 inside)."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    u, v = c * dx + s * dy, -s * dx + c * dy
    return (u / a) ** 2 + (v / b) ** 2
