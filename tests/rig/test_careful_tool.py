"""A careful tool (README, "Install, test, run"): runs are never overwritten, bad options and files
fail before any work starts and leave nothing behind, errors name the option, and the command line
behaves as a Unix user expects. Each test is one stumble a new user had."""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from rig.cli import build_parser
from runtime.errors import RigError
from runtime.output_dir import OutputError, check_output_dir, check_output_file, make_output_dir
from virtual_env.trace_segment import load_trace

ROOT = Path(__file__).resolve().parents[2]


def _rig(rig, *args, cwd=None, timeout=300):
    return subprocess.run([*rig.command(), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, stdin=subprocess.DEVNULL)


def _earlier_run(folder: Path) -> None:
    """A folder as an earlier `rig up` left it, with the report `rig report` added."""
    (folder / "report").mkdir(parents=True)
    (folder / "report" / "index.html").write_text("<html>old report</html>")
    (folder / "config.json").write_text("{}")
    (folder / "summary.json").write_text('{"verdict": "pass"}')
    (folder / "run.mcap").write_bytes(b"old recording")


# --- run folders are never overwritten ----------------------------------------------------------

def test_an_earlier_run_folder_is_refused_and_left_as_it_was(tmp_path, rig):
    run = tmp_path / "run"
    _earlier_run(run)
    p = _rig(rig, "up", "--scenario", "fars145", "--out", str(run), "--quiet")
    assert p.returncode == 2
    assert "--out" in p.stderr and "earlier run" in p.stderr and "--replace" in p.stderr
    assert (run / "run.mcap").read_bytes() == b"old recording"
    assert sorted(x.name for x in run.iterdir()) == ["config.json", "report", "run.mcap", "summary.json"]


def test_a_folder_with_the_users_own_files_is_refused_even_with_replace(tmp_path, rig):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my notes")
    for extra in ([], ["--replace"]):
        p = _rig(rig, "up", "--scenario", "fars145", "--out", str(mine), "--quiet", *extra)
        assert p.returncode == 2 and "not empty" in p.stderr and "notes.txt" in p.stderr, p.stderr
    assert sorted(x.name for x in mine.iterdir()) == ["notes.txt"]


def test_replace_removes_the_earlier_run_instead_of_mixing_it_in(tmp_path):
    run = tmp_path / "run"
    _earlier_run(run)
    with pytest.raises(OutputError):
        make_output_dir(run, "run")
    make_output_dir(run, "run", replace=True)
    assert list(run.iterdir()) == []   # the old report/ is gone, not left beside the new data


@pytest.mark.e2e
def test_a_replaced_run_holds_only_the_new_run(tmp_path, rig):
    run = tmp_path / "run"
    _earlier_run(run)
    p = _rig(rig, "up", "--scenario", "fars145", "--out", str(run), "--quiet", "--replace", timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert not (run / "report").exists()
    assert json.loads((run / "summary.json").read_text())["verdict"] == "pass"


def test_outputs_never_go_over_tracked_files(tmp_path):
    shipped = ROOT / "ecu" / "policies" / "lane3"
    with pytest.raises(OutputError, match="tracked by git"):
        check_output_file(shipped / "eval_cbf.json", replace=True)
    with pytest.raises(OutputError, match="tracked by git"):
        check_output_dir(shipped, "training run", replace=True)
    check_output_file(tmp_path / "eval_cbf.json")   # a new file elsewhere is fine


def test_rig_eval_writes_under_runs_not_beside_the_shipped_weights(tmp_path, rig):
    # lane2: one episode takes seconds (the grid's, driven through its CLF-CBF-QP, minutes)
    weights = ROOT / "ecu" / "policies" / "lane2" / "policy.npz"
    beside = weights.parent / "eval_cbf.json"
    before = beside.read_bytes() if beside.exists() else None
    p = _rig(rig, "eval", "lane2", "--weights", str(weights), "--episodes", "1", "--quiet", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    written = list((tmp_path / "runs").glob("eval-lane2-*/eval_cbf.json"))
    assert len(written) == 1 and f"results: runs/{written[0].parent.name}/eval_cbf.json" in p.stdout
    assert (beside.read_bytes() if beside.exists() else None) == before
    p = _rig(rig, "eval", "lane2", "--weights", str(weights), "--episodes", "1", "--out", str(beside), cwd=tmp_path)
    assert p.returncode == 2 and "tracked by git" in p.stderr


# --- fail before the work starts, leave nothing behind ------------------------------------------

@pytest.mark.parametrize("trace", ["no_such_trace.nmea", "README.md"])
def test_a_run_that_fails_at_set_up_leaves_no_run_folder(tmp_path, rig, trace):
    path = ROOT / trace
    p = _rig(rig, "up", "--scenario", "fars145", "--vve", "--trace", str(path), "--quiet", cwd=tmp_path)
    assert p.returncode == 2 and "GNSS trace" in p.stderr, p.stderr
    assert not (tmp_path / "runs").exists()
    p = _rig(rig, "up", "--scenario", "fars145", "--vve", "--trace", str(path), "--out", str(tmp_path / "r"))
    assert p.returncode == 2 and not (tmp_path / "r").exists()


def test_a_bad_lateral_option_is_named_as_the_option(tmp_path, rig):
    p = _rig(rig, "up", "--scenario", "fars145", "--lateral", "nosuch", "--out", str(tmp_path / "r"))
    assert p.returncode == 2
    assert "--lateral: unknown lateral controller 'nosuch'" in p.stderr and "cdob_pid" in p.stderr
    assert "fars145.toml" not in p.stderr
    assert not (tmp_path / "r").exists()


def test_rig_eval_of_a_file_that_is_no_policy_says_so(rig):
    p = _rig(rig, "eval", "grid", "--weights", str(ROOT / "README.md"))
    assert p.returncode == 2 and "not a policy file" in p.stderr
    assert "pickle" not in p.stderr


def test_a_trace_reader_rejection_is_in_words_not_a_repr():
    with pytest.raises(RigError) as exc:
        load_trace(ROOT / "README.md")
    assert "ReadStats(" not in str(exc.value) and re.search(r"\d+ lines, 0 fixes", str(exc.value))


# --- the command line as a Unix user expects ----------------------------------------------------

def test_rig_version(rig):
    p = _rig(rig, "--version")
    assert p.returncode == 0 and re.fullmatch(r"rig \d+\.\d+\.\d+\S*\n", p.stdout)


def test_every_option_has_help_text():
    missing = []

    def walk(parser: argparse.ArgumentParser, prefix: str) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, f"{prefix} {name}")
            elif not action.help and action.dest != "help":
                missing.append(f"{prefix} {'/'.join(action.option_strings) or action.dest}")
    walk(build_parser(), "rig")
    assert not missing, f"options without help: {missing}"


def test_rig_scenarios_can_be_piped_into_head(rig):
    cmd = " ".join(rig.command()) + " scenarios | head -3"
    p = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True, timeout=120)
    assert len(p.stdout.splitlines()) == 3
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr


def test_the_readme_names_only_scenarios_that_exist(rig):
    listed = {line.split()[0] for line in _rig(rig, "scenarios").stdout.splitlines() if line.strip()}
    readme = (ROOT / "README.md").read_text()
    named = set(re.findall(r"--scenario\s+([A-Za-z0-9_]+)", readme))
    assert named and named <= listed, f"README names {sorted(named - listed)}, which rig scenarios does not list"
    assert not re.search(r"`rig scenarios` lists (the )?(four|\d+) scenario", readme)


# --- the summary tells the truth ----------------------------------------------------------------

@pytest.mark.e2e
def test_the_collision_reason_is_in_human_numbers(fars145_unsafe):
    reason = fars145_unsafe.summary["reason"]
    assert re.fullmatch(r"collision with VRU 1 \(bicyclist\) at t=\d+\.\d\d s", reason), reason


@pytest.mark.e2e
def test_real_time_progress_moves_when_piped(tmp_path, rig):
    p = _rig(rig, "up", "--scenario", "fars145", "--realtime", "--out", str(tmp_path / "rt"), timeout=600)
    assert p.returncode in (0, 1), p.stderr[-2000:]
    times = [float(t) for t in re.findall(r"^t=\s*([\d.]+) s", p.stderr, re.M)]
    assert len(times) >= 3 and times == sorted(times) and times[-1] > 10.0, p.stderr[-2000:]


@pytest.mark.e2e
def test_real_time_progress_redraws_often_on_a_terminal(tmp_path, rig):
    """On a terminal the progress line is redrawn in place (\\r) several times a second, not only
    when a sampled frame happened to be a multiple of ten (about 8 redraws in 13 s before)."""
    import pty
    master, slave = pty.openpty()
    try:
        p = subprocess.Popen([*rig.command(), "up", "--scenario", "fars145", "--realtime",
                              "--out", str(tmp_path / "rt")], stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:   # EIO: the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        p.wait(timeout=600)
    finally:
        os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    redraws = re.findall(r"\rt=\s*([\d.]+) s", text)
    print(f"\n[progress] {len(redraws)} redraws on a terminal in a 12.9 s real-time run")
    assert p.returncode in (0, 1), text[-2000:]
    assert len(redraws) >= 20 and float(redraws[-1]) > 12.0, text[-2000:]
