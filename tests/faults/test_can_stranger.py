"""A stranger on the CAN bus (issue 19): during a real-time fars145 run, an outside python-can client
joins the rig's loopback bus, replays a SteeringCommand frame it has just seen 50 times, then sends
50 frames of FFs on the same id. The summary names the stranger with its counts, the verdict says
what happened (an error: the plant acted on commands that were not the ECU's), and no count is
negative."""
from __future__ import annotations

import json
import os
import time

import can
import pytest

from transport.can_codec import VehicleCanCodec

pytestmark = pytest.mark.e2e


def test_a_stranger_replaying_and_forging_steering_commands_is_named_and_fails_the_run(tmp_path, rig):
    out = tmp_path / "run"
    p = rig.start(out, "--scenario", "fars145", "--realtime")
    try:
        rig.wait_running(p, out)
        port = int((out / "canbus.port").read_text())
        steering = VehicleCanCodec().database.get_message_by_name("SteeringCommand").frame_id
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
        try:
            seen = None
            deadline = time.monotonic() + 20
            while seen is None and time.monotonic() < deadline:
                msg = bus.recv(0.5)
                if msg is not None and msg.arbitration_id == steering:
                    seen = msg
            assert seen is not None, "no SteeringCommand seen on the bus"
            for _ in range(50):   # a replay: the same frame, counter and CRC
                bus.send(can.Message(arbitration_id=steering, data=seen.data, is_extended_id=False))
                time.sleep(0.01)
            for _ in range(50):   # a forgery: all ones
                bus.send(can.Message(arbitration_id=steering, data=b"\xff" * len(seen.data), is_extended_id=False))
                time.sleep(0.01)
        finally:
            bus.shutdown()
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 2, stdout[-2000:] + stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["verdict"] == "error"
    strangers = s["can_bus_members"]["strangers"]
    me = [st for st in strangers if st["pid"] == os.getpid()]
    assert len(me) == 1, strangers
    assert me[0]["frames_from"] == {f"{steering:x}": 100}
    assert f"a stranger on the CAN bus, {me[0]['name']}, sent 100 frames (0x{steering:x} x100)" in s["reason"]
    assert "SteeringCommand frames that failed their E2E check" in s["reason"]
    assert sorted(s["can_bus_members"]["own"]) == ["ecu", "plant"]
    for kind, msgs in s["links"].items():   # nothing negative anywhere; the extra frames are counted as such
        for msg, c in msgs.items():
            assert all(v >= 0 for v in c.values() if isinstance(v, int)), (kind, msg, c)
    assert "STRANGER" in stdout and me[0]["name"] in stdout
    print(f"\n[can stranger] {me[0]['name']}: {me[0]['frames_from']}; reason: {s['reason'][:300]}")


@pytest.mark.parametrize("start", ["fork", "exec"])
def test_a_run_with_a_relative_out_folder_knows_all_its_own_processes(tmp_path, rig, start):
    """The catalogue in CI once named the run's own plant a stranger: the run's folder was relative
    (``--out ci-artifacts/...``), the processes got a relative --config, and the bus server resolved
    it against the plant's working directory at that moment, which was the FMU's binaries folder
    (fmpy changes into it while it loads the model). The supervisor now passes an absolute --config.
    Forked processes (runtime.fork_start) have the supervisor's command line and are known by the
    run's table of processes instead; exec'd ones (``VVE_RIG_FORK=0``) by their command line."""
    import subprocess
    env = dict(os.environ, VVE_RIG_FORK="1" if start == "fork" else "0")
    p = subprocess.run([*rig.command(), "up", "--out", "rel/run", "--scenario", "fars145", "--quiet"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL, env=env)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    run = tmp_path / "rel" / "run"
    members = json.loads((run / "canbus.json").read_text())
    config = os.path.realpath(run / "config.json")
    assert {c["name"] for c in members["clients"]} == {"ecu", "plant"} and not members["strangers"]
    assert all(c["own"] and c["config"] == config for c in members["clients"])
    assert json.loads((run / "summary.json").read_text())["verdict"] == "pass"
    table = json.loads((run / "processes.json").read_text())["processes"]
    assert {e["start"] for e in table.values()} == {start}, table
    for c in members["clients"]:
        assert table[c["name"]]["pid"] == c["pid"]
        if start == "exec":   # each was started with the absolute path
            assert f"--config {config}" in c["cmdline"], c["cmdline"]
        else:
            assert "forked by the supervisor" in c["identified_by"] and c["module"] == table[c["name"]]["module"]
