"""The vehicle FMU stepped with fmpy, following FMPy's explicit lifecycle (examples/custom_input.py).

    with VehicleFmu(ensure_fmu(), dt_s=0.01, vx0_mps=10.0) as car:
        y = car.step(steer_cmd_rad=0.05, drive_torque_cmd_Nm=300.0, brake_torque_cmd_Nm=0.0)
        y["vx_mps"], y["t_s"]

The FMU is extracted once per process and FMU file (a new VehicleFmu of the same file reuses the
extracted folder), value references are looked up by name once, and every step is one
fmi2SetReal, one fmi2DoStep and one fmi2GetReal on preallocated ctypes buffers. Every FMI error is
raised as FmuError carrying the FMU's own log messages.
"""

from __future__ import annotations

import atexit
import collections
import ctypes
import math
import os
import shutil
import threading
from pathlib import Path

from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Real,
    fmi2ValueReference,
)

from plant.vehicle_signals import INITIAL_CONDITION_NAMES, INPUT_NAMES, OUTPUT_NAMES
from plant.vehicle_params import VehicleParams

_STATUS_LABELS = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")


class FmuError(RuntimeError):
    """An FMI call failed, or the FMU is not the expected vehicle FMU."""


# --- one extraction per FMU file and process --------------------------------------------------

_extract_lock = threading.Lock()
_extracted: dict[tuple[str, int, int], tuple[str, object]] = {}
_owner_pid = os.getpid()


def _cleanup_extracted() -> None:
    if os.getpid() != _owner_pid:  # a forked child must not delete its parent's folders
        return
    for unzipdir, _ in _extracted.values():
        shutil.rmtree(unzipdir, ignore_errors=True)
    _extracted.clear()


atexit.register(_cleanup_extracted)


def _extract_once(fmu_path: Path) -> tuple[str, object]:
    """(unzip directory, model description) of fmu_path, extracted on first use in this process."""
    path = fmu_path.resolve()
    try:
        st = path.stat()
    except OSError as exc:
        raise FmuError(f"cannot read FMU {fmu_path}: {exc}") from exc
    key = (str(path), st.st_size, st.st_mtime_ns)
    with _extract_lock:
        if key not in _extracted:
            try:
                description = read_model_description(str(path))
                unzipdir = extract(str(path))
            except Exception as exc:  # fmpy raises plain Exceptions for broken archives
                raise FmuError(f"cannot open FMU {fmu_path}: {exc}") from exc
            _extracted[key] = (unzipdir, description)
        return _extracted[key]


class VehicleFmu:
    """One instance of the VehicleSingleTrack FMU: initialised in __init__, stepped with step()."""

    def __init__(self, fmu_path: Path, dt_s: float = 0.01, x0_m: float = 0.0, y0_m: float = 0.0,
                 yaw0_rad: float = 0.0, vx0_mps: float = 0.0, params: VehicleParams | None = None,
                 instance_name: str = "vehicle", start_time_s: float = 0.0) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
        initial = dict(zip(INITIAL_CONDITION_NAMES, (x0_m, y0_m, yaw0_rad, vx0_mps)))
        for name, value in initial.items():
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        self.dt_s = float(dt_s)
        self.params = params if params is not None else VehicleParams()
        self.fmu_path = Path(fmu_path)
        self._fmu: FMU2Slave | None = None
        self._log: collections.deque[str] = collections.deque(maxlen=50)
        self._unzipdir, description = _extract_once(self.fmu_path)
        if description.coSimulation is None:
            raise FmuError(f"{fmu_path} has no Co-Simulation interface")

        vrs = {v.name: v.valueReference for v in description.modelVariables}
        missing = [n for n in (*INITIAL_CONDITION_NAMES, *VehicleParams.field_names(), *INPUT_NAMES, *OUTPUT_NAMES)
                   if n not in vrs]
        if missing:
            raise FmuError(f"{fmu_path} lacks the variables {', '.join(missing)}; is it the vehicle FMU?")
        self._input_vr = (fmi2ValueReference * len(INPUT_NAMES))(*(vrs[n] for n in INPUT_NAMES))
        self._output_vr = (fmi2ValueReference * len(OUTPUT_NAMES))(*(vrs[n] for n in OUTPUT_NAMES))
        self._input_buf = (fmi2Real * len(INPUT_NAMES))()
        self._output_buf = (fmi2Real * len(OUTPUT_NAMES))()
        start_values = {**initial, **self.params.as_dict()}

        self._callbacks = self._make_callbacks()
        self._start_time_s = float(start_time_s)
        self._time_s = self._start_time_s
        self._steps = 0
        self._started = False
        self._fmu = self._call("loading the FMU's library", FMU2Slave, guid=description.guid,
                               unzipDirectory=self._unzipdir,
                               modelIdentifier=description.coSimulation.modelIdentifier,
                               instanceName=instance_name)
        try:
            self._call("instantiate", self._fmu.instantiate, callbacks=self._callbacks)
            self._started = True
            self._call("setupExperiment", self._fmu.setupExperiment, startTime=self._time_s)
            self._call("setReal", self._fmu.setReal, [vrs[n] for n in start_values], list(start_values.values()))
            self._call("enterInitializationMode", self._fmu.enterInitializationMode)
            self._call("exitInitializationMode", self._fmu.exitInitializationMode)
        except BaseException:
            self.close()
            raise
        self._component = self._fmu.component
        self._set_real = self._fmu.fmi2SetReal
        self._get_real = self._fmu.fmi2GetReal
        self._do_step = self._fmu.fmi2DoStep
        self._outputs = self._read_outputs()

    # --- FMI plumbing ---------------------------------------------------------------------------
    def _make_callbacks(self) -> fmi2CallbackFunctions:
        from fmpy import calloc, free
        from fmpy.logging import addLoggerProxy

        def logger(env, instance_name, status, category, message):
            label = _STATUS_LABELS[status] if 0 <= status < len(_STATUS_LABELS) else str(status)
            self._log.append(f"[{label}] {(category or b'').decode(errors='replace')}: "
                             f"{(message or b'').decode(errors='replace')}")

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(callbacks))  # formats the variadic message in C
        return callbacks

    def _error(self, what: str, exc: BaseException | None = None) -> FmuError:
        detail = "; ".join(list(self._log)[-5:])
        msg = f"{self.fmu_path.name}: {what} failed"
        if exc is not None:
            msg += f" ({exc})"
        if detail:
            msg += f": {detail}"
        return FmuError(msg)

    def _call(self, what: str, fn, *args, **kwargs):
        try:
            result = fn(*args, **kwargs)
        except FMICallException as exc:
            raise self._error(what, exc) from exc
        except FmuError:
            raise
        except Exception as exc:  # fmpy raises plain Exceptions, e.g. when instantiate returns NULL
            raise self._error(what, exc) from exc
        return result

    def _read_outputs(self) -> dict[str, float]:
        try:
            self._get_real(self._component, self._output_vr, len(OUTPUT_NAMES), self._output_buf)
        except FMICallException as exc:
            raise self._error("fmi2GetReal", exc) from exc
        out = dict(zip(OUTPUT_NAMES, self._output_buf))
        out["t_s"] = self._time_s
        return out

    # --- public API -----------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._time_s

    @property
    def outputs(self) -> dict[str, float]:
        """Outputs after the last step (after initialisation before the first step), plus "t_s"."""
        return dict(self._outputs)

    @property
    def closed(self) -> bool:
        return self._fmu is None

    def step(self, steer_cmd_rad: float, drive_torque_cmd_Nm: float, brake_torque_cmd_Nm: float) -> dict[str, float]:
        """Hold the commands for dt_s, advance the FMU, return the outputs by name plus "t_s"."""
        if self._fmu is None:
            raise FmuError("step() on a closed VehicleFmu")
        if not (math.isfinite(steer_cmd_rad) and math.isfinite(drive_torque_cmd_Nm)
                and math.isfinite(brake_torque_cmd_Nm)):
            raise ValueError(f"non-finite command: steer {steer_cmd_rad!r}, drive {drive_torque_cmd_Nm!r}, "
                             f"brake {brake_torque_cmd_Nm!r}")
        buf = self._input_buf
        buf[0], buf[1], buf[2] = steer_cmd_rad, drive_torque_cmd_Nm, brake_torque_cmd_Nm
        try:
            self._set_real(self._component, self._input_vr, len(INPUT_NAMES), buf)
            self._do_step(self._component, self._time_s, self.dt_s, 1)
        except FMICallException as exc:
            raise self._error(exc.function, exc) from exc
        self._steps += 1
        # t = t0 + k dt, not a running sum, so long runs do not drift off the 10 ms grid
        self._time_s = self._start_time_s + self._steps * self.dt_s
        self._outputs = self._read_outputs()
        return self._outputs

    def close(self) -> None:
        """fmi2Terminate and fmi2FreeInstance; safe to call twice."""
        fmu, self._fmu = self._fmu, None
        if fmu is None:
            return
        try:
            if self._started and fmu.component is not None:
                try:
                    fmu.terminate()
                except FMICallException:
                    pass  # freeing the instance is still allowed (and necessary)
                fmu.freeInstance()  # also unloads the library: never touch `fmu` again
            else:
                fmu.freeLibrary()
        finally:
            self._started = False

    def __enter__(self) -> "VehicleFmu":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def extracted_dirs() -> list[str]:
    """Folders this process extracted FMUs into (removed at exit)."""
    return [d for d, _ in _extracted.values() if os.path.isdir(d)]
