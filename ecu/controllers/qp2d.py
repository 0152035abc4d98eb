r"""Exact solver of the safety filter's two-variable QP (pure numpy; no iterations, no tolerances).

In the scaled variable z the HOCBF filter's cost is isotropic (``hocbf_filter`` module docstring),
so its QP is the Euclidean projection of the nominal z0 onto a convex polygon:

    minimise |z - z0|^2   subject to   a_i . z >= c_i,   i = 1..m   (unit rows a_i)

KKT: at the optimum z* = z0 + sum_i lambda_i a_i with lambda >= 0 on the active rows. If z0 is
feasible, z* = z0. Otherwise one row is active, and then z* is the foot of the perpendicular
from z0 onto that row's line (and the row is violated at z0), or at least two are, and then z*
is the intersection of two rows' lines of which at least one is violated at z0 (if both held at
z0, lambda_i + c lambda_j <= 0 and lambda_j + c lambda_i <= 0 with c = a_i . a_j > -1 would give
lambda = 0). So z* is among these candidates, and being feasible and nearest to z0 among all
feasible points, it is the nearest feasible candidate: candidates are tried in order of distance.

Cost: O(v m) candidates for v rows violated at z0 (a few for a handful of objects) and one
vectorised feasibility check per batch of candidates. Returns None when no candidate is feasible
(the polygon is empty: the QP is infeasible).
"""
from __future__ import annotations

import numpy as np

FEASIBILITY_TOL = 1e-9   # a candidate may miss a row by this much (rounding), in the rows' units
_DET_EPS = 1e-12          # (anti)parallel rows have no vertex
_BATCH = 16


def project_onto_polygon(z0: np.ndarray, A: np.ndarray, c: np.ndarray,
                         tol: float = FEASIBILITY_TOL) -> tuple[np.ndarray | None, int]:
    """The nearest point to ``z0`` (2,) with ``A z >= c`` (A (m, 2) unit rows, c (m,)), and the
    number of candidates checked (0 when z0 itself is feasible); (None, n) if infeasible.

    The feet are checked first (one product for all of them): the nearest feasible foot, at
    distance d1, is the answer unless a feasible vertex lies nearer, so only the vertices nearer
    than d1 are checked, nearest first."""
    r = c - A @ z0                      # > 0: violated at z0
    viol = np.flatnonzero(r > tol)
    if len(viol) == 0:
        return z0, 0
    feet = z0 + r[viol, None] * A[viol]             # feet of the perpendiculars onto the violated rows
    feet_ok = np.all(feet @ A.T >= c - tol, axis=1)
    d1 = float(np.min(r[viol][feet_ok])) if feet_ok.any() else np.inf
    best = feet[np.flatnonzero(feet_ok)[np.argmin(r[viol][feet_ok])]] if feet_ok.any() else None
    checked = len(viol)
    if len(viol) == 1 and best is not None:
        return best.copy(), checked     # one violated row and its foot feasible: no vertex is nearer
    # vertex candidates: each violated row with every other row, nearer than the best foot
    ai = A[viol][:, None, :]                        # (v, 1, 2)
    aj = A[None, :, :]                              # (1, m, 2)
    det = ai[..., 0] * aj[..., 1] - ai[..., 1] * aj[..., 0]       # (v, m)
    ci = c[viol][:, None]
    cj = c[None, :]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        vx = (ci * aj[..., 1] - cj * ai[..., 1]) / det
        vy = (ai[..., 0] * cj - aj[..., 0] * ci) / det
        dist = np.hypot(vx - z0[0], vy - z0[1])
    near = (np.abs(det) > _DET_EPS) & np.isfinite(dist) & (dist < d1)
    if near.any():
        dv = dist[near]
        verts = np.stack((vx[near], vy[near]), axis=1)
        order = np.argsort(dv, kind="stable")
        for start in range(0, len(order), _BATCH):
            idx = order[start:start + _BATCH]
            pts = verts[idx]
            feasible = np.all(pts @ A.T >= c - tol, axis=1)
            checked += len(idx)
            if feasible.any():
                return pts[int(np.argmax(feasible))].copy(), checked
    return (None if best is None else best.copy()), checked
