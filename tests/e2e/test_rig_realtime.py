"""`rig up --realtime`: the same processes paced by the wall clock. Deadlines are counted, never asserted."""
from __future__ import annotations

import os

import pytest

pytestmark = pytest.mark.e2e


def test_realtime_run_completes_counts_deadlines_and_loses_nothing(runs_dir, rig):
    run = rig.up(runs_dir / "fars145_realtime", "--scenario", "fars145", "--realtime", "--quiet")
    assert run.returncode in (0, 1), f"rig error:\n{run.stderr[-3000:]}"
    s = run.summary
    assert s["time_mode"] == "realtime"
    # wall-clock paced: the real-time factor is about 1 (loosely: these VMs freeze at times)
    assert 0.5 < s["realtime_factor"] < 1.5
    for proc in ("plant", "ecu", "world"):
        clock = s["clocks"][proc]
        assert clock["frames"] > 500
        assert clock["deadline_miss_rate"] == pytest.approx(
            clock["deadline_misses"] / (clock["frames"] + clock["deadline_misses"]))
    for kind in ("can", "udp"):
        for name, c in s["links"][kind].items():
            assert c["sent"] > 0 and c["received"] == c["sent"], (name, c)
    assert "deadline misses:" in run.stdout
    # the logger yields a core to the processes with deadlines (recorder.main.REALTIME_NICE)
    assert s["recorder"]["nice"] == min(19, os.nice(0) + 10) and s["recorder"]["missing"] == {}
    # the loops with deadlines at SCHED_FIFO where the kernel lets them (runtime.realtime_priority),
    # else the summary says why; the same for all four
    sched = s["scheduling"]
    assert set(sched) == {"plant", "ecu", "world", "canbus"}, sched
    assert len(set(sched.values())) == 1, sched
    assert sched["ecu"] == "SCHED_FIFO 10" or sched["ecu"].startswith("normal (SCHED_OTHER): the kernel refused")
    assert f"scheduling: canbus {sched['canbus']}" in run.stdout


def test_impairment_acts_in_real_time_too(runs_dir, rig):
    run = rig.up(runs_dir / "lane_change_rt_impaired", "--scenario", "lane_change", "--realtime", "--quiet",
                 "--lateral", "cdob_pid", "--delay", "ecu-plant=0.3", "--loss", "ecu-plant=0.1")
    assert run.returncode in (0, 1), f"rig error:\n{run.stderr[-3000:]}"
    s = run.summary
    imp = s["impairment"]["ecu-plant"]
    assert 0.05 < imp["dropped"] / imp["submitted"] < 0.15
    # 0.3 s of delay at 100 Hz keeps about 30 frames of each command in flight at the end (fewer
    # when the VM froze a process in those last 0.3 s: real time skips the frames it missed)
    assert 20 <= imp["pending_at_end"] <= 80
    assert imp["submitted"] - imp["dropped"] + imp["duplicated"] == imp["released"] + imp["pending_at_end"]
    for name, c in s["links"]["can"].items():
        assert c["received"] == c["sent"], (name, c)
