"""``--executor dask://HOST:PORT``: the runs of ``rig sweep`` and ``rig catalogue`` on a Dask
distributed cluster instead of this machine's cores.

Each planned run is one Dask task. A worker runs ``rig up`` into a scratch folder of its own
(:func:`run_on_worker`), packs the run's folder as tar.gz and hands it back; this side unpacks it
into the run's place under ``--out`` and reads it with :func:`rig.runner.result_row`, so a Dask
sweep's folder, rows and table are those of a local sweep. How the cluster is made is the user's:
``dask scheduler`` and ``dask worker`` by hand, or Slurm/PBS through dask-jobqueue, or Kubernetes
through dask-kubernetes; the rig only needs the scheduler's address.

What a worker needs: the same rig (its sources are fingerprinted, :func:`source_fingerprint`; a
worker with other sources is refused and named before any run starts, and checked again by each
task for workers that join later), and the system tools the scenario uses. A scenario given as a
file path is sent with the task; one given by name is the worker's own copy, which the
fingerprint covers. Paths inside ``--up-arg`` values are the worker's paths.

Failures: a task whose worker dies is rescheduled by the Dask scheduler on another worker (its
``distributed.scheduler.allowed-failures``, 3 by default); a task that raised is retried
:data:`RETRIES` times; a run that still fails becomes an ``error`` row whose reason names the
cause, and the other runs go on. Each run folder gets ``executor.json``: the scheduler, the worker
and host that ran it, and the worker's wall time.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import socket
import tarfile
import tempfile
import time
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterable

from rig.runner import OptionError, PlannedRun, Run, print_progress, result_row, run_up

SCHEME = "dask://"
RETRIES = 1                 # a task that raised (not a dead worker: the scheduler handles those)
CONNECT_TIMEOUT_S = 10.0    # the scheduler must answer within this
WORKER_WAIT_S = 30.0        # and have at least one worker within this
SCENARIO_IN_TASK = "scenario.toml"
# the packages of the rig (pyproject's include) and the scenario folder: what a worker must share
_SOURCE_PACKAGES = ("rig", "ecu", "plant", "virtual_env", "transport", "runtime", "recorder", "gnss_replayer",
                    "gnss_bridge")


def scheduler_address(spec: str) -> str:
    """``dask://HOST:PORT`` -> ``tcp://HOST:PORT``; :class:`OptionError` for anything else."""
    if not spec.startswith(SCHEME):
        raise OptionError(f"--executor {spec!r}: expected 'local' or dask://HOST:PORT (a Dask scheduler)")
    hostport = spec[len(SCHEME):].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise OptionError(f"--executor {spec!r}: expected dask://HOST:PORT with a port number "
                          "(for example dask://127.0.0.1:8786)")
    return f"tcp://{hostport}"


@lru_cache(maxsize=1)
def source_fingerprint() -> str:
    """A sha256 over the rig's Python sources and scenario files (relative path and content), so
    that a worker running other code than this side is found before it produces other results."""
    from runtime.scenario import SCENARIO_DIR
    root = SCENARIO_DIR.parent
    h = hashlib.sha256()
    files = [p for pkg in _SOURCE_PACKAGES for p in (root / pkg).rglob("*.py")]
    files += list(SCENARIO_DIR.glob("*.toml"))
    for p in sorted(files):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _worker_fingerprint() -> str:
    """:func:`source_fingerprint` as a worker computes it (sent by reference, run in the worker)."""
    return source_fingerprint()


class SourceMismatch(RuntimeError):
    """A worker whose rig sources differ from the client's."""


def _pack(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:   # recordings are compressed already
        tar.add(folder, arcname=".")
    return buf.getvalue()


def run_on_worker(args: tuple[str, ...], run_name: str, scenario_text: str | None, save_stdout: bool,
                  fingerprint: str) -> dict:
    """On a Dask worker: ``rig up --out SCRATCH/RUN_NAME ARGS`` (``--scenario`` pointed at
    ``scenario_text`` when given), its folder packed. Returns the exit code, output, wall time,
    the packed folder (None if ``rig up`` made none) and where it ran."""
    if source_fingerprint() != fingerprint:
        raise SourceMismatch(f"worker {socket.gethostname()} runs rig sources {source_fingerprint()}, the "
                             f"client {fingerprint}: install the same rig on every worker")
    with tempfile.TemporaryDirectory(prefix="rig-dask-") as scratch:
        args = list(args)
        if scenario_text is not None:
            path = Path(scratch) / SCENARIO_IN_TASK
            path.write_text(scenario_text, encoding="utf-8")
            args[args.index("--scenario") + 1] = str(path)
        out = Path(scratch) / run_name
        run = run_up(out, *args, save_stdout=save_stdout, die_with_parent=True)   # a killed worker ends its run
        archive = _pack(out) if out.is_dir() else None
    try:
        from distributed import get_worker
        worker = get_worker().address
    except (ImportError, ValueError):   # called outside a worker (as the tests do)
        worker = None
    return dict(returncode=run.returncode, stdout=run.stdout, stderr=run.stderr, wall_s=run.wall_s,
                archive=archive, worker=worker, host=socket.gethostname(), pid=os.getpid())


def _scenario_text(args: tuple[str, ...]) -> str | None:
    """The text of ``--scenario`` when it names a file (a worker may not have it), else None."""
    from runtime.scenario import SCENARIO_DIR, scenario_path
    if "--scenario" not in args:
        return None
    path = scenario_path(args[args.index("--scenario") + 1])
    if path.resolve().parent == SCENARIO_DIR and path.suffix == ".toml":
        return None   # one of the shipped scenarios: the worker's own copy, covered by the fingerprint
    return path.read_text(encoding="utf-8")


def _unpack(archive: bytes, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
        tar.extractall(out, filter="data")   # no absolute paths, links out of the folder or devices


class DaskExecutor:
    """A connection to a Dask scheduler that runs :class:`PlannedRun` lists (:meth:`run_all`)."""

    def __init__(self, spec: str):
        self.spec = spec
        self.address = scheduler_address(spec)
        try:
            from distributed import Client
        except ImportError:
            raise OptionError(f"--executor {spec}: the Dask distributed package is not installed "
                              "(pip install distributed)") from None
        try:
            self.client = Client(self.address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise OptionError(f"--executor {spec}: no Dask scheduler answers at {self.address} "
                              f"within {CONNECT_TIMEOUT_S:g} s ({exc})") from None
        try:
            self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except (TimeoutError, OSError):
            self.close()
            raise OptionError(f"--executor {spec}: the scheduler at {self.address} has no worker after "
                              f"{WORKER_WAIT_S:g} s (start one: dask worker {self.address})") from None
        self.fingerprint = source_fingerprint()
        theirs = self.client.run(_worker_fingerprint)   # every worker now: {address: fingerprint}
        wrong = {w: fp for w, fp in theirs.items() if fp != self.fingerprint}
        if wrong:
            self.close()
            raise OptionError(f"--executor {spec}: {len(wrong)} of {len(theirs)} workers run other rig sources "
                              f"than this side ({self.fingerprint}): "
                              + ", ".join(f"{w} has {fp}" for w, fp in sorted(wrong.items()))
                              + "; install the same rig on every worker")

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def describe(self) -> str:
        info = self.client.scheduler_info(n_workers=-1)["workers"]
        threads = sum(w.get("nthreads", 1) for w in info.values())
        return f"Dask scheduler {self.address}: {len(info)} workers, {threads} threads"

    def close(self) -> None:
        self.client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def run_all(self, plan: Iterable[PlannedRun], columns: Callable[[dict], dict], *, progress: bool = True,
                wall_digits: int = 2, save_stdout: bool = False, t0: float | None = None) -> list[dict]:
        """Every run of ``plan`` as a Dask task, each run's folder brought back into ``planned.out``
        and read by :func:`result_row`; the progress line after each run. Rows in ``plan``'s order."""
        from distributed import as_completed
        plan = list(plan)
        t0 = time.monotonic() if t0 is None else t0
        futures = {}
        for i, p in enumerate(plan):
            fut = self.client.submit(run_on_worker, tuple(p.args), p.out.name, _scenario_text(tuple(p.args)),
                                     save_stdout, self.fingerprint, key=f"rig-up-{i:04d}-{p.out.name}-{os.getpid()}",
                                     pure=False, retries=RETRIES)
            futures[fut] = i
        rows: list[dict | None] = [None] * len(plan)
        done = errors = 0
        for fut in as_completed(futures, loop=self.client.loop):   # this client's, not a global default
            i = futures[fut]
            rows[i] = row = self._row(fut, plan[i], columns, wall_digits)
            done += 1
            errors += row["verdict"] == "error"
            if progress:
                print_progress(done, len(plan), errors, t0)
        return [r for r in rows if r is not None]

    def _row(self, fut, planned: PlannedRun, columns, wall_digits: int) -> dict:
        try:
            res = fut.result()
        except Exception as exc:   # KilledWorker after the scheduler's retries, SourceMismatch, ...
            reason = f"the Dask task failed: {type(exc).__name__}: {exc}"
            return result_row(Run(None, planned.out, "", reason), planned.key, columns, wall_digits)
        if res["archive"] is not None:
            _unpack(res["archive"], planned.out)
        if planned.out.is_dir():
            (planned.out / "executor.json").write_text(json.dumps(
                dict(executor="dask", scheduler=self.address, worker=res["worker"], host=res["host"],
                     worker_pid=res["pid"], worker_wall_s=round(res["wall_s"], 3)), indent=2) + "\n")
        run = Run(res["returncode"], planned.out, res["stdout"], res["stderr"], res["wall_s"])
        return result_row(run, planned.key, columns, wall_digits)


def open_executor(spec: str | None, jobs: int = 0) -> DaskExecutor | None:
    """None for ``local`` (or no ``--executor``): this machine's cores; a :class:`DaskExecutor`
    for ``dask://HOST:PORT``. :class:`OptionError` names what is wrong (``--jobs`` is the local
    executor's: a cluster runs as many runs at once as its workers have threads)."""
    if spec in (None, "", "local"):
        return None
    scheduler_address(spec)
    if jobs:
        raise OptionError(f"--jobs {jobs} is for local runs; with --executor {spec} the cluster runs as many at "
                          "once as its workers have threads (dask worker --nthreads N)")
    return DaskExecutor(spec)
