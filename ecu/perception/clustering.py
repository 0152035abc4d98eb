"""Clustering: the non-ground returns grouped into objects, by Euclidean distance on the ground plane.

1. Voxel downsampling (:func:`voxel_downsample`). The voxels are columns: ``voxel_m`` x
   ``voxel_m`` cells of the ground plane, each kept as the centroid of its returns (as PCL's
   ``VoxelGrid``; the returns of a column are one face at several heights, so the centroid
   averages their range noise) and the height span of its returns. Returns above the height
   limit (``max_height_m``: overhangs, canopies, a building's upper storeys) are not clustered,
   but the cells they stand over are marked ``tall``: a cluster with a tall cell is a building's
   face, even where the channels below the limit see only 3 m of it. Clustering and box
   fitting are 2D, so the returns stacked in a column (16 channels on a near wall or car) are
   one point to them; a full 3D voxel grid would leave them all and multiply the neighbour
   pairs below.
2. Euclidean cluster extraction (:func:`euclidean_clusters`), as PCL's
   ``EuclideanClusterExtraction`` (Rusu 2009, "Semantic 3D Object Maps for Everyday Manipulation
   in Human Living Environments", PhD thesis, TU Munich, section 6.2): two cells are neighbours
   when they are at most ``distance_m`` apart, and a cluster is a connected component of that
   graph. The pairs come from a k-d tree (``scipy.spatial.cKDTree.query_pairs``), the components
   from ``scipy.sparse.csgraph.connected_components``. Clusters of fewer than ``min_points``
   returns (counted before downsampling) are noise, label -1.

Known limits: a fixed radius, while the LiDAR's azimuth spacing grows with range (0.4 deg is
0.35 m at 50 m): far objects fall apart into pieces, and objects closer than ``distance_m`` to
each other (a pedestrian beside a parked car, a group) merge into one cluster. Nothing is
learned from the shape; a hedge and a wall segment are clusters like any car.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["Cells", "voxel_downsample", "euclidean_clusters", "cluster_points"]

TALL_CELL_M = 0.1   # the tall marking's cell without downsampling


@dataclass(frozen=True)
class Cells:
    """The occupied ground-plane cells of a set of returns (M cells of N returns)."""

    xy_m: np.ndarray           # (M, 2) centroid of each cell's returns
    z_min_m: np.ndarray        # (M,) lowest z of the cell's returns
    z_max_m: np.ndarray        # (M,) highest z
    n_points: np.ndarray       # (M,) returns in the cell
    cell_of_point: np.ndarray  # (N,) the cell each return fell into
    tall: np.ndarray           # (M,) bool: returns above the height limit share the cell's column


def voxel_downsample(xy_m: np.ndarray, z_m: np.ndarray, voxel_m: float,
                     tall_xy_m: np.ndarray | None = None) -> Cells:
    """The returns at ``xy_m`` (N, 2) of heights ``z_m`` (N,) as one per ``voxel_m`` ground-plane
    cell (0: one cell per return). ``tall_xy_m``: returns left out for their height; a cell
    they fall into (a ``voxel_m`` cell, or one of ``TALL_CELL_M`` without downsampling) is ``tall``."""
    n = len(xy_m)
    if n == 0:
        return Cells(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64),
                     np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool))
    cell_m = voxel_m if voxel_m > 0.0 else TALL_CELL_M
    ij = np.floor(xy_m * (1.0 / cell_m)).astype(np.int64)
    lo = ij.min(axis=0)
    span = int(ij[:, 1].max() - lo[1]) + 1
    key = (ij[:, 0] - lo[0]) * span + (ij[:, 1] - lo[1])
    tall_key = np.zeros(0, dtype=np.int64)
    if tall_xy_m is not None and len(tall_xy_m):
        ij_tall = np.floor(tall_xy_m * (1.0 / cell_m)).astype(np.int64) - lo
        inside = (ij_tall[:, 1] >= 0) & (ij_tall[:, 1] < span)   # else the key would alias another cell
        tall_key = ij_tall[inside, 0] * span + ij_tall[inside, 1]
    if voxel_m <= 0.0:
        return Cells(np.array(xy_m, dtype=float), np.array(z_m, dtype=float), np.array(z_m, dtype=float),
                     np.ones(n, dtype=np.int64), np.arange(n), np.isin(key, tall_key))
    order = np.argsort(key)
    sorted_key = key[order]
    new_cell = sorted_key[1:] != sorted_key[:-1]
    starts = np.flatnonzero(np.r_[True, new_cell])
    count = np.diff(np.r_[starts, n])
    z_sorted = z_m[order]
    cell_of_point = np.empty(n, dtype=np.int64)
    cell_of_point[order] = np.cumsum(np.r_[False, new_cell])
    cell_key = sorted_key[starts]                                  # ascending
    at = np.minimum(np.searchsorted(cell_key, tall_key), len(cell_key) - 1)
    tall = np.zeros(len(cell_key), dtype=bool)
    tall[at[cell_key[at] == tall_key]] = True
    return Cells(np.add.reduceat(xy_m[order], starts, axis=0) / count[:, None],
                 np.minimum.reduceat(z_sorted, starts), np.maximum.reduceat(z_sorted, starts),
                 count, cell_of_point, tall)


def euclidean_clusters(xy_m: np.ndarray, distance_m: float, min_points: int,
                       weights: np.ndarray | None = None) -> np.ndarray:
    """Cluster label (0..K-1, -1 for noise) of each of the (M, 2) ``xy_m``: connected components
    of the graph "at most ``distance_m`` apart"; a cluster needs ``min_points`` in total of
    ``weights`` (returns per cell; 1 each by default)."""
    m = len(xy_m)
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(xy_m, balanced_tree=False, compact_nodes=False).query_pairs(
        distance_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    _, comp = connected_components(graph, directed=False)
    size = np.bincount(comp, weights=weights)
    good = size >= min_points
    new_id = np.cumsum(good) - 1
    return np.where(good[comp], new_id[comp], -1)


def cluster_points(points_m: np.ndarray, voxel_m: float, distance_m: float, min_points: int) -> np.ndarray:
    """Cluster label of each of the (N, 3) ``points_m`` (-1: noise): steps 1 and 2 composed."""
    cells = voxel_downsample(points_m[:, :2], points_m[:, 2], voxel_m)
    labels = euclidean_clusters(cells.xy_m, distance_m, min_points, cells.n_points)
    return labels[cells.cell_of_point]
