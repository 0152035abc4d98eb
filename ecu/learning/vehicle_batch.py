r"""The plant's vehicle model for the training environments: N vehicles stepped in one C call.

The plant FMU (``plant/fmu_build.py``) runs the C code that CasADi generates from
``plant/vehicle_model.py``: ``vehicle_step`` (one 10 ms communication step of 50 RK4 sub-steps
with frozen wheel-friction modes, eq. 5.1-5.6) and ``vehicle_outputs``. This module compiles the
*same* generated functions, with the FMU's compiler flags (``-O2 -ffp-contract=off
-fno-math-errno``), into a small shared library with one batch entry point

    vb_step(n, k, x (n, 9), u (n, 3), p (P,), y (n, 12))     k steps of 10 ms for each of n vehicles

and calls it through ctypes on numpy buffers. So a vehicle here follows the FMU's arithmetic
step for step (tests/ecu/learning/test_vehicle_batch.py checks agreement with
``plant.fmu_vehicle.VehicleFmu`` to 1e-9 on several manoeuvres), while the state can be set and
read freely (hand-made situations), many vehicles share one call, and there is no FMI overhead:
about 27 us per vehicle and 10 ms step (the 50 RK4 sub-steps themselves), against about 70 us
for ``VehicleFmu.step`` through fmpy.

State x, inputs u and outputs y are in the order of ``plant.vehicle_model.STATE_NAMES``,
``INPUT_NAMES`` and ``OUTPUT_NAMES`` (SI units; u = [steer_cmd_rad, drive_torque_cmd_Nm,
brake_torque_cmd_Nm], clamped inside the model).

The library is cached like the FMU: ``<root>/vehicle_batch/<key>/libvehicle_batch.so`` with
<root> = ``$VVE_RIG_CACHE`` or ``~/.cache/vve-rig``, <key> the sha256 over the model sources, this
file, the CasADi version, the compiler version and the flags; an fcntl lock keeps parallel
processes from building twice. Where no C compiler works, ``backend="casadi"`` (and "auto" after a
warning) evaluates ``vehicle_model.step`` in CasADi's virtual machine instead: the same equations,
about 25 times slower.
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

from plant import vehicle_model as vm
# the FMU's compiler and flags, so that this library computes bit for bit what the FMU computes
from runtime.native_build import CFLAGS, NativeBuildError, build_once, cache_dir, compile_shared_library, compiler_version
from plant.vehicle_params import VehicleParams

log = logging.getLogger(__name__)

NX, NU, NY = len(vm.STATE_NAMES), len(vm.INPUT_NAMES), len(vm.OUTPUT_NAMES)
NP = len(vm.PARAM_NAMES)
DT_S = vm.DT_S
Y = {name: i for i, name in enumerate(vm.OUTPUT_NAMES)}  # output name -> column
X = {name: i for i, name in enumerate(vm.STATE_NAMES)}   # state name -> column

_GEN = "vb_model_gen"
_LIB = "libvehicle_batch.so"
_WRAPPER_C = r"""
#include <math.h>
#include "vb_model_gen.h"

#define EXPORT __attribute__((visibility("default")))

/* k communication steps (vehicle_step, DT_S each) for each of n vehicles, then the outputs.
   x: n x NX (updated in place), u: n x NU, p: NP (shared), y: n x NY.
   Returns 0, or 1 + the index of the first vehicle whose state became non-finite. */
EXPORT int vb_step(int n, int k, double *x, const double *u, const double *p, double *y) {
    /* work space, 16 kB on the stack (ctypes releases the GIL: no static buffers) */
    double w[vehicle_step_SZ_W > vehicle_outputs_SZ_W ? vehicle_step_SZ_W : vehicle_outputs_SZ_W];
    const double *arg[vehicle_step_SZ_ARG > vehicle_outputs_SZ_ARG ? vehicle_step_SZ_ARG : vehicle_outputs_SZ_ARG];
    double *res[vehicle_step_SZ_RES > vehicle_outputs_SZ_RES ? vehicle_step_SZ_RES : vehicle_outputs_SZ_RES];
    double xn[NX_];
    int bad = 0;
    for (int i = 0; i < n; ++i) {
        double *xi = x + (long)i * NX_;
        for (int s = 0; s < k; ++s) {
            arg[0] = xi; arg[1] = u + (long)i * NU_; arg[2] = p; res[0] = xn;
            vehicle_step(arg, res, 0, w, 0);
            for (int j = 0; j < NX_; ++j) xi[j] = xn[j];
        }
        arg[0] = xi; arg[1] = u + (long)i * NU_; arg[2] = p; res[0] = y + (long)i * NY_;
        vehicle_outputs(arg, res, 0, w, 0);
        if (!bad) for (int j = 0; j < NX_; ++j) if (!isfinite(xi[j])) { bad = i + 1; break; }
    }
    return bad;
}

/* outputs only (after a state was set) */
EXPORT void vb_outputs(int n, const double *x, const double *p, double *y) {
    double w[vehicle_outputs_SZ_W + 1];
    const double *arg[vehicle_outputs_SZ_ARG];
    double *res[vehicle_outputs_SZ_RES];
    static const double u0[NU_] = {0};
    for (int i = 0; i < n; ++i) {
        arg[0] = x + (long)i * NX_; arg[1] = u0; arg[2] = p; res[0] = y + (long)i * NY_;
        vehicle_outputs(arg, res, 0, w, 0);
    }
}
"""


class VehicleModelError(RuntimeError):
    """The batch library could not be built, or a vehicle's state became non-finite."""


@functools.lru_cache(maxsize=None)
def build_key() -> str:
    import casadi

    plant_dir = Path(vm.__file__).resolve().parent
    h = hashlib.sha256(b"vve-rig vehicle batch library\n")
    for path in (plant_dir / "vehicle_model.py", plant_dir / "vehicle_params.py", Path(__file__).resolve()):
        h.update(path.name.encode() + b"\n" + path.read_bytes())
    h.update(f"casadi {casadi.__version__}\n{compiler_version()}\n{' '.join(CFLAGS)}\n".encode())
    return h.hexdigest()


def _build(target: Path) -> None:
    import casadi as ca

    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".build-") as tmp:
        work = Path(tmp)
        cg = ca.CodeGenerator(f"{_GEN}.c", {"with_header": True})
        cg.add(vm.step)
        cg.add(vm.outputs)
        cg.generate(str(work) + os.sep)
        (work / "vb_wrapper.c").write_text(_WRAPPER_C)
        defines = [f"-DNX_={NX}", f"-DNU_={NU}", f"-DNY_={NY}"]
        try:
            lib = compile_shared_library(work, ["vb_wrapper.c", f"{_GEN}.c"], _LIB, "the vehicle batch library",
                                         defines)
        except NativeBuildError as exc:
            raise VehicleModelError(str(exc)) from exc
        os.replace(lib, target)


@functools.lru_cache(maxsize=None)
def ensure_library() -> Path:
    """Path of the compiled batch library, building it on first use of this key."""
    try:
        key = build_key()
    except NativeBuildError as exc:
        raise VehicleModelError(str(exc)) from exc
    return build_once(cache_dir("vehicle_batch") / key / _LIB, _build)


@functools.lru_cache(maxsize=None)
def _load() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(ensure_library()))
    dp = ctypes.POINTER(ctypes.c_double)
    lib.vb_step.argtypes = [ctypes.c_int, ctypes.c_int, dp, dp, dp, dp]
    lib.vb_step.restype = ctypes.c_int
    lib.vb_outputs.argtypes = [ctypes.c_int, dp, dp, dp]
    lib.vb_outputs.restype = None
    return lib


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


class VehicleBatch:
    """N vehicles of the plant model, stepped together.

    ``x`` (n, 9) is the state, ``u`` (n, 3) the inputs held over the next step, ``y`` (n, 12) the
    outputs after the last step or :meth:`set_state`. All three are C-contiguous float64 arrays
    owned by the batch (write ``u[...]`` in place; :meth:`step` reads it).
    """

    def __init__(self, n: int = 1, params: VehicleParams | None = None, backend: str = "auto") -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if backend not in ("auto", "c", "casadi"):
            raise ValueError(f"unknown backend {backend!r}; known: 'auto', 'c', 'casadi'")
        self.n = int(n)
        self.params = params if params is not None else VehicleParams()
        self.p = np.ascontiguousarray(vm.param_vector(self.params), dtype=float)
        self.x = np.zeros((self.n, NX))
        self.u = np.zeros((self.n, NU))
        self.y = np.zeros((self.n, NY))
        self._lib = None
        if backend in ("auto", "c"):
            try:
                self._lib = _load()
            except (VehicleModelError, OSError) as exc:
                if backend == "c":
                    raise VehicleModelError(f"the C backend is not available: {exc}") from exc
                log.warning("vehicle batch: C backend not available (%s); using CasADi's VM (slow)", exc)
        self.backend = "c" if self._lib is not None else "casadi"
        if self._lib is not None:
            self._px, self._pu, self._py, self._pp = _ptr(self.x), _ptr(self.u), _ptr(self.y), _ptr(self.p)
        else:
            self._step_map = vm.step.map(self.n)
            self._out_map = vm.outputs.map(self.n)

    def set_state(self, x: np.ndarray, index: int | slice = slice(None)) -> None:
        """Set the state of vehicle(s) ``index`` (rows of ``x``) and refresh the outputs."""
        self.x[index] = x
        self._refresh_outputs()

    def reset(self, index: int, x0_m: float = 0.0, y0_m: float = 0.0, yaw0_rad: float = 0.0,
              vx0_mps: float = 0.0) -> None:
        """Vehicle ``index`` at a pose and speed, wheels rolling freely, steering straight (the
        FMU's initial state for the same initial conditions); its inputs are zeroed."""
        self.x[index] = vm.initial_state_vector(x0_m, y0_m, yaw0_rad, vx0_mps, self.params)
        self.u[index] = 0.0
        self._refresh_outputs()

    def _refresh_outputs(self) -> None:
        if self._lib is not None:
            self._lib.vb_outputs(self.n, self._px, self._pp, self._py)
        else:
            self.y[:] = np.asarray(self._out_map(self.x.T, self.u.T, self.p)).T

    def step(self, k: int = 1) -> np.ndarray:
        """Advance every vehicle by ``k`` steps of ``DT_S`` with the inputs ``u``; returns ``y``."""
        if self._lib is not None:
            bad = self._lib.vb_step(self.n, int(k), self._px, self._pu, self._pp, self._py)
        else:
            for _ in range(int(k)):
                self.x[:] = np.asarray(self._step_map(self.x.T, self.u.T, self.p)).T
            self._refresh_outputs()
            finite = np.all(np.isfinite(self.x), axis=1)
            bad = 0 if finite.all() else int(np.argmin(finite)) + 1
        if bad:
            raise VehicleModelError(f"vehicle {bad - 1}: the state became non-finite (inputs {self.u[bad - 1]})")
        return self.y
