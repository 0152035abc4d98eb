"""`rig up --scenario fars145` end to end over the real links: exit codes, summary, recording."""
from __future__ import annotations

import json
from collections import defaultdict

import pytest
from mcap.reader import make_reader

from transport.can_codec import VehicleCanCodec
from transport.udp_codec import DATAGRAM_TYPES

pytestmark = pytest.mark.e2e


def _mcap(path):
    """Per topic: the list of decoded JSON messages, in log order; and the summary's statistics."""
    per_topic = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        channels = {c.id: c.topic for c in reader.get_summary().channels.values()}
        for schema, channel, message in reader.iter_messages():
            if channel.topic.startswith("/foxglove/"):   # Foxglove's own schemas, protobuf
                assert schema.encoding == "protobuf" and schema.name.startswith("foxglove.")
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            per_topic[channel.topic].append(json.loads(message.data))
    counts = {channels[cid]: n for cid, n in stats.channel_message_counts.items()}
    return per_topic, counts


def _explain(run) -> str:
    return f"exit {run.returncode}\nstdout:\n{run.stdout}\nstderr:\n{run.stderr[-3000:]}"


def test_fars145_with_the_safety_filter_passes(fars145_safe):
    run = fars145_safe
    assert run.returncode == 0, _explain(run)
    s = run.summary
    assert s["verdict"] == "pass"
    assert s["collision"] is False
    assert s["min_distance_m"] >= 2.0
    assert s["ego_finished"] is True
    assert s["ecu"]["safety_interventions"] > 0, "the filter should have had to act in FARS 145"
    assert "VERDICT: PASS" in run.stdout
    # start-up: from the rig up process's own start (interpreter included) to tick 0; a number, not a limit
    assert isinstance(s["startup_wall_time_s"], float) and 0 < s["startup_wall_time_s"] < 120
    # the run phase's CPU per frame, every process and the supervisor, all threads (from /proc)
    assert set(s["run_cpu_per_frame_ms"]) >= {"supervisor", "recorder", "plant", "ecu", "world"}   # + canbus without vcan0
    assert all(v >= 0 for v in s["run_cpu_per_frame_ms"].values()) and s["run_cpu_per_frame_ms"]["ecu"] > 0
    # lockstep has no deadlines: nothing asks for real-time priority (runtime.realtime_priority)
    assert {s["scheduling"][p] for p in ("plant", "ecu", "world")} == {"normal (SCHED_OTHER): lockstep"}
    assert s["scheduling"].get("canbus") in (None, "normal (SCHED_OTHER)")   # None on vcan0
    assert "scheduling:" not in run.stdout


def test_fars145_without_the_safety_filter_collides(fars145_unsafe):
    run = fars145_unsafe
    assert run.returncode == 1, _explain(run)
    s = run.summary
    assert s["verdict"] == "fail" and s["collision"] is True
    assert s["min_distance_m"] == 0.0
    assert s["ecu"]["safety_interventions"] == 0


@pytest.mark.parametrize("which", ["fars145_safe", "fars145_unsafe"])
def test_recording_has_a_channel_per_message_and_counts_match_the_summary(which, request):
    run = request.getfixturevalue(which)
    s = run.summary
    per_topic, counts = _mcap(run.out / "run.mcap")
    codec = VehicleCanCodec()
    for name in codec.message_names():
        assert f"/can/{name}" in counts, f"no channel for CAN message {name}"
        assert counts[f"/can/{name}"] == s["links"]["can"][name]["sent"] > 0
    for t in DATAGRAM_TYPES.values():
        if t.NAME == "PointCloud":   # the LiDAR's (sensor kind lidar: tests/e2e/test_lidar_runs.py)
            assert f"/udp/{t.NAME}" not in counts and t.NAME not in s["links"]["udp"]
            continue
        assert counts[f"/udp/{t.NAME}"] == s["links"]["udp"][t.NAME]["sent"] > 0
    for kind in ("can", "udp"):
        for name, c in s["links"][kind].items():
            assert c["dropped"] == 0 and c["received"] == c["sent"], (name, c)
    # the recorder holds everything the processes published, and the candump log every CAN frame
    assert not s["recorder"]["missing"]
    assert sum(counts.values()) == sum(s["recorder"]["per_topic"].values())
    lines = (run.out / "can.log").read_text().splitlines()
    assert len(lines) == s["totals"]["can"]["sent"]
    assert lines[0].startswith("(") and "#" in lines[0]
    # decoded signals are in the recording
    first = per_topic["/can/VehicleDynamics"][0]
    assert set(first["signals"]) >= {"LongitudinalSpeed", "YawRate", "LongAccel"}
    assert per_topic["/udp/EgoState"][0]["speed_mps"] > 9.0


def test_no_rig_process_is_left_running(fars145_safe, fars145_unsafe, rig):
    for run in (fars145_safe, fars145_unsafe):
        assert rig.processes_of(run.out) == []


def test_two_lockstep_runs_record_the_same_decoded_signals(fars145_safe, runs_dir, rig):
    again = rig.up(runs_dir / "fars145_again", "--scenario", "fars145", "--quiet")
    assert again.returncode == 0, _explain(again)
    a, _ = _mcap(fars145_safe.out / "run.mcap")
    b, _ = _mcap(again.out / "run.mcap")
    assert set(a) == set(b)
    for topic in a:
        if topic.startswith("/telemetry/ecu"):
            # solve times are wall-clock measurements; everything else must be identical
            strip = lambda rows: [{k: v for k, v in r.items() if "time" not in k} for r in rows]
            assert strip(a[topic]) == strip(b[topic]), topic
        else:
            assert a[topic] == b[topic], topic


@pytest.mark.vcan
def test_fars145_on_socketcan_vcan0(runs_dir, rig):
    from transport.can_bus import vcan_available
    if not vcan_available("vcan0"):
        pytest.skip("no SocketCAN vcan0 in this kernel (modprobe vcan; ip link add dev vcan0 type vcan)")
    run = rig.up(runs_dir / "fars145_vcan0", "--scenario", "fars145", "--can-interface", "socketcan",
                 "--can-channel", "vcan0", "--quiet")
    assert run.returncode == 0, _explain(run)
    assert run.summary["can_bus"].startswith("python-can interface 'socketcan'")
    assert run.summary["totals"]["can"]["dropped"] == 0
