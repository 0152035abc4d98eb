"""The FMU build: validation, exported API, variable table, cache, lock and reproducibility."""

from __future__ import annotations

import ctypes
import re
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import fmpy
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from plant import fmu_build
from plant import vehicle_model as vm
from plant.vehicle_params import VehicleParams

REPO = Path(__file__).resolve().parents[2]


def _fmi2_function_names() -> list[str]:
    header = (fmu_build.fmi_header_dir() / "fmi2Functions.h").read_text()
    return sorted(set(re.findall(r"#define\s+(fmi2\w+)\s+fmi2FullName\(", header)))


def test_fmu_passes_fmpy_validation(fmu_path):
    assert validate_fmu(str(fmu_path)) == []


def test_fmu_layout(fmu_path):
    with zipfile.ZipFile(fmu_path) as zf:
        names = set(zf.namelist())
        infos = zf.infolist()
    assert "modelDescription.xml" in names
    assert f"binaries/{fmpy.platform}/VehicleSingleTrack{fmpy.sharedLibraryExtension}" in names
    assert {"sources/fmi2_cs_wrapper.c", "sources/vehicle_model_gen.c"} <= names
    assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in infos)


def test_every_fmi2_function_is_exported(fmu_path, tmp_path):
    names = _fmi2_function_names()
    assert len(names) == 44  # 26 common + 10 model exchange + 8 co-simulation
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(tmp_path)
    lib = ctypes.CDLL(str(tmp_path / "binaries" / fmpy.platform / f"VehicleSingleTrack{fmpy.sharedLibraryExtension}"))
    missing = [n for n in names if not hasattr(lib, n)]
    assert missing == []
    # the CasADi functions stay internal
    assert not hasattr(lib, "vehicle_step")


def test_model_description_matches_the_variable_table(fmu_path):
    md = read_model_description(str(fmu_path))
    assert md.fmiVersion == "2.0"
    assert md.coSimulation is not None and md.modelExchange is None
    assert md.coSimulation.modelIdentifier == "VehicleSingleTrack"
    assert float(md.defaultExperiment.stepSize) == vm.DT_S
    by_name = {v.name: v for v in md.modelVariables}
    expected = [*vm.INITIAL_CONDITION_NAMES, *vm.PARAM_NAMES, *vm.INPUT_NAMES, *vm.OUTPUT_NAMES]
    assert [v.name for v in md.modelVariables] == expected
    assert [v.valueReference for v in md.modelVariables] == list(range(len(expected)))
    defaults = VehicleParams().as_dict()
    for name in vm.PARAM_NAMES:
        v = by_name[name]
        assert (v.causality, v.variability, v.initial) == ("parameter", "fixed", "exact")
        assert float(v.start) == defaults[name]
    for name in vm.INITIAL_CONDITION_NAMES:
        assert by_name[name].causality == "parameter" and float(by_name[name].start) == 0.0
    for name in vm.INPUT_NAMES:
        assert by_name[name].causality == "input" and float(by_name[name].start) == 0.0
    for name in vm.OUTPUT_NAMES:
        assert by_name[name].causality == "output"
        assert (by_name[name].unit or "") == vm.VARIABLE_UNITS[name]
    assert [u.variable.name for u in md.outputs] == list(vm.OUTPUT_NAMES)
    assert all(u.dependencies == [] for u in md.outputs)  # no direct feedthrough


def test_cached_build_is_reused(fmu_cache_dir, fmu_path, monkeypatch):
    """Not timed: the cached FMU is returned without a build (none is started, the file is untouched)."""
    builds = []
    monkeypatch.setattr(fmu_build, "build_fmu", lambda *a, **kw: builds.append(a))  # a rebuild would be seen here
    before = fmu_path.stat()
    again = fmu_build.ensure_fmu(fmu_cache_dir)
    assert again == fmu_path
    assert builds == []
    after = fmu_path.stat()
    assert (after.st_ino, after.st_mtime_ns, after.st_size) == (before.st_ino, before.st_mtime_ns, before.st_size)
    assert fmu_path.parent.name == fmu_build.build_key()
    assert fmu_path.name == "VehicleSingleTrack.fmu"


def test_cache_root_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("VVE_RIG_CACHE", str(tmp_path))
    assert fmu_build.default_cache_root() == tmp_path / "fmu"
    monkeypatch.delenv("VVE_RIG_CACHE")
    assert fmu_build.default_cache_root() == Path.home() / ".cache" / "vve-rig" / "fmu"


def test_rebuild_is_byte_identical(fmu_path, tmp_path):
    other = fmu_build.ensure_fmu(tmp_path / "second-cache")
    assert other != fmu_path
    with zipfile.ZipFile(fmu_path) as a, zipfile.ZipFile(other) as b:
        assert a.namelist() == b.namelist()
        for name in a.namelist():
            assert a.read(name) == b.read(name), name
    assert fmu_path.read_bytes() == other.read_bytes()


def test_parallel_processes_build_once(tmp_path):
    cache = tmp_path / "shared-cache"
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        from plant import fmu_build
        calls = []
        original = fmu_build.build_fmu
        def counting(*args, **kwargs):
            calls.append(1)
            return original(*args, **kwargs)
        fmu_build.build_fmu = counting
        path = fmu_build.ensure_fmu(__import__("pathlib").Path({str(cache)!r}))
        print(len(calls), path)
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(3)]
    results = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in results]
    builds = [int(out.split()[0]) for out, _ in results]
    paths = {out.split()[1] for out, _ in results}
    assert sum(builds) == 1
    assert len(paths) == 1
    assert validate_fmu(paths.pop()) == []
    leftovers = [p.name for p in next(cache.iterdir()).iterdir() if p.name.startswith(".build-")]
    assert leftovers == []


def test_command_line_prints_the_path(fmu_cache_dir, fmu_path):
    out = subprocess.run([sys.executable, "-m", "plant.fmu_build", "--cache-dir", str(fmu_cache_dir)],
                         cwd=REPO, capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == str(fmu_path)
