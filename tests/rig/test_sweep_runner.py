"""rig.runner, the one runner of `rig up` behind sweep, catalogue and the tests' fixtures (no real runs:
a stand-in `rig up` writes the files)."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from rig import runner
from rig.runner import PlannedRun, Run, result_row, run_all, run_up

COLUMNS = lambda s: {"verdict": s["verdict"], "reason": s["reason"], "sim_time_s": s["sim_time_s"]}


def _run(tmp_path, summary=None, returncode=0, stderr="", text=None) -> Run:
    out = tmp_path / "run"
    out.mkdir()
    if summary is not None:
        (out / "summary.json").write_text(json.dumps(summary))
    if text is not None:
        (out / "summary.json").write_text(text)
    return Run(returncode, out, "", stderr, 12.3456)


def test_up_command_is_rig_up_with_the_run_folder(tmp_path):
    cmd = runner.up_command(tmp_path / "r", "--scenario", "fars145")
    assert cmd[:len(runner.rig_command())] == runner.rig_command()
    assert cmd[len(runner.rig_command()):] == ["up", "--out", str(tmp_path / "r"), "--scenario", "fars145"]


def test_a_row_is_the_key_the_exit_code_the_wall_time_and_the_summary_columns(tmp_path):
    run = _run(tmp_path, {"verdict": "pass", "reason": "ok", "sim_time_s": 15.0})
    row = result_row(run, {"index": 3, "lateral": "pid"}, COLUMNS, wall_digits=2)
    assert row == {"index": 3, "lateral": "pid", "exit_code": 0, "run_dir": str(run.out), "wall_s": 12.35,
                   "verdict": "pass", "reason": "ok", "sim_time_s": 15.0}
    assert list(row) == ["index", "lateral", "exit_code", "run_dir", "wall_s", "verdict", "reason", "sim_time_s"]
    assert result_row(run, {}, COLUMNS, wall_digits=1)["wall_s"] == 12.3


@pytest.mark.parametrize("kw, reason", [
    ({"returncode": 2, "stderr": "rig: --delay 'x': expected LINK=VALUE\n"},
     "no summary.json (rig up exited with code 2): rig: --delay 'x': expected LINK=VALUE"),
    ({"returncode": -9}, "no summary.json (rig up exited with code -9)"),
    ({"returncode": 2, "text": "{not json"}, "summary.json is not JSON"),
    ({"returncode": 0, "summary": {"verdict": "pass"}}, "summary.json lacks 'reason' (rig up exited with code 0)"),
    ({"returncode": None, "stderr": "rig up did not start: [Errno 2] No such file"},
     "rig up did not start: [Errno 2] No such file"),
])
def test_a_run_without_a_usable_summary_is_an_error_row(tmp_path, kw, reason):
    row = result_row(_run(tmp_path, **kw), {"scenario": "a", "safety": True}, COLUMNS)
    assert row["verdict"] == "error" and row["reason"].startswith(reason), row
    assert row["exit_code"] == kw["returncode"] and row["scenario"] == "a"


def test_a_rig_that_cannot_be_started_gives_a_run_not_an_exception(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "rig_command", lambda: [str(tmp_path / "no_such_rig")])
    run = run_up(tmp_path / "r", "--scenario", "fars145")
    assert run.returncode is None and run.stderr.startswith("rig up did not start: ")
    row = result_row(run, {}, COLUMNS)
    assert row["verdict"] == "error" and "did not start" in row["reason"]


FAKE_RIG = """
import json, sys, time
args = sys.argv[2:]
out = args[args.index("--out") + 1]
import pathlib; p = pathlib.Path(out); p.mkdir(parents=True)
print("stdout of", out)
if "--fail" in args:
    print("rig: it went wrong", file=sys.stderr); sys.exit(2)
(p / "summary.json").write_text(json.dumps({"verdict": "pass", "reason": " ".join(args), "sim_time_s": 1.0}))
"""


@pytest.mark.parametrize("start", ["exec", "fork"])
def test_run_all_keeps_the_order_of_the_plan_and_prints_the_progress(tmp_path, monkeypatch, capsys, start):
    """Each run exec'd (``VVE_RIG_FORK=0``) or forked from the campaign's fork server
    (runtime.fork_server, which runs ``runner.RIG_MODULE``'s main), with the same rows."""
    fake = tmp_path / "fake_rig.py"
    fake.write_text(FAKE_RIG)
    monkeypatch.setattr(runner, "rig_command", lambda: [sys.executable, str(fake)])
    if start == "exec":
        monkeypatch.setenv("VVE_RIG_FORK", "0")
    else:   # the same script as a module the server imports
        (tmp_path / "fake_rig_module.py").write_text("def main(argv):\n    import sys, pathlib\n    sys.argv = ['rig', *argv]\n"
                                                     "    pathlib.Path(argv[2] + '.forked').touch()\n"
                                                     + "\n".join("    " + line for line in FAKE_RIG.splitlines()) + "\n")
        monkeypatch.setenv("PYTHONPATH", str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        monkeypatch.setattr(runner, "RIG_MODULE", "fake_rig_module")
        started = []
        real_start = runner.ForkServer.start
        monkeypatch.setattr(runner.ForkServer, "start", lambda m: started.append(m) or real_start(m))
    plan = [PlannedRun(tmp_path / f"run{i}", ("--x", str(i), *(["--fail"] if i == 2 else [])), {"index": i})
            for i in range(5)]
    rows = run_all(plan, COLUMNS, jobs=3, progress=True, save_stdout=True)
    assert [r["index"] for r in rows] == [0, 1, 2, 3, 4]
    assert [r["verdict"] for r in rows] == ["pass", "pass", "error", "pass", "pass"]
    assert rows[1]["reason"] == "--out " + str(tmp_path / "run1") + " --x 1"
    assert rows[2]["reason"] == "no summary.json (rig up exited with code 2): rig: it went wrong"
    assert (tmp_path / "run3" / "rig_up.stdout.txt").read_text() == f"stdout of {tmp_path / 'run3'}\n"
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 5 and lines[-1].startswith("[" + "#" * 30 + "] 5/5 runs, 1 errors,")
    assert Path(rows[0]["run_dir"]) == tmp_path / "run0"
    if start == "fork":
        assert started and started[0][0] == "fake_rig_module"
        assert all((tmp_path / f"run{i}.forked").exists() for i in range(5))   # the module ran, not the script
