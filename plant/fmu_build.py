"""Build the FMI 2.0 Co-Simulation FMU "VehicleSingleTrack.fmu" from the CasADi vehicle model.

Pipeline (all from one variable table, plant.vehicle_model's name lists plus VehicleParams):
  1. CasADi C code generation of vehicle_step, vehicle_substep, vehicle_outputs and
     vehicle_initial_state (vehicle_model_gen.c/.h);
  2. vehicle_layout.h: value-reference layout, names, start values and parameter checks;
  3. gcc -O2 -shared -fPIC of plant/fmi2_cs_wrapper.c + the generated code against the FMI 2.0 headers
     shipped with fmpy (fmpy/c-code) into binaries/<platform>/VehicleSingleTrack.so;
  4. modelDescription.xml; the sources go into sources/ so other platforms can recompile;
  5. a zip with fixed timestamps and permissions.

The result is cached in <root>/<key>/VehicleSingleTrack.fmu, where <root> is `cache_dir` if given,
else $VVE_RIG_CACHE/fmu, else ~/.cache/vve-rig/fmu, and <key> is the sha256 of the model sources
(vehicle_model.py, vehicle_params.py, this file), the wrapper source, the FMI headers, the CasADi
version and the compiler's version. An fcntl lock keeps parallel processes from building twice; the
FMU is written to a temporary file and renamed into place. The same inputs give byte-identical
binaries, modelDescription.xml and zip.

    python -m plant.fmu_build [--cache-dir DIR]    builds (if needed) and prints the path
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import logging
import os
import shutil
import sys
import tempfile
import time
import uuid
import zipfile
from pathlib import Path

from xml.sax.saxutils import quoteattr

from runtime.native_build import (CACHE_ENV, CFLAGS, NativeBuildError, build_once, cache_dir,
                                  compile_shared_library, compiler_version)

MODEL_IDENTIFIER = "VehicleSingleTrack"
FMU_FILENAME = f"{MODEL_IDENTIFIER}.fmu"
_HERE = Path(__file__).resolve().parent
_KEY_SOURCES = ("vehicle_model.py", "vehicle_signals.py", "vehicle_params.py", "fmu_build.py", "fmi2_cs_wrapper.c")
_FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
_GEN_BASENAME = "vehicle_model_gen"
_LOG_CATEGORIES = (("logStatusError", "errors (always reported)"), ("logCalls", "calls of FMI functions"))
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)

# FMI unit name -> SI base-unit exponents
_UNITS: dict[str, dict[str, int]] = {
    "m": {"m": 1}, "m2": {"m": 2}, "rad": {"rad": 1}, "s": {"s": 1}, "kg": {"kg": 1},
    "m/s": {"m": 1, "s": -1}, "m/s2": {"m": 1, "s": -2}, "rad/s": {"rad": 1, "s": -1},
    "N": {"kg": 1, "m": 1, "s": -2}, "N.m": {"kg": 1, "m": 2, "s": -2}, "N/rad": {"kg": 1, "m": 1, "s": -2, "rad": -1},
    "kg.m2": {"kg": 1, "m": 2}, "kg/m3": {"kg": 1, "m": -3}, "s/m": {"s": 1, "m": -1},
}

log = logging.getLogger(__name__)


class FmuBuildError(NativeBuildError):
    """The FMU could not be generated or compiled."""


# --- cache key ----------------------------------------------------------------------------------

def fmi_header_dir() -> Path:
    import importlib.util

    # found, not imported: importing fmpy (and casadi, below) cost `rig up` 0.1 s before any work
    spec = importlib.util.find_spec("fmpy")
    if spec is None or not spec.submodule_search_locations:
        raise FmuBuildError("fmpy is not installed: its FMI 2.0 headers are needed to build the FMU")
    path = Path(list(spec.submodule_search_locations)[0]).resolve() / "c-code"
    if not all((path / h).is_file() for h in _FMI_HEADERS):
        raise FmuBuildError(f"FMI 2.0 headers not found in {path}")
    return path


@functools.lru_cache(maxsize=None)
def build_key() -> str:
    """sha256 over everything the FMU's bytes depend on."""
    from importlib.metadata import version

    h = hashlib.sha256(b"vve-rig VehicleSingleTrack FMU\n")
    for name in _KEY_SOURCES:
        h.update(name.encode() + b"\n" + (_HERE / name).read_bytes())
    for name in _FMI_HEADERS:
        h.update(name.encode() + b"\n" + (fmi_header_dir() / name).read_bytes())
    h.update(f"casadi {version('casadi')}\n{compiler_version()}\n{' '.join(CFLAGS)}\n".encode())
    return h.hexdigest()


def default_cache_root() -> Path:
    return cache_dir("fmu")


# --- variable table -----------------------------------------------------------------------------

def variable_table() -> list[dict]:
    """One row per FMU variable, in value-reference order (the layout the C wrapper uses)."""
    from plant import vehicle_model as vm
    from plant.vehicle_params import FRACTION, MODEL_CHOICE, NON_NEGATIVE, POSITIVE, VehicleParams

    defaults, checks = VehicleParams().as_dict(), VehicleParams.checks()
    rows = []
    for name in vm.INITIAL_CONDITION_NAMES:
        rows.append({"name": name, "group": "initial_condition", "start": 0.0, "check": "any"})
    for name in vm.PARAM_NAMES:
        rows.append({"name": name, "group": "parameter", "start": defaults[name], "check": checks[name]})
    for name in vm.INPUT_NAMES:
        rows.append({"name": name, "group": "input", "start": 0.0, "check": "any"})
    for name in vm.OUTPUT_NAMES:
        rows.append({"name": name, "group": "output", "start": None, "check": "any"})
    for vr, row in enumerate(rows):
        row["vr"] = vr
        row["unit"] = vm.VARIABLE_UNITS[row["name"]]
        row["description"] = vm.VARIABLE_DESCRIPTIONS[row["name"]]
        if row["unit"] and row["unit"] not in _UNITS:
            raise FmuBuildError(f"unit {row['unit']!r} of {row['name']} has no definition in fmu_build._UNITS")
        if row["check"] not in ("any", POSITIVE, NON_NEGATIVE, FRACTION, MODEL_CHOICE):
            raise FmuBuildError(f"unknown check {row['check']!r} for {row['name']}")
    return rows


def _guid(key: str) -> str:
    return "{" + str(uuid.UUID(bytes=hashlib.sha256(key.encode()).digest()[:16], version=5)) + "}"


def _c_double(value: float) -> str:
    return repr(float(value))  # shortest round-trip representation: exact in C


def _layout_header(rows: list[dict], guid: str) -> str:
    from plant import vehicle_model as vm

    groups = [r["group"] for r in rows]
    first = {g: groups.index(g) for g in ("initial_condition", "parameter", "input", "output")}
    check_ids = {"any": 0, "positive": 1, "non_negative": 2, "fraction": 3, "model_choice": 4}
    qp_rows = [r for r in rows if r["group"] in ("initial_condition", "parameter")]
    lines = [
        "/* Generated by plant/fmu_build.py from the model's variable table. Do not edit. */",
        "#ifndef VEHICLE_LAYOUT_H", "#define VEHICLE_LAYOUT_H", "",
        f'#define VST_MODEL_IDENTIFIER "{MODEL_IDENTIFIER}"',
        f'#define VST_GUID "{guid}"',
        f"#define VST_NX {len(vm.STATE_NAMES)}",
        f"#define VST_NU {len(vm.INPUT_NAMES)}",
        f"#define VST_NY {len(vm.OUTPUT_NAMES)}",
        f"#define VST_NP {len(vm.PARAM_NAMES)}",
        f"#define VST_NQ {len(vm.INITIAL_CONDITION_NAMES)}",
        f"#define VST_VR_Q {first['initial_condition']}",
        f"#define VST_VR_P {first['parameter']}",
        f"#define VST_VR_U {first['input']}",
        f"#define VST_VR_Y {first['output']}",
        f"#define VST_NVR {len(rows)}",
        f"#define VST_P_WHEEL_RADIUS {vm.PARAM_NAMES.index('wheel_radius_m')}",
        f"#define VST_DT_NOMINAL {_c_double(vm.DT_S)}",
        f"#define VST_H_MAX {_c_double(vm.H_MAX_S)}",
        "#define VST_CHECK_ANY 0", "#define VST_CHECK_POSITIVE 1",
        "#define VST_CHECK_NON_NEGATIVE 2", "#define VST_CHECK_FRACTION 3", "#define VST_CHECK_MODEL_CHOICE 4", "",
        "static const char *const VST_NAMES[VST_NVR] = {",
        *[f'    "{r["name"]}",' for r in rows], "};", "",
        "static const double VST_START[VST_NVR] = {",
        *[f"    {_c_double(r['start'] if r['start'] is not None else 0.0)}, /* {r['name']} */" for r in rows], "};", "",
        "static const int VST_CHECK[VST_NQ + VST_NP] = {",
        *[f"    {check_ids[r['check']]}, /* {r['name']} */" for r in qp_rows], "};", "",
        f"#define VST_N_LOG_CATEGORIES {len(_LOG_CATEGORIES)}",
        "static const char *const VST_LOG_CATEGORIES[VST_N_LOG_CATEGORIES] = {",
        *[f'    "{name}",' for name, _ in _LOG_CATEGORIES], "};", "",
        "#endif", "",
    ]
    return "\n".join(lines)


def model_description_xml(rows: list[dict], guid: str, source_files: list[str]) -> str:
    import casadi

    from plant import vehicle_model as vm

    used_units = sorted({r["unit"] for r in rows if r["unit"]})
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<fmiModelDescription",
        '  fmiVersion="2.0"',
        f'  modelName="{MODEL_IDENTIFIER}"',
        f'  guid="{guid}"',
        '  description="Nonlinear single-track vehicle with Modified Dugoff tyres, wheel dynamics and a '
        'rate-limited steering actuator (vve-rig plant)"',
        f'  generationTool="vve-rig plant/fmu_build.py, CasADi {casadi.__version__}"',
        '  variableNamingConvention="flat"',
        '  numberOfEventIndicators="0">',
        "  <CoSimulation",
        f'    modelIdentifier="{MODEL_IDENTIFIER}"',
        '    needsExecutionTool="false"',
        '    canHandleVariableCommunicationStepSize="true"',
        '    canInterpolateInputs="false"',
        '    maxOutputDerivativeOrder="0"',
        '    canRunAsynchronuously="false"',
        '    canBeInstantiatedOnlyOncePerProcess="false"',
        '    canNotUseMemoryManagementFunctions="false"',
        '    canGetAndSetFMUstate="true"',
        '    canSerializeFMUstate="true"',
        '    providesDirectionalDerivative="false">',
        "    <SourceFiles>",
        *[f'      <File name="{name}"/>' for name in source_files],
        "    </SourceFiles>",
        "  </CoSimulation>",
        "  <UnitDefinitions>",
    ]
    for unit in used_units:
        exps = " ".join(f'{k}="{v}"' for k, v in _UNITS[unit].items())
        out += [f'    <Unit name="{unit}">', f"      <BaseUnit {exps}/>", "    </Unit>"]
    out += ["  </UnitDefinitions>", "  <LogCategories>"]
    out += [f'    <Category name="{n}" description="{d}"/>' for n, d in _LOG_CATEGORIES]
    out += ["  </LogCategories>",
            f'  <DefaultExperiment startTime="0.0" stopTime="10.0" stepSize="{vm.DT_S!r}"/>',
            "  <ModelVariables>"]
    for r in rows:
        attrs = {
            "initial_condition": 'causality="parameter" variability="fixed" initial="exact"',
            "parameter": 'causality="parameter" variability="fixed" initial="exact"',
            "input": 'causality="input" variability="continuous"',
            "output": 'causality="output" variability="continuous" initial="calculated"',
        }[r["group"]]
        real = "<Real"
        if r["start"] is not None:
            real += f' start="{float(r["start"])!r}"'
        if r["unit"]:
            real += f' unit="{r["unit"]}"'
        out += [f'    <!-- index {r["vr"] + 1} -->',
                f'    <ScalarVariable name="{r["name"]}" valueReference="{r["vr"]}" {attrs} '
                f'description={quoteattr(r["description"])}>',
                f"      {real}/>", "    </ScalarVariable>"]
    outputs = [r for r in rows if r["group"] == "output"]
    out += ["  </ModelVariables>", "  <ModelStructure>", "    <Outputs>"]
    # outputs are functions of the state only: no direct feedthrough from the inputs
    out += [f'      <Unknown index="{r["vr"] + 1}" dependencies="" dependenciesKind=""/>' for r in outputs]
    out += ["    </Outputs>", "    <InitialUnknowns>"]
    out += [f'      <Unknown index="{r["vr"] + 1}"/>' for r in outputs]
    out += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(out)


# --- build --------------------------------------------------------------------------------------

def _generate_c(work: Path) -> None:
    import casadi as ca

    from plant import vehicle_model as vm

    cg = ca.CodeGenerator(f"{_GEN_BASENAME}.c", {"with_header": True})
    for fn in (vm.step, vm.substep, vm.outputs, vm.initial_state):
        cg.add(fn)
    cg.generate(str(work) + os.sep)


def _compile(work: Path, sources: list[str], library: Path) -> None:
    compile_shared_library(work, sources, str(library.relative_to(work)), "the FMU",
                           (f"-ffile-prefix-map={work}=.", f"-I{fmi_header_dir()}"))


def _write_zip(out: Path, files: list[tuple[str, Path]]) -> None:
    with zipfile.ZipFile(out, "w") as zf:
        for arcname, path in files:
            info = zipfile.ZipInfo(arcname, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.create_system = 3  # unix, so the permission bits below are honoured
            info.external_attr = (0o100755 if arcname.endswith(".so") else 0o100644) << 16
            zf.writestr(info, path.read_bytes(), compresslevel=9)


def build_fmu(out_path: Path, work_dir: Path | None = None) -> Path:
    """Build the FMU into out_path (no caching). Returns out_path."""
    import fmpy

    if not sys.platform.startswith("linux"):
        raise FmuBuildError(f"building the FMU is implemented for Linux only, not {sys.platform}")
    out_path = Path(out_path)
    with tempfile.TemporaryDirectory(prefix="vst-build-") as tmp:
        work = Path(work_dir) if work_dir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        work = work.resolve()
        key = build_key()
        guid = _guid(key)
        rows = variable_table()
        _generate_c(work)
        (work / "vehicle_layout.h").write_text(_layout_header(rows, guid))
        shutil.copyfile(_HERE / "fmi2_cs_wrapper.c", work / "fmi2_cs_wrapper.c")
        c_sources = ["fmi2_cs_wrapper.c", f"{_GEN_BASENAME}.c"]
        bin_dir = work / "binaries" / fmpy.platform
        bin_dir.mkdir(parents=True, exist_ok=True)
        library = bin_dir / f"{MODEL_IDENTIFIER}{fmpy.sharedLibraryExtension}"
        _compile(work, c_sources, library)
        (work / "modelDescription.xml").write_text(model_description_xml(rows, guid, c_sources))
        source_files = [*c_sources, "vehicle_layout.h", f"{_GEN_BASENAME}.h"]
        files = [("modelDescription.xml", work / "modelDescription.xml"),
                 (library.relative_to(work).as_posix(), library),
                 *[(f"sources/{name}", work / name) for name in source_files]]
        _write_zip(out_path, files)
    return out_path


def ensure_fmu(cache_dir: Path | None = None) -> Path:
    """Path of the cached FMU, building it first if this key has not been built yet."""
    root = Path(cache_dir) if cache_dir is not None else default_cache_root()

    def build(fmu: Path) -> None:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=fmu.parent, prefix=".build-") as tmp:
            partial = Path(tmp) / FMU_FILENAME
            build_fmu(partial, work_dir=Path(tmp) / "work")
            with open(partial, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(partial, fmu)
        log.info("built %s in %.2f s", fmu, time.perf_counter() - t0)
    return build_once(root / build_key() / FMU_FILENAME, build)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plant.fmu_build", description=__doc__.splitlines()[0])
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help=f"cache root (default: ${CACHE_ENV}/fmu or ~/.cache/vve-rig/fmu)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        path = ensure_fmu(args.cache_dir)
    except FmuBuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
