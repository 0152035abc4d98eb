"""The problems of the safety-QP benchmark (``benchmarks/qp_solve.py``): the recorded closed-loop
sequence of control steps, the filter's QP of a step (:class:`QpData`), its exact solution
(independent of any solver) and the two cvxpy formulations of the same QP ("rebuild" and the DPP
"param" problem). The set-up and the timing are described in the docstring of ``qp_solve.py``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from ecu.actuation import yaw_rate_from_steer
from ecu.controllers import make_controller
from ecu.controllers.hocbf_filter import HocbfParams, HocbfSafetyFilter
from ecu.interfaces import EgoState, MotionCommand, Route, TrackedObject

DT_S = 0.01  # ECU low-level period
EPISODE_STEPS = 250
WHEELBASE_M = 4.0
LR_M = 2.0  # CG to rear axle of the plant
SOLVED = (1, 2)  # OSQP status_val: solved, solved inaccurate
ROW_NORM_EPS = 1e-9  # as the filter: rows of smaller norm are left out
UNUSED_ROW_B = -1e20  # lower bound of a padding row 0 z >= b in the DPP problem (never active)
NEAR_PARALLEL_DEG = 10.0  # two active rows within this of (anti)parallel: a near-degenerate vertex


@dataclass(frozen=True)
class Step:
    """One control step of the recorded sequence: what the filter was given."""

    ego: EgoState
    nominal: MotionCommand
    objects: tuple[TrackedObject, ...]


@dataclass(frozen=True)
class QpData:
    """The filter's QP of one step in z = S u: minimise 1/2 z' diag(Px) z + q'z subject to
    G z >= b (G (k, 2) unit-norm rows, b (k,)) and z_lo <= z <= z_hi (2,); ``scale`` = diag(S)
    (2,), ``u_lo``/``u_hi`` (2,) the bounds of u = [a, w]."""

    Px: np.ndarray
    q: np.ndarray
    G: np.ndarray
    b: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    scale: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray


# ----------------------------------------------------------------------------- the sequence

def episode_objects(rng: np.random.Generator, n: int, v_ego_mps: float) -> list[TrackedObject]:
    """N VRUs at t = 0 around a straight road along +x (ego at the origin): object 0 a bicyclist
    crossing at 25-40 m that meets the ego within +-0.5 s, then alternately pedestrians crossing
    20-45 m ahead and pedestrians walking along the kerbs (3.5-6 m off the centre line)."""
    objs = []
    x_c = rng.uniform(25.0, 40.0)
    side = rng.choice((-1.0, 1.0))
    v_b = rng.uniform(4.0, 6.0)
    y0 = side * v_b * (x_c / v_ego_mps + rng.uniform(-0.5, 0.5))
    objs.append(TrackedObject(0, "bicyclist", 0.0, x_c, y0, math.atan2(-side, 0.0), 0.0, -side * v_b, 1.8, 0.6))
    for i in range(1, n):
        if i % 2:
            vy = rng.choice((-1.0, 1.0)) * rng.uniform(1.0, 1.6)
            objs.append(TrackedObject(i, "pedestrian", 0.0, rng.uniform(20.0, 45.0), rng.uniform(-6.0, 6.0),
                                      math.atan2(vy, 0.0), 0.0, vy, 0.5, 0.5))
        else:
            vx = rng.uniform(-1.5, 1.5)
            objs.append(TrackedObject(i, "pedestrian", 0.0, rng.uniform(10.0, 60.0),
                                      rng.choice((-1.0, 1.0)) * rng.uniform(3.5, 6.0), 0.0 if vx >= 0 else math.pi,
                                      vx, 0.0, 0.5, 0.5))
    return objs


def record_sequence(n_obstacles: int, steps: int, params: HocbfParams, seed: int = 0,
                    max_episodes: int = 500) -> tuple[list[Step], dict]:
    """Closed-loop episodes (see the module docstring) until ``steps`` QP-solved steps are
    collected; returns them and counts of what was left out (pass-through and fallback steps)."""
    rng = np.random.default_rng(seed)
    route = Route(np.array([[-50.0, 0.0], [2000.0, 0.0]]), 12.0)
    lat = make_controller("lateral", "pure_pursuit", None)
    lon = make_controller("longitudinal", "speed_pi", None)
    filt = HocbfSafetyFilter(params)
    seq: list[Step] = []
    counts = {"episodes": 0, "steps_simulated": 0, "pass_through_steps": 0, "fallback_steps": 0}
    while len(seq) < steps:
        if counts["episodes"] >= max_episodes:
            raise RuntimeError(f"{n_obstacles} obstacles: only {len(seq)} QP steps in {max_episodes} episodes")
        counts["episodes"] += 1
        v0 = rng.uniform(10.0, 15.0)
        objs0 = episode_objects(rng, n_obstacles, v0)
        for c in (lat, lon, filt):
            c.reset()
        x, y, psi, v, delta = 0.0, rng.uniform(-0.3, 0.3), rng.uniform(-0.02, 0.02), v0, 0.0
        for k in range(EPISODE_STEPS):
            t = k * DT_S
            ego = EgoState(t, x, y, psi, v, v * math.tan(delta) / WHEELBASE_M, 0.0, delta)
            objs = tuple(o.predicted(t) for o in objs0)
            steer, _ = lat.update(ego, route)
            accel, _ = lon.update(ego, v0, DT_S)
            nominal = MotionCommand(accel, steer)
            cmd, dbg = filt.update(ego, nominal, objs)
            counts["steps_simulated"] += 1
            status = int(dbg["qp_status"])
            if status == 0:
                counts["pass_through_steps"] += 1
            elif status in SOLVED and not dbg["fallback"]:
                seq.append(Step(ego, nominal, objs))
                if len(seq) == steps:
                    break
            else:
                counts["fallback_steps"] += 1
            # kinematic single-track plant at the CG, steering and acceleration applied at once
            delta = cmd.steer_rad
            beta = math.atan(LR_M / WHEELBASE_M * math.tan(delta))
            x += v * math.cos(psi + beta) * DT_S
            y += v * math.sin(psi + beta) * DT_S
            psi += v * math.cos(beta) * math.tan(delta) / WHEELBASE_M * DT_S
            v = max(0.0, v + cmd.accel_mps2 * DT_S)
    return seq, counts


def qp_data(filt: HocbfSafetyFilter, step: Step) -> QpData:
    """The QP the filter solves at ``step``, from its public model methods (rows scaled to unit
    norm in z and zero rows left out, as ``HocbfSafetyFilter._assemble`` writes them)."""
    p = filt.params
    v = step.ego.speed_mps
    rows = filt.barrier_rows(step.ego, filt.select_objects(step.ego, step.objects))
    u_lo, u_hi = filt.input_bounds(v)
    w_nom = yaw_rate_from_steer(step.nominal.steer_rad, v, p.wheelbase_m)
    Px, q, scale = filt.cost(v, np.array([step.nominal.accel_mps2, w_nom]))
    Gz = rows.G / scale
    norm = np.hypot(Gz[:, 0], Gz[:, 1])
    use = norm > ROW_NORM_EPS
    return QpData(Px, q, Gz[use] / norm[use, None], rows.b[use] / norm[use], u_lo * scale, u_hi * scale,
                  scale, u_lo, u_hi)


def _all_rows(d: QpData) -> tuple[np.ndarray, np.ndarray]:
    """Barrier rows and bounds as one system G z >= b: (k + 4, 2), (k + 4,)."""
    eye = np.eye(2)
    return np.vstack([d.G, eye, -eye]), np.concatenate([d.b, d.z_lo, -d.z_hi])


def exact_qp_solution(d: QpData, tol: float = 1e-9) -> np.ndarray | None:
    """Exact solution (2,) of the QP ``d`` (None if infeasible), independent of any solver.

    P = diag(Px) has equal entries (2 W_a I), so the QP is the Euclidean projection of
    z_0 = -q / Px onto the polygon {G z >= b, z_lo <= z <= z_hi}. The projection is z_0 itself,
    the foot point of z_0 on one edge line, or a vertex (two lines meeting); every candidate is
    enumerated (O(k^2)) and the nearest feasible one (rows held to ``tol`` relative) is returned."""
    if abs(d.Px[0] - d.Px[1]) > 1e-12 * abs(d.Px[0]):
        raise ValueError("exact_qp_solution needs an isotropic cost (Px[0] == Px[1])")
    z0 = -d.q / d.Px
    G, b = _all_rows(d)
    feet = z0 - ((G @ z0 - b) / np.einsum("ij,ij->i", G, G))[:, None] * G
    i, j = np.triu_indices(len(b), 1)
    det = G[i, 0] * G[j, 1] - G[i, 1] * G[j, 0]
    ok = np.abs(det) > 1e-12
    i, j, det = i[ok], j[ok], det[ok]
    vertices = np.column_stack(((b[i] * G[j, 1] - G[i, 1] * b[j]) / det, (G[i, 0] * b[j] - b[i] * G[j, 0]) / det))
    cand = np.vstack([z0[None], feet, vertices])
    feasible = np.all(cand @ G.T >= b - tol * (1.0 + np.abs(b)), axis=1)
    if not feasible.any():
        return None
    cand = cand[feasible]
    return cand[np.argmin(np.einsum("ij,ij->i", cand - z0, cand - z0))]


def near_parallel_vertex(d: QpData, z: np.ndarray, tol: float = 1e-6) -> bool:
    """True if at least two rows are active at ``z`` and two of them are within
    ``NEAR_PARALLEL_DEG`` of parallel or antiparallel (a near-degenerate vertex)."""
    G, b = _all_rows(d)
    active = np.flatnonzero(G @ z - b <= tol * (1.0 + np.abs(b)))
    if len(active) < 2:
        return False
    g = G[active] / np.linalg.norm(G[active], axis=1, keepdims=True)
    cos = np.abs(g @ g.T)[np.triu_indices(len(active), 1)]
    return bool(np.any(cos >= math.cos(math.radians(NEAR_PARALLEL_DEG))))


# ----------------------------------------------------------------------------- the cvxpy formulations

class CvxpyRebuild:
    """The common way: a new ``cp.Problem`` with a new ``cp.Variable`` every control step."""

    def __init__(self, solver: str, solver_opts: dict) -> None:
        self.solver, self.opts = solver, solver_opts

    def solve(self, d: QpData) -> tuple[np.ndarray, str]:
        z = cp.Variable(2)
        cost = 0.5 * cp.quad_form(z, np.diag(d.Px)) + d.q @ z
        prob = cp.Problem(cp.Minimize(cost), [d.G @ z >= d.b, z >= d.z_lo, z <= d.z_hi])
        prob.solve(solver=self.solver, **self.opts)
        return (np.full(2, np.nan) if z.value is None else np.asarray(z.value, dtype=float)), prob.status


class CvxpyParam:
    """cvxpy's best case: one DPP problem with parameters, built once, re-solved every step.

    P = diag(Px) is the same at every step (2 W_a I, ``HocbfSafetyFilter.cost``), so it is a
    constant; q (2,), the rows G (k_max, 2), b (k_max,) and the bounds are parameters. Rows beyond
    the k rows in use are zero with b = -1e20 (never active), as the filter pads its A."""

    def __init__(self, Px: np.ndarray, k_max: int, solver: str, solver_opts: dict) -> None:
        self.k_max = k_max
        self.z = cp.Variable(2)
        self.q = cp.Parameter(2)
        self.G = cp.Parameter((k_max, 2))
        self.b = cp.Parameter(k_max)
        self.lo = cp.Parameter(2)
        self.hi = cp.Parameter(2)
        cost = 0.5 * cp.sum(cp.multiply(Px, cp.square(self.z))) + self.q @ self.z
        self.prob = cp.Problem(cp.Minimize(cost), [self.G @ self.z >= self.b, self.z >= self.lo,
                                                   self.z <= self.hi])
        if not self.prob.is_dpp():
            raise RuntimeError("cvxpy problem is not DPP")
        self.solver, self.opts = solver, solver_opts
        self._G = np.zeros((k_max, 2))
        self._b = np.full(k_max, UNUSED_ROW_B)

    def solve(self, d: QpData) -> tuple[np.ndarray, str]:
        k = len(d.b)
        if k > self.k_max:
            raise ValueError(f"{k} rows > k_max {self.k_max}")
        self._G[:k], self._G[k:] = d.G, 0.0
        self._b[:k], self._b[k:] = d.b, UNUSED_ROW_B
        self.q.value, self.G.value, self.b.value = d.q, self._G, self._b
        self.lo.value, self.hi.value = d.z_lo, d.z_hi
        self.prob.solve(solver=self.solver, warm_start=True, **self.opts)
        z = self.z.value
        return (np.full(2, np.nan) if z is None else np.asarray(z, dtype=float)), self.prob.status



__all__ = ["DT_S", "EPISODE_STEPS", "WHEELBASE_M", "LR_M", "SOLVED", "ROW_NORM_EPS", "UNUSED_ROW_B",
           "NEAR_PARALLEL_DEG", "Step", "QpData", "episode_objects", "record_sequence", "qp_data",
           "exact_qp_solution", "near_parallel_vertex", "CvxpyRebuild", "CvxpyParam"]
