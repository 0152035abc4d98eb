"""runtime.fork_server: a warm interpreter forks runs of a module's main(argv) in the caller's
working directory and environment, output to the caller, exit codes as Popen gives them, several
at once, a timeout killing the run, and a clear error when the server refuses or is gone."""
from __future__ import annotations

import os
import signal
import subprocess
import threading

import pytest

from runtime.fork_server import ForkServer

MODULE = '''
import os, sys, time
def main(argv):
    print("cwd", os.getcwd(), "env", os.environ.get("FORK_SERVER_TEST"), "argv", *argv, "pid", os.getpid())
    print("on stderr", file=sys.stderr)
    if argv and argv[0] == "exit":
        return int(argv[1])
    if argv and argv[0] == "sleep":
        time.sleep(float(argv[1]))
    if argv and argv[0] == "kill-self":
        os.kill(os.getpid(), 9)
    return 0
'''


@pytest.fixture
def server(tmp_path):
    pkg = tmp_path / "srvpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "main.py").write_text(MODULE)
    env = dict(os.environ, PYTHONPATH=str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    srv, why = ForkServer.start(["srvpkg.main"], env=env)
    assert srv is not None, why
    yield srv
    srv.close()


def test_a_run_gets_the_callers_cwd_env_and_argv_and_its_output_comes_back(server, tmp_path):
    code, out, err = server.run("srvpkg.main", ["a", "b"], env=dict(os.environ, FORK_SERVER_TEST="seen"),
                                cwd=str(tmp_path))
    assert code == 0
    words = out.split()
    assert words[:7] == ["cwd", str(tmp_path), "env", "seen", "argv", "a", "b"]
    assert int(words[-1]) not in (os.getpid(), server.proc.pid)   # a child of the server
    assert err.strip() == "on stderr"


def test_exit_codes_and_a_signal_as_popen_says_them_and_runs_side_by_side(server):
    results = {}

    def one(n):
        results[n] = server.run("srvpkg.main", ["exit", str(n)])[0]

    threads = [threading.Thread(target=one, args=(n,)) for n in (0, 3, 5, 7)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == {0: 0, 3: 3, 5: 5, 7: 7}
    assert server.run("srvpkg.main", ["kill-self"])[0] == -signal.SIGKILL


def test_a_run_past_its_timeout_is_killed(server):
    with pytest.raises(subprocess.TimeoutExpired):
        server.run("srvpkg.main", ["sleep", "60"], timeout_s=0.5)
    assert server.run("srvpkg.main", [])[0] == 0   # the server goes on


def test_a_refused_request_and_a_server_that_is_gone_are_errors(server):
    with pytest.raises(OSError, match="refused the run: ModuleNotFoundError"):
        server.run("no_such_module_here", [])
    server.proc.kill()
    server.proc.wait()
    with pytest.raises(OSError):
        server.run("srvpkg.main", [])


def test_a_server_that_cannot_start_says_why(tmp_path):
    srv, why = ForkServer.start(["no_such_module_here"])
    assert srv is None and "ModuleNotFoundError" in why
