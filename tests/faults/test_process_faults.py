"""A rig process dies or hangs mid-run: the supervisor notices fast, stops the rest, says why, exit 2.

The fault is injected from outside, as a user or the OS would: SIGKILL or SIGSTOP to the process.
"""
from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

import pytest

from recorder.recovery import recover_messages, records_written
from mcap.reader import make_reader

pytestmark = pytest.mark.e2e


def _pid_of(out: Path, module: str) -> int | None:
    """The PID of the run's process of ``module``, from the run's table (RUN/processes.json: the
    supervisor forks its processes, so their command lines are its own)."""
    try:
        table = json.loads((out / "processes.json").read_text())["processes"]
    except (OSError, ValueError, KeyError):
        return None
    pids = [e["pid"] for e in table.values() if e.get("module") == module]
    return pids[0] if pids else None


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("victim, module, sig", [
    ("plant", "plant.main", signal.SIGKILL),
    ("world", "virtual_env.main", signal.SIGSTOP),
    ("ecu", "ecu.main", signal.SIGKILL),
])
def test_a_dead_or_stopped_process_ends_the_run_as_a_rig_error(tmp_path, rig, mode, victim, module, sig):
    out = tmp_path / f"{victim}_{sig.name}_{mode}"
    p = rig.start(out, "--scenario", "fars145", *(["--realtime"] if mode == "realtime" else []))
    rig.wait_running(p, out, min_bytes=200_000)
    pid = _pid_of(out, module)
    assert pid is not None
    t_fault_ns = time.monotonic_ns()
    os.kill(pid, sig)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 2, stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["verdict"] == "error"
    assert victim in s["reason"]
    if sig == signal.SIGKILL:
        assert "exited with code -9" in s["reason"]
    else:
        assert "stopped (SIGSTOP?)" in s["reason"]
        # the README's rule: past the first 10 lockstep ticks (or in real time) a process that
        # stops answering is given up on after 0.4 s of silence (HANG_TIMEOUT_S)
        m = re.search(r"did not acknowledge lockstep tick (\d+) within 0\.4 s|sent no heartbeat for 0\.[4-9] s",
                      s["reason"])
        assert m, s["reason"]
        assert mode == "realtime" or int(m.group(1)) >= 10, s["reason"]
    # CLOCK_MONOTONIC is shared by the processes: how long the supervisor took to notice. It is
    # a figure for the README, printed, never asserted (these VMs freeze processes at times).
    detect_s = (s["error_detected_monotonic_ns"] - t_fault_ns) / 1e9
    print(f"\n[faults] {mode}: {sig.name} of {victim} noticed after {detect_s * 1e3:.0f} ms")
    assert detect_s > 0
    assert rig.processes_of(out) == []
    with open(out / "run.mcap", "rb") as f:
        counts = make_reader(f).get_summary().statistics.channel_message_counts
    assert sum(counts.values()) == sum(s["recorder"]["per_topic"].values()) > 0


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_killed_recorder_leaves_a_recording_that_a_stream_reader_recovers(tmp_path, rig, mode):
    out = tmp_path / f"recorder_killed_{mode}"
    # lockstep: a run of 31 s simulated, so that it still runs when the recording has grown (fars145's
    # 12.9 s took 2 s of wall time at 6x and once ended first, in CI)
    scenario = "fars145" if mode == "realtime" else "highway2"
    p = rig.start(out, "--scenario", scenario, *(["--realtime"] if mode == "realtime" else []))
    rig.wait_running(p, out)
    deadline = time.monotonic() + 120
    while (records_written(out) or 0) < 2000:   # a few chunks on the disk, counted
        assert p.poll() is None and time.monotonic() < deadline, "the recording did not grow"
        time.sleep(0.02)
    os.kill(_pid_of(out, "recorder.main"), signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 2
    s = json.loads((out / "summary.json").read_text())
    assert s["verdict"] == "error" and "recorder" in s["reason"]
    assert rig.processes_of(out) == []
    with open(out / "run.mcap", "rb") as f, pytest.raises(Exception):
        make_reader(f).get_summary().statistics  # no summary section: the file was never finished
    recovered, complete = recover_messages(out / "run.mcap")
    assert not complete
    written = records_written(out)
    rec = s["recording_recovery"]
    assert rec == {"complete": False, "written": written, "recovered": len(recovered),
                   "recovered_pct": round(100.0 * len(recovered) / written, 2)}
    assert f"recovers {len(recovered)} of {written} records" in s["reason"]
    print(f"\n[faults] {mode}: recorder kill -9: {len(recovered)} of {written} records written "
          f"recovered ({rec['recovered_pct']} %), lost {written - len(recovered)}")
    # every record counted as written is recovered: the count follows each chunk onto the disk (a
    # kill between the two leaves one chunk more than counted); the open chunk, at most the last
    # 2 s of records, is what a kill loses
    assert written >= 2000 and len(recovered) >= written
    assert {t for t, _, _ in recovered} >= {"/can/SteeringCommand", "/udp/EgoState", "/telemetry/world"}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_no_rig_process_outlives_a_killed_supervisor(tmp_path, rig, sig):
    out = tmp_path / f"supervisor_{sig.name}"
    p = rig.start(out, "--scenario", "fars145", "--realtime")
    rig.wait_running(p, out)
    p.send_signal(sig)
    p.communicate(timeout=60)
    deadline = time.monotonic() + 10
    while rig.processes_of(out) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert rig.processes_of(out) == []
    if sig == signal.SIGTERM:  # a graceful stop: a verdict of "error" and a finished recording
        s = json.loads((out / "summary.json").read_text())
        assert s["verdict"] == "error" and "interrupted" in s["reason"]
