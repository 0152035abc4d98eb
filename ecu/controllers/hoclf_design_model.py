"""The HOCLF-HOCBF-QP's design model in CasADi: the plant's single-track model (``plant.vehicle_model``),
the side-slip and steady-state estimates, the barrier and CLF terms with their relative degrees,
and one compiled function per tick (see ``ecu.controllers.hoclf_hocbf_qp`` for the equations).
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from plant import vehicle_model as vm
from plant.vehicle_params import VehicleParams
from runtime.native_build import cache_dir

_MAX_SIDESLIP = 0.5  # |v_y| / |v| bound of the side-slip estimate
_ESTIMATE_ITERATIONS = 6
_STEADY_STATE_ITERATIONS = 6


def _is_zero(expr: ca.SX) -> bool:
    return bool(ca.simplify(ca.densify(expr)).is_zero())


def relative_degree(y: ca.SX, z: ca.SX, f: ca.SX, g: ca.SX, max_order: int = 4) -> int:
    """Relative degree of the scalar ``y(z)`` for z' = f + g u: the first k with L_g L_f^(k-1) y != 0
    (symbolically, after simplification); ``max_order + 1`` if none up to ``max_order``."""
    lie = y
    for k in range(1, max_order + 1):
        if not _is_zero(ca.jacobian(lie, z) @ g):
            return k
        lie = ca.jtimes(lie, z, f)
    return max_order + 1


class SingleTrackDesignModel:
    """The reduced single-track model x' = F(x, u) and its control-affine form (module docstring).

    CasADi Functions (SX; ``vehicle``'s values are constants in them):

    * ``F(x[6], u[2]) -> xdot[6]``: the reduced plant right-hand side;
    * ``fg(x[6], delta_m) -> (f[6], g[6x2])``: the control-affine form about delta_m;
    * ``estimate(speed, r, delta_m) -> [v_x, v_y]``: quasi-steady side slip;
    * ``steady_yaw_rate(v_x, delta) -> [v_y, r]``: steady state at constant v_x and delta;
    * ``barrier(x, delta_m, q[2], v_o[2], D, s) -> (h, L_f h, L_f^2 h, L_g L_f h [1x2])``;
    * ``clf(x, delta_m, r_ref, sigma) -> (V, L_f V, L_g V [1x2])``.
    """

    def __init__(self, vehicle: VehicleParams | None = None) -> None:
        self.vehicle = vehicle if vehicle is not None else VehicleParams()
        # drag is cancelled by the actuation's force balance, see the module docstring
        self._p = np.asarray(self.vehicle.replace(drag_area_m2=0.0).as_vector(), dtype=float)
        x, u, dm = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("delta_m")
        F = self.rhs_expr(x, u)
        u0 = ca.vertcat(0.0, dm)
        g = ca.substitute(ca.jacobian(F, u), u, u0)
        f = ca.substitute(F, u, u0) - g @ u0
        self._x, self._dm, self._f, self._g = x, dm, f, g
        self.F = ca.Function("design_F", [x, u], [F], ["x", "u"], ["xdot"])
        self.fg = ca.Function("design_fg", [x, dm], [f, g], ["x", "delta_m"], ["f", "g"])
        self.estimate = self._build_estimate()
        self.steady_yaw_rate = self._build_steady_state()
        self.barrier = self._build_barrier()
        self.clf = self._build_clf()

    def rhs_expr(self, x: ca.SX, u: ca.SX) -> ca.SX:
        """F(x, u) from the plant's ``_dynamics``: free-rolling wheels, steering angle = u[1],
        longitudinal acceleration u[0] added to v_x' (the plant's wheel rows are dropped)."""
        q = vm._unpack(ca.DM(self._p))
        delta = u[1]
        vx, vy, r = x[3], x[4], x[5]
        vxw_front = vx * ca.cos(delta) + (vy + q["lf_m"] * r) * ca.sin(delta)
        omega_f = vxw_front / q["wheel_radius_m"]
        omega_r = vx / q["wheel_radius_m"]
        x9 = ca.vertcat(x[0], x[1], x[2], vx, vy, r, omega_f, omega_r, delta)
        xdot9 = vm._dynamics(x9, ca.vertcat(delta, 0.0, 0.0), ca.DM(self._p), ca.sign(omega_f),
                             ca.sign(omega_r))
        return ca.vertcat(xdot9[0:3], xdot9[3] + u[0], xdot9[4], xdot9[5])

    def _build_estimate(self) -> ca.Function:
        speed, r, dm = ca.SX.sym("speed"), ca.SX.sym("r"), ca.SX.sym("delta_m")
        vx_s, vy_s = ca.SX.sym("vx"), ca.SX.sym("vy")
        phi = self.rhs_expr(ca.vertcat(0.0, 0.0, 0.0, vx_s, vy_s, r), ca.vertcat(0.0, dm))[4]
        step = ca.Function("vy_newton", [vx_s, vy_s, r, dm], [phi, ca.jacobian(phi, vy_s)])
        # safeguarded Newton: v_y' falls with v_y (the tyres damp side slip), so the root stays
        # bracketed in [lo, hi] (side-slip angle up to 0.5 rad); a Newton step that leaves the
        # bracket (saturated tyres: v_y' is flat) is replaced by bisection
        lo = -(_MAX_SIDESLIP * ca.fabs(speed) + 1e-3)
        hi = -lo
        vy = ca.SX(0.0)
        for _ in range(_ESTIMATE_ITERATIONS):
            vx = ca.sign(speed) * ca.sqrt(ca.fmax(speed ** 2 - vy ** 2, 0.0))
            res, d_res = step(vx, vy, r, dm)
            lo = ca.if_else(res > 0.0, vy, lo)
            hi = ca.if_else(res > 0.0, hi, vy)
            newton = vy - res / ca.fmin(d_res, -1e-9)
            # inclusive: at the root (res = 0) the Newton point is the present iterate, a bound
            vy = ca.if_else(ca.logic_and(newton >= lo, newton <= hi), newton, 0.5 * (lo + hi))
        vx = ca.sign(speed) * ca.sqrt(ca.fmax(speed ** 2 - vy ** 2, 0.0))
        return ca.Function("design_estimate", [speed, r, dm], [ca.vertcat(vx, vy)],
                           ["speed", "r", "delta_m"], ["vx_vy"])

    def _build_steady_state(self) -> ca.Function:
        vx, delta = ca.SX.sym("vx"), ca.SX.sym("delta")
        w = ca.SX.sym("w", 2)  # [v_y, r]
        xdot = self.rhs_expr(ca.vertcat(0.0, 0.0, 0.0, vx, w[0], w[1]), ca.vertcat(0.0, delta))
        res = xdot[4:6]
        step = ca.Function("ss_newton", [vx, w, delta], [res, ca.jacobian(res, w)])
        veh = self.vehicle
        r_kin = vx * ca.tan(delta) / veh.wheelbase_m
        # start from the linear-tyre steady state (a guess only; Newton on the model does the rest)
        r_lin = vx * ca.tan(delta) / (veh.wheelbase_m + veh.understeer_gradient_rads2pm * vx ** 2)
        vy_lin = r_lin * (veh.lr_m - veh.mass_kg * vx ** 2 * veh.lf_m
                          / (veh.cornering_stiffness_rear_Npr * veh.wheelbase_m))
        sol = ca.vertcat(vy_lin, r_lin)
        for _ in range(_STEADY_STATE_ITERATIONS):
            r_k, j_k = step(vx, sol, delta)
            sol = sol - ca.solve(j_k, r_k)
        # no steady state (saturated tyres) or no convergence: the kinematic yaw rate
        r_k, _ = step(vx, sol, delta)
        ok = ca.logic_and(ca.norm_inf(r_k) < 1e-6, ca.fabs(sol[1]) < 10.0)
        sol = ca.if_else(ok, sol, ca.vertcat(0.0, r_kin))
        return ca.Function("design_steady_state", [vx, delta], [sol], ["vx", "delta"], ["vy_r"])

    def _build_barrier(self) -> ca.Function:
        x, dm = self._x, self._dm
        q, v_o = ca.SX.sym("q", 2), ca.SX.sym("v_o", 2)
        D, s = ca.SX.sym("D"), ca.SX.sym("s")
        z = ca.vertcat(x, q)
        f_z = ca.vertcat(self._f, v_o)
        g_z = ca.vertcat(self._g, ca.SX(2, 2))
        c = x[0:2] + s * ca.vertcat(ca.cos(x[2]), ca.sin(x[2]))
        d = c - q
        h = ca.dot(d, d) - D ** 2
        rd = relative_degree(h, z, f_z, g_z, max_order=2)
        if rd != 2:
            raise RuntimeError(f"the barrier has relative degree {rd}, the HOCBF here is built for 2")
        lf_h = ca.jtimes(h, z, f_z)
        lf2_h = ca.jtimes(lf_h, z, f_z)
        lg_lf_h = ca.jacobian(lf_h, z) @ g_z
        return ca.Function("hocbf_pair", [x, dm, q, v_o, D, s],
                           [h, lf_h, lf2_h, ca.densify(lg_lf_h)],
                           ["x", "delta_m", "q", "v_o", "D", "s"], ["h", "Lf_h", "Lf2_h", "Lg_Lf_h"],
                           {"cse": True})

    def _build_clf(self) -> ca.Function:
        x, dm = self._x, self._dm
        r_ref, sigma = ca.SX.sym("r_ref"), ca.SX.sym("sigma")
        V = ((x[5] - r_ref) / sigma) ** 2
        rd = relative_degree(V, x, self._f, self._g, max_order=2)
        if rd != 1:
            raise RuntimeError(f"the yaw-rate CLF has relative degree {rd}; the QP has its first-order row")
        return ca.Function("hoclf", [x, dm, r_ref, sigma],
                           [V, ca.jtimes(V, x, self._f), ca.densify(ca.jacobian(V, x) @ self._g)],
                           ["x", "delta_m", "r_ref", "sigma"], ["V", "Lf_V", "Lg_V"], {"cse": True})

    def tick_function(self, n_pairs: int) -> ca.Function:
        """Everything one control step needs, in one SX Function (shapes in brackets):

        inputs  ego [7] = [X, Y, psi, speed, r, delta_m, delta_nom], Q [2 x n] object circle
                centres, Vo [2 x n] their velocities, D [1 x n] radius sums, S [1 x n] ego offsets,
                sigma [1] CLF scale
        outputs est [4] = [v_x, v_y, r_ref, d a_y / d delta], h, Lf_h, Lf2_h [1 x n],
                Lg_Lf_h [2 x n], clf [4] = [V, L_f V, L_g V (2)]
        """
        ego = ca.SX.sym("ego", 7)
        Q, Vo = ca.SX.sym("Q", 2, n_pairs), ca.SX.sym("Vo", 2, n_pairs)
        D, S = ca.SX.sym("D", 1, n_pairs), ca.SX.sym("S", 1, n_pairs)
        sigma = ca.SX.sym("sigma")
        X, Y, psi, speed, r, dm, d_nom = (ego[i] for i in range(7))
        vx_vy = self.estimate(speed, r, dm)
        x = ca.vertcat(X, Y, psi, vx_vy[0], vx_vy[1], r)
        r_ref = self.steady_yaw_rate(vx_vy[0], d_nom)[1]
        _, g = self.fg(x, dm)
        cols = [self.barrier(x, dm, Q[:, j], Vo[:, j], D[j], S[j]) for j in range(n_pairs)]
        V, lf_V, lg_V = self.clf(x, dm, r_ref, sigma)
        outs = [ca.vertcat(vx_vy, r_ref, g[4, 1]),
                ca.horzcat(*[c[0] for c in cols]), ca.horzcat(*[c[1] for c in cols]),
                ca.horzcat(*[c[2] for c in cols]), ca.horzcat(*[c[3].T for c in cols]),
                ca.vertcat(V, lf_V, lg_V.T)]
        return ca.Function("hoclf_hocbf_tick", [ego, Q, Vo, D, S, sigma], [ca.densify(o) for o in outs],
                           ["ego", "Q", "Vo", "D", "S", "sigma"],
                           ["est", "h", "Lf_h", "Lf2_h", "Lg_Lf_h", "clf"], {"cse": True})


def compiled(fn: ca.Function, cc: str = "gcc", flags: tuple[str, ...] = ("-O1",)) -> ca.Function:
    """``fn`` as generated C compiled into a shared library, cached by the sha256 of the source."""
    with tempfile.TemporaryDirectory() as tmp:
        name = fn.name()
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(fn)
        cg.generate(tmp + os.sep)
        source = (Path(tmp) / f"{name}.c").read_bytes()
        key = hashlib.sha256(source + f"\n{cc} {' '.join(flags)} casadi {ca.__version__}".encode()).hexdigest()
        lib = cache_dir("casadi") / key[:32] / f"{name}.so"
        if not lib.is_file():
            lib.parent.mkdir(parents=True, exist_ok=True)
            partial = lib.parent / f".{name}.{os.getpid()}.so"
            subprocess.run([cc, "-shared", "-fPIC", *flags, str(Path(tmp) / f"{name}.c"), "-o", str(partial), "-lm"],
                           check=True, capture_output=True)
            os.replace(partial, lib)
    return ca.external(name, str(lib))


class BufferedFunction:
    """A CasADi Function evaluated in place on preallocated float64 arrays (its zero-copy buffer)."""

    def __init__(self, fn: ca.Function, shapes_in: Sequence[tuple[int, ...]]) -> None:
        self.fn = fn
        self._buf, self._eval = fn.buffer()
        # CasADi is column-major: a (rows x cols) input is a C-ordered (cols, rows) array
        self.args = [np.zeros(s) for s in shapes_in]
        for i, a in enumerate(self.args):
            if a.size != fn.nnz_in(i):
                raise ValueError(f"{fn.name()}: input {i} needs {fn.nnz_in(i)} values, got shape {a.shape}")
            self._buf.set_arg(i, memoryview(a.reshape(-1)))
        self.res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self) -> bool:
        self._eval()
        return self._buf.ret() == 0
