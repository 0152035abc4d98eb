"""A warm interpreter that forks runs of a command, for campaigns of many runs (``rig catalogue``,
``rig sweep``).

Each ``rig up`` of a campaign started with exec spends about 0.5 s of CPU on the interpreter and
its imports before it does anything, the same every time. The campaign instead starts one server
(``python -m runtime.fork_server --socket PATH MODULE...``), which imports the modules once and,
for each request, forks a child that runs ``MODULE.main(argv)`` (``runtime.fork_start``) in the
caller's working directory and environment, with stdout and stderr to files the caller passes. The
child of a ``rig up`` then forks the run's own processes from itself in turn.

The server is one thread (a fork keeps only the forking thread); it dies with its starter, and
its children with it (``PR_SET_PDEATHSIG``). It ignores SIGINT: a terminal's Ctrl-C reaches the
runs themselves, which share the campaign's process group as exec'd ones did. Requests and replies
are JSON messages on a Unix SOCK_SEQPACKET socket, the files passed as SCM_RIGHTS: ``{"module",
"argv", "cwd", "env"}`` in, ``{"pid"}`` then ``{"exit"}`` (the code, negative for a signal, as
:class:`subprocess.Popen` says it) out.

:class:`ForkServer` is the caller's side; ``ForkServer.start(modules)`` returns None with the
reason when no server could be had (then the caller execs as before).
"""
from __future__ import annotations

import argparse
import array
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

READY_TIMEOUT_S = 60.0
MAX_REQUEST = 1 << 20


def _send(conn: socket.socket, obj: dict, fds=()) -> None:
    data = json.dumps(obj).encode()
    if fds:
        conn.sendmsg([data], [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", fds))])
    else:
        conn.sendall(data)


def _recv_request(conn: socket.socket) -> tuple[dict, list[int]]:
    fds = array.array("i")
    data, ancdata, _flags, _addr = conn.recvmsg(MAX_REQUEST, socket.CMSG_SPACE(2 * fds.itemsize))
    for level, kind, cdata in ancdata:
        if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
            fds.frombytes(cdata[: len(cdata) - (len(cdata) % fds.itemsize)])
    return json.loads(data), list(fds)


# ---------------------------------------------------------------------------- the server

def serve(sock_path: str, modules: list[str]) -> int:
    from runtime.child_process import die_with_parent
    from runtime.fork_start import fork_main, one_blas_thread, preload
    die_with_parent()
    one_blas_thread()
    preload(modules)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(sock_path)
    listener.listen(64)
    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ)
    running: dict[int, socket.socket] = {}
    print("ready", flush=True)
    while not stopping:
        for _key, _ev in sel.select(timeout=0.02):
            conn, _ = listener.accept()
            try:
                req, fds = _recv_request(conn)
                if len(fds) != 2:
                    raise ValueError(f"a request needs 2 files (stdout, stderr), got {len(fds)}")
                pid = fork_main(req["module"], list(req["argv"]), stdout_fd=fds[0], stderr_fd=fds[1],
                                env=dict(req["env"]), cwd=req["cwd"], new_session=False,
                                close_fds=[listener.fileno(), conn.fileno(), sel.fileno(),
                                           *(c.fileno() for c in running.values())])
                for fd in fds:
                    os.close(fd)
                _send(conn, {"pid": pid})
                running[pid] = conn
            except Exception as exc:  # noqa: BLE001 - a bad request must not end the server
                try:
                    _send(conn, {"error": f"{type(exc).__name__}: {exc}"})
                except OSError:
                    pass
                conn.close()
        while running:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            conn = running.pop(pid, None)
            if conn is not None:
                try:
                    _send(conn, {"exit": os.waitstatus_to_exitcode(status)})
                except OSError:
                    pass   # the caller went away
                conn.close()
    listener.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m runtime.fork_server")
    ap.add_argument("--socket", required=True, help="the Unix socket to listen on")
    ap.add_argument("modules", nargs="+", help="modules to import before the first fork")
    args = ap.parse_args(argv)
    return serve(args.socket, args.modules)


# ---------------------------------------------------------------------------- the caller's side

class ForkServer:
    """A running fork server; :meth:`run` is thread-safe (one connection per run)."""

    def __init__(self, proc: subprocess.Popen, sock_path: str, folder: tempfile.TemporaryDirectory):
        self.proc, self.sock_path, self._folder = proc, sock_path, folder

    @classmethod
    def start(cls, modules: list[str], env: dict[str, str] | None = None) -> tuple["ForkServer | None", str | None]:
        """A server with ``modules`` imported, or (None, why not)."""
        from runtime.child_process import die_with_parent
        if not hasattr(socket, "AF_UNIX") or not hasattr(os, "fork"):
            return None, "no Unix sockets or fork here"
        folder = tempfile.TemporaryDirectory(prefix="rig-fork-server-")
        path = os.path.join(folder.name, "socket")
        root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ if env is None else env)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        err = tempfile.TemporaryFile()   # read only should it fail to start: a pipe could fill up
        proc = subprocess.Popen([sys.executable, "-m", "runtime.fork_server", "--socket", path, *modules],
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err,
                                env=env, preexec_fn=die_with_parent)
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        ready = bool(sel.select(timeout=READY_TIMEOUT_S)) and proc.stdout.readline().strip() == b"ready"
        sel.close()
        if not ready:
            proc.kill()
            proc.wait()
            err.seek(0)
            last = (err.read().decode(errors="replace").strip().splitlines() or ["no output"])[-1]
            err.close()
            proc.stdout.close()
            folder.cleanup()
            return None, f"the fork server did not start ({last})"
        err.close()
        return cls(proc, path, folder), None

    def run(self, module: str, argv: list[str], timeout_s: float | None = None,
            env: dict[str, str] | None = None, cwd: str | None = None) -> tuple[int, str, str]:
        """Run ``MODULE.main(argv)`` in a child of the server to its end: (exit code, stdout,
        stderr). :class:`subprocess.TimeoutExpired` after ``timeout_s`` (the child is killed);
        :class:`OSError` when the server is gone."""
        with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err, \
                socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as conn:
            conn.connect(self.sock_path)
            _send(conn, {"module": module, "argv": list(argv), "cwd": cwd or os.getcwd(),
                         "env": dict(os.environ if env is None else env)}, fds=[out.fileno(), err.fileno()])
            reply = json.loads(conn.recv(MAX_REQUEST) or b"{}")
            if "pid" not in reply:
                raise OSError(f"the fork server refused the run: {reply.get('error', 'no reply')}")
            pid = reply["pid"]
            conn.settimeout(timeout_s)
            try:
                data = conn.recv(MAX_REQUEST)
            except socket.timeout:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                conn.settimeout(30)
                conn.recv(MAX_REQUEST)
                raise subprocess.TimeoutExpired([module, *argv], timeout_s) from None
            if not data:
                raise OSError("the fork server ended before the run did")
            code = int(json.loads(data)["exit"])
            out.seek(0)
            err.seek(0)
            return code, out.read().decode(errors="replace"), err.read().decode(errors="replace")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        self._folder.cleanup()

    def __enter__(self) -> "ForkServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":
    sys.exit(main())
