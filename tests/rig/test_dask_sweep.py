"""``rig sweep`` / ``rig catalogue --executor dask://HOST:PORT`` on a real local Dask cluster: a
``dask scheduler`` and a ``dask worker`` (two worker processes under their nanny) started and
stopped by the test on 127.0.0.1. The Dask sweep's rows and recordings equal a local sweep's; a
worker killed in the middle of a run has its run redone on another worker; bad addresses and a
missing scheduler are named."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil  # distributed's own dependency
import pytest

distributed = pytest.importorskip("distributed", reason="the Dask distributed package is not installed")

from rig.catalogue import CatalogueOptions, catalogue
from rig.dask_executor import DaskExecutor, scheduler_address, source_fingerprint
from rig.runner import OptionError
from rig.sweep import SweepOptions, sweep
from runtime.free_ports import free_port
from runtime.scenario import SCENARIO_DIR

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from repeat_catalogue import recording_digest  # noqa: E402  (the repeat check's comparison)

# Wall-clock columns: they differ between any two runs.
WALL_COLUMNS = {"wall_s", "realtime_factor", "run_dir"}


class LocalDaskCluster:
    """``dask scheduler`` + ``dask worker --nworkers N --nthreads 1`` as real processes."""

    def __init__(self, folder: Path, nworkers: int = 2):
        self.port = free_port()
        self.address = f"dask://127.0.0.1:{self.port}"
        env = {**os.environ, "TMPDIR": str(folder)}   # the workers' scratch folders, cleaned with tmp_path
        self.log = open(folder / "dask.log", "w")
        dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
        self.scheduler = subprocess.Popen(
            [*dask, "--host", "127.0.0.1", "--port", str(self.port), "--no-dashboard"],
            stdout=self.log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self.worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{self.port}",
             "--nworkers", str(nworkers), "--nthreads", "1", "--no-dashboard", "--memory-limit", "0",
             "--host", "127.0.0.1"],
            stdout=self.log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        with DaskExecutor(self.address) as ex:   # connects, waits for a worker
            deadline = time.monotonic() + 60
            while ex.workers < nworkers and time.monotonic() < deadline:
                time.sleep(0.2)

    def worker_pids(self) -> list[int]:
        """The worker processes (children of the nanny processes under ``dask worker``)."""
        with DaskExecutor(self.address) as ex:
            return sorted(ex.client.run(os.getpid).values())

    def stop(self) -> None:
        for p in (self.worker, self.scheduler):
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for p in (self.worker, self.scheduler):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        self.log.close()


@pytest.fixture
def cluster(tmp_path):
    folder = tmp_path / "dask"
    folder.mkdir()
    c = LocalDaskCluster(folder)
    yield c
    c.stop()


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory) -> Path:
    """fars145 cut to 6 s: a scenario given as a file, which the task carries to the worker."""
    text = (SCENARIO_DIR / "fars145.toml").read_text()
    text = re.sub(r"duration_s = [0-9.]+", "duration_s = 6.0", text)
    text = re.sub(r"ego_route_progress_m = [0-9.]+", "ego_route_progress_m = 300.0", text)
    path = tmp_path_factory.mktemp("scenario") / "fars145_short.toml"
    path.write_text(text)
    return path


def _rows(folder: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL_COLUMNS}
            for r in json.loads((folder / "results.json").read_text())]


def _sweep(scenario: Path, out: Path, executor: str | None, **kw) -> int:
    return sweep(SweepOptions(scenario=str(scenario), out=out, delays=["ecu-plant=0,0.1"], progress=False,
                              executor=executor, **kw))


def test_a_dask_sweep_gives_the_local_sweeps_rows_and_recordings(cluster, short_scenario, tmp_path):
    assert _sweep(short_scenario, tmp_path / "local", None, jobs=2) == 0
    assert _sweep(short_scenario, tmp_path / "dask_sweep", cluster.address) == 0
    local, dask = _rows(tmp_path / "local"), _rows(tmp_path / "dask_sweep")
    assert len(local) == 2 and local == dask
    assert (tmp_path / "dask_sweep" / "table.md").is_file()
    workers = set()
    for run_l, run_d in zip(sorted((tmp_path / "local").glob("run*")), sorted((tmp_path / "dask_sweep").glob("run*"))):
        assert run_l.name == run_d.name
        files_l = {p.relative_to(run_l) for p in run_l.rglob("*")}
        files_d = {p.relative_to(run_d) for p in run_d.rglob("*")}
        assert files_d - files_l == {Path("executor.json")}, "the run folder came back whole"
        mcap_l, mcap_d = sorted(run_l.glob("*.mcap")), sorted(run_d.glob("*.mcap"))
        assert mcap_l and [p.name for p in mcap_l] == [p.name for p in mcap_d]
        for a, b in zip(mcap_l, mcap_d):
            da, db = recording_digest(a), recording_digest(b)
            assert da == db, f"{b} differs from {a} on {sorted(k for k in da.keys() | db.keys() if da.get(k) != db.get(k))}"
        where = json.loads((run_d / "executor.json").read_text())
        assert where["executor"] == "dask" and where["worker"].startswith("tcp://127.0.0.1:")
        workers.add(where["worker"])
    print(f"runs spread over {len(workers)} workers: {sorted(workers)}")


def test_a_worker_killed_during_a_run_has_its_run_redone_elsewhere(cluster, short_scenario, tmp_path):
    out = tmp_path / "sweep"
    env = {**os.environ}
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "sweep", "--scenario", str(short_scenario),
                             "--delay", "ecu-plant=0,0.05,0.1", "--executor", cluster.address, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    workers = cluster.worker_pids()
    victim = None
    deadline = time.monotonic() + 120
    while victim is None and time.monotonic() < deadline and proc.poll() is None:
        for pid in workers:   # a worker with a rig up running under it (started by one of its task threads)
            try:
                if any("rig" in " ".join(c.cmdline()) for c in psutil.Process(pid).children()):
                    victim = pid
                    break
            except psutil.Error:
                continue
        time.sleep(0.1)
    assert victim is not None, f"no worker ever ran a rig up: {proc.poll()} {proc.stderr.read() if proc.poll() is not None else ''}"
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    rows = json.loads((out / "results.json").read_text())
    assert [r["verdict"] for r in rows] != [] and all(r["verdict"] != "error" for r in rows), rows
    pids = [json.loads((Path(r["run_dir"]) / "executor.json").read_text())["worker_pid"] for r in rows]
    assert victim not in pids, "every run finished on a worker that lived"
    assert len(rows) == 3


def test_a_catalogue_on_dask_runs_each_scenario_off_and_on(cluster, tmp_path):
    out = tmp_path / "cat"
    code = catalogue(CatalogueOptions(out=out, scenarios=["lane_change"], progress=False, executor=cluster.address))
    rows = json.loads((out / "results.json").read_text())
    assert [(r["scenario"], r["safety"]) for r in rows] == [("lane_change", False), ("lane_change", True)]
    assert all(r["verdict"] != "error" for r in rows) and code in (0, 1), rows
    assert all((Path(r["run_dir"]) / "executor.json").is_file() for r in rows)


def test_a_worker_with_other_rig_sources_is_refused_by_name(cluster, monkeypatch):
    from rig import dask_executor
    monkeypatch.setattr(dask_executor, "source_fingerprint", lambda: "0123456789abcdef")
    with pytest.raises(OptionError, match=r"2 of 2 workers run other rig sources than this side \(0123456789abcdef\)"):
        DaskExecutor(cluster.address)
    assert source_fingerprint() != "0123456789abcdef"


@pytest.mark.parametrize("spec, message", [
    ("dask:/127.0.0.1:8786", "expected 'local' or dask://HOST:PORT"),
    ("dask://127.0.0.1", "expected dask://HOST:PORT with a port number"),
    ("dask://127.0.0.1:99999", "expected dask://HOST:PORT with a port number"),
    ("tcp://127.0.0.1:8786", "expected 'local' or dask://HOST:PORT"),
])
def test_a_bad_executor_is_named(spec, message):
    with pytest.raises(OptionError, match=re.escape(message)):
        scheduler_address(spec)


def test_no_scheduler_is_named_before_the_sweep_folder_is_made(tmp_path, capsys, monkeypatch):
    from rig import dask_executor
    monkeypatch.setattr(dask_executor, "CONNECT_TIMEOUT_S", 2.0)
    port = free_port()
    out = tmp_path / "never"
    assert sweep(SweepOptions(scenario="fars145", out=out, executor=f"dask://127.0.0.1:{port}", progress=False)) == 2
    assert f"no Dask scheduler answers at tcp://127.0.0.1:{port} within 2 s" in capsys.readouterr().err
    assert not out.exists()
