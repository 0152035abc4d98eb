"""Ctrl-C on `rig up`: everything stops, the verdict is "error", and the recording is kept."""
from __future__ import annotations

import json
import signal

import pytest
from mcap.reader import make_reader

pytestmark = pytest.mark.e2e


@pytest.mark.parametrize("mode", [["--realtime"], []], ids=["realtime", "lockstep"])
def test_sigint_stops_every_process_and_keeps_a_readable_recording(tmp_path, rig, mode):
    out = tmp_path / "interrupted"
    p = rig.start(out, "--scenario", "fars145", *mode)
    rig.wait_running(p, out)
    mcap = out / "run.mcap"
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 2, stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["verdict"] == "error" and "interrupted" in s["reason"]
    # the summary says how far the run got: simulated and wall time, never 0.00 s in 0.00 s
    assert s["sim_time_s"] > 0 and s["run_wall_time_s"] > 0 and s["realtime_factor"] is not None, s
    assert f"simulated {s['sim_time_s']:.2f} s in {s['run_wall_time_s']:.2f} s" in stdout
    assert rig.processes_of(out) == []
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    recorded = sum(summary.statistics.channel_message_counts.values())
    assert recorded == sum(s["recorder"]["per_topic"].values()) > 0
    assert not s["recorder"]["missing"]
