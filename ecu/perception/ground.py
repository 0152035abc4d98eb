"""Ground removal: which LiDAR returns are ground, by their height above a ground plane.

A plane is ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, ``(a, b, c)`` a unit normal
pointing up, in the frame of the points. The signed height of a point ``p`` above it is
``n . p + d``; a return is ground when that height is below ``ground_height_m``, and it is left
out as well above ``max_height_m`` (tree tops, signs, a building's upper storeys: nothing a road
user is made of) or outside the region of interest (horizontal range from the sensor).

The world is flat (ground at map z = 0) and the sensor is mounted level, so the plane is the one
the sensor pose implies: in the sensor frame ``z = -mount height`` (:func:`plane_from_mount`).
The functions take the plane, so a fitted one (RANSAC, or the patchwork / ray-ground families of
methods; Lim et al. 2021, "Patchwork", IEEE RA-L 6(4)) can replace it without changing them.

Known limits: one plane for the whole scan, so a slope, a kerb or a pitching sensor (braking,
bumps) turns near or far ground into "objects" or cuts the feet off pedestrians; the threshold
also removes anything lower than ``ground_height_m`` (a child's feet, a fallen bicycle's frame).
"""
from __future__ import annotations

import numpy as np

__all__ = ["plane_from_mount", "height_above_plane", "non_ground_mask"]


def plane_from_mount(mount_height_m: float) -> np.ndarray:
    """The flat ground in the frame of a level sensor ``mount_height_m`` above it: ``z = -h``."""
    return np.array([0.0, 0.0, 1.0, float(mount_height_m)])


def height_above_plane(points_m: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Signed height [m] of each of the (N, 3) ``points_m`` above ``plane`` (module docstring)."""
    plane = np.asarray(plane, dtype=float)
    return points_m.astype(np.float64, copy=False) @ plane[:3] + plane[3]


def non_ground_mask(points_m: np.ndarray, plane: np.ndarray, ground_height_m: float,
                    max_height_m: float = np.inf, max_range_m: float = np.inf,
                    min_range_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(keep, height_m)``: which of the (N, 3) sensor-frame ``points_m`` are not ground, lie
    below ``max_height_m`` and within ``[min_range_m, max_range_m]`` of the sensor horizontally,
    and every point's height above ``plane``."""
    height = height_above_plane(points_m, plane)
    x, y = points_m[:, 0].astype(np.float64), points_m[:, 1].astype(np.float64)
    r2 = x * x + y * y
    keep = (height >= ground_height_m) & (height <= max_height_m)
    keep &= (r2 <= max_range_m ** 2) & (r2 >= min_range_m ** 2)
    return keep, height
