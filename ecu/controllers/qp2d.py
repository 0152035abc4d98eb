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

Two implementations of the same algorithm: :func:`project_onto_polygon` in numpy (the
reference, always available) and ``qp2d.c``, compiled once per source and compiler into the
cache (``$VVE_RIG_CACHE/qp2d`` or ``~/.cache/vve-rig/qp2d``) with the plant's build flags and
called through ctypes. Called from Python, numpy's per-call overhead (some 30 array operations,
about 1 us each) is what the numpy form costs; the C form is one foreign call.
:class:`FilterQp` is the HOCBF filter's whole exact step (row scaling, bounds, projection,
saturation, margins) in one C call, with buffers allocated once; :func:`compiled_available`
says whether the library could be built here (it needs the C compiler the FMU needs).
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from runtime.native_build import CFLAGS, NativeBuildError, build_once, cache_dir, compile_shared_library, compiler_version

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("qp2d.c")
_LIB = "libqp2d.so"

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


# --- the compiled form ----------------------------------------------------------------------------

class CompiledQpError(RuntimeError):
    """qp2d.c could not be compiled or loaded here."""


@functools.lru_cache(maxsize=None)
def _library() -> ctypes.CDLL:
    try:
        h = hashlib.sha256(b"vve-rig qp2d\n" + _SOURCE.read_bytes())
        h.update(f"{compiler_version()}\n{' '.join(CFLAGS)}\n".encode())

        def build(target: Path) -> None:
            with tempfile.TemporaryDirectory(dir=target.parent, prefix=".build-") as tmp:
                (Path(tmp) / _SOURCE.name).write_text(_SOURCE.read_text())
                lib = compile_shared_library(Path(tmp), [_SOURCE.name], _LIB, "the exact QP solver")
                os.replace(lib, target)

        path = build_once(cache_dir("qp2d") / h.hexdigest() / _LIB, build)
        lib = ctypes.CDLL(str(path))
    except (NativeBuildError, OSError) as exc:
        raise CompiledQpError(f"qp2d.c: {exc}") from exc
    vp, i, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    lib.qp2d_project.argtypes = [i, vp, vp, vp, d, vp]
    lib.qp2d_project.restype = i
    lib.qp2d_filter_solve.argtypes = [i, vp, vp, vp, d, d, d, vp, vp]
    lib.qp2d_filter_solve.restype = i
    return lib


def compiled_available() -> bool:
    """Whether qp2d.c is compiled (or can be, now) and loads."""
    try:
        _library()
    except CompiledQpError as exc:
        log.warning("qp2d: the compiled solver is not available (%s); using numpy", exc)
        return False
    return True


def project_onto_polygon_compiled(z0: np.ndarray, A: np.ndarray, c: np.ndarray,
                                  tol: float = FEASIBILITY_TOL) -> tuple[np.ndarray | None, int]:
    """:func:`project_onto_polygon` by qp2d.c (same arguments and results)."""
    A = np.ascontiguousarray(A, dtype=float)
    c = np.ascontiguousarray(c, dtype=float)
    z0 = np.ascontiguousarray(z0, dtype=float)
    if A.ndim != 2 or A.shape[1] != 2 or c.shape != (A.shape[0],) or z0.shape != (2,):
        raise ValueError(f"shapes: A {A.shape} (m, 2), c {c.shape} (m,), z0 {z0.shape} (2,)")
    out = np.zeros(2)
    res = _library().qp2d_project(A.shape[0], A.ctypes.data, c.ctypes.data, z0.ctypes.data, float(tol),
                                  out.ctypes.data)
    return (None, -res - 1) if res < 0 else (out, res)


class FilterQp:
    """The HOCBF filter's exact step in one call of qp2d.c (``qp2d_filter_solve``).

    Buffers (rows, parameters, work, result) are allocated once and grown when more rows come;
    their addresses are taken once, so a call costs two small copies and the foreign call.
    """

    def __init__(self, max_rows: int = 64) -> None:
        self._lib = _library()
        self._p = np.zeros(8)
        self._out = np.zeros(5)
        self._p_ptr, self._out_ptr = self._p.ctypes.data, self._out.ctypes.data
        self._grow(max(1, int(max_rows)))

    def _grow(self, rows: int) -> None:
        self.max_rows = rows
        self._G = np.zeros((rows, 2))
        self._b = np.zeros(rows)
        self._work = np.zeros(3 * (rows + 4))
        self._G_ptr, self._b_ptr, self._work_ptr = self._G.ctypes.data, self._b.ctypes.data, self._work.ctypes.data

    def solve(self, G: np.ndarray, b: np.ndarray, scale: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              u_nom: np.ndarray, norm_eps: float, feas_tol: float,
              tol: float = FEASIBILITY_TOL) -> tuple[int, np.ndarray]:
        """Rows ``G u >= b`` (k, 2) in u, the cost's ``scale`` S, bounds ``lo``/``hi`` and the
        nominal ``u_nom`` (2,): returns (candidates checked, or < 0 when the polygon is empty;
        out = [a, w, n_active, min_slack, rows used]) with u = [a, w] saturated to the bounds. The
        returned array is the solver's buffer (read it before the next call)."""
        k = len(b)
        if k > self.max_rows:
            self._grow(max(k, 2 * self.max_rows))
        self._G[:k] = G
        self._b[:k] = b
        p = self._p
        p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7] = scale[0], scale[1], lo[0], lo[1], hi[0], hi[1], \
            u_nom[0], u_nom[1]
        res = self._lib.qp2d_filter_solve(k, self._G_ptr, self._b_ptr, self._p_ptr, tol, norm_eps, feas_tol,
                                          self._work_ptr, self._out_ptr)
        return res, self._out
