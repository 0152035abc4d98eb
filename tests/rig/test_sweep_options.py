"""`rig sweep` and `rig catalogue` check every option and the scenario files before any run: a
mistake is exit 2 and one message naming the option, and no run (nor the output folder) is made."""
from __future__ import annotations

import pytest

from rig import cli

LINKS = "ecu-plant, plant-ecu, ecu-world, world-ecu, gnss-ecu, gnss-world"


def _main(capsys, *argv: str) -> tuple[int, str]:
    rc = cli.main(list(argv))
    return rc, capsys.readouterr().err.strip()


@pytest.fixture
def no_runs(monkeypatch):
    """Fails the test if a rig up would be started."""
    def refuse(*args, **kwargs):
        raise AssertionError("a rig up was started before the options were checked")
    monkeypatch.setattr("rig.runner.run_up", refuse)


@pytest.mark.parametrize("args, message", [
    (["--delay", "ecu-plnt=0,0.1"], f"rig sweep: --delay: unknown link 'ecu-plnt' (links: {LINKS})"),
    (["--loss", "ecu-wrld=0,0.1"], f"rig sweep: --loss: unknown link 'ecu-wrld' (links: {LINKS})"),
    (["--delay", "ecu-plant=0,-0.1"], "rig sweep: --delay 'ecu-plant=-0.1': delay_s must be"),
    (["--loss", "ecu-plant=0,1.5"], "rig sweep: --loss 'ecu-plant=1.5': loss_prob must be"),
    (["--delay", "ecu-plant=0,fast"], "rig sweep: --delay 'ecu-plant=0,fast': 'fast' is not a number"),
    (["--delay", "ecu-plant=0", "--delay", "ecu-plant=0.1"], "rig sweep: --delay: link ecu-plant is given twice"),
    (["--lateral", "pid,nosuch"], "rig sweep: --lateral: unknown controller 'nosuch' (known: cdob_pid, pid, "
                                  "pure_pursuit)"),
    (["--up-arg=--lateral=nosuch"], "rig sweep: --lateral: unknown controller 'nosuch'"),
    (["--up-arg=--jitter=ecu-plnt=normal:0.01"], "rig sweep: --up-arg: --jitter 'ecu-plnt=normal:0.01': unknown "
                                                 "link 'ecu-plnt'"),
    (["--delay", "ecu-plant=0", "--up-arg=--delay=ecu-plant=0.2"],
     "rig sweep: --delay 'ecu-plant=0': --delay for link ecu-plant is given twice (an axis with --up-arg)"),
    (["--up-arg=--out=elsewhere"], "rig sweep: --up-arg: --out is the sweep's own"),
    (["--delay", "ecu-plant=0,0.1", "--lateral", "pid,cdob_pid", "--check", "delay-tolerance"],
     "rig sweep: --check delay-tolerance: the grid lacks runs for [('pid', 0.3)"),
    (["--jobs", "-1"], "rig sweep: --jobs: -1"),
])
def test_a_bad_sweep_option_is_named_before_any_run(tmp_path, capsys, no_runs, args, message):
    out = tmp_path / "sweep"
    rc, err = _main(capsys, "sweep", "--scenario", "lane_change", "--out", str(out), "--quiet", *args)
    assert rc == 2
    assert err.startswith(message), err
    assert len(err.splitlines()) == 1, err
    assert not out.exists()


def test_an_unknown_sweep_scenario_is_named(tmp_path, capsys, no_runs):
    out = tmp_path / "sweep"
    rc, err = _main(capsys, "sweep", "--scenario", "nosuch", "--delay", "ecu-plant=0", "--out", str(out))
    assert rc == 2
    assert err.startswith("rig sweep: --scenario: no scenario named 'nosuch' (known: ") and "lane_change" in err
    assert not out.exists()


def test_a_controller_the_scenario_file_names_is_checked(tmp_path, capsys, no_runs):
    from runtime.scenario import SCENARIO_DIR
    text = (SCENARIO_DIR / "lane_change.toml").read_text()
    assert '\nlateral = "pure_pursuit"' in text
    scenario = tmp_path / "bad.toml"
    scenario.write_text(text.replace('\nlateral = "pure_pursuit"', '\nlateral = "x_pure_pursuit"'))
    out = tmp_path / "sweep"
    rc, err = _main(capsys, "sweep", "--scenario", str(scenario), "--out", str(out))
    assert rc == 2
    assert err.startswith(f"rig sweep: --scenario: {scenario}: ecu.lateral: unknown controller 'x_"), err
    assert not out.exists()
    # a --lateral axis replaces the file's controller in every run: then the file's is not used
    rc, err = _main(capsys, "sweep", "--scenario", str(scenario), "--lateral", "nosuch", "--out", str(out))
    assert err.startswith("rig sweep: --lateral: unknown controller 'nosuch'"), err


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys, no_runs):
    out = tmp_path / "taken"
    out.write_text("")
    rc, err = _main(capsys, "sweep", "--scenario", "lane_change", "--out", str(out))
    assert rc == 2 and err == f"rig sweep: --out {out}: exists and is not a folder"


def test_an_earlier_sweep_is_refused_unless_replaced_and_other_files_always(tmp_path, capsys, no_runs):
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "results.json").write_text("[]")
    rc, err = _main(capsys, "sweep", "--scenario", "lane_change", "--out", str(earlier))
    assert rc == 2 and "holds an earlier sweep; add --replace" in err, err
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    rc, err = _main(capsys, "catalogue", "--out", str(mine), "--replace")
    assert rc == 2 and "is not empty and is not an earlier catalogue" in err, err
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


@pytest.mark.parametrize("scenarios, message", [
    ("nosuch", "rig catalogue: --scenarios: no scenario named 'nosuch' (known: "),
    ("fars145,nosuch", "rig catalogue: --scenarios: no scenario named 'nosuch' (known: "),
    ("fars145,fars145", "rig catalogue: --scenarios: 'fars145' is given twice"),
])
def test_a_bad_catalogue_option_is_named_before_any_run(tmp_path, capsys, no_runs, scenarios, message):
    out = tmp_path / "cat"
    rc, err = _main(capsys, "catalogue", "--scenarios", scenarios, "--out", str(out), "--quiet")
    assert rc == 2
    assert err.startswith(message), err
    assert len(err.splitlines()) == 1, err
    assert not out.exists()


def test_the_real_command_says_the_same(tmp_path, rig):
    """The installed ``rig sweep``, as a user types it (one subprocess, no rig up)."""
    import subprocess
    out = tmp_path / "sweep"
    p = subprocess.run([*rig.command(), "sweep", "--scenario", "lane_change", "--delay", "ecu-plnt=0,0.1",
                        "--out", str(out)], capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert p.returncode == 2
    assert p.stderr.strip() == f"rig sweep: --delay: unknown link 'ecu-plnt' (links: {LINKS})"
    assert not out.exists()
