"""Load: 100 VRUs in the world for 60 s at ten times the normal message rates (lockstep):
nothing is lost, everything is recorded, and the summary says so."""
from __future__ import annotations

import pytest
from mcap.reader import make_reader

pytestmark = pytest.mark.e2e

RATE_SCALE = 10
FRAMES = 6000  # 60 s at 100 Hz


def test_hundred_actors_for_sixty_seconds_at_ten_times_the_rates_lose_nothing(tmp_path, rig):
    run = rig.up(tmp_path / "load100", "--scenario", "load100", "--rate-scale", str(RATE_SCALE), timeout_s=900)
    assert run.returncode == 0, run.stderr[-3000:]
    s = run.summary
    assert s["sim_time_s"] >= 59.99 and len(s["vru"]) == 100 and s["rate_scale"] == RATE_SCALE
    for kind in ("can", "udp"):
        for name, c in s["links"][kind].items():
            assert c["sent"] > 0 and c["received"] == c["sent"] and c["invalid"] == 0, (name, c)
    # ten frames per cycle: the plant's state messages every 10 ms, the commands from the first tick on
    for name in ("VehicleDynamics", "VehicleMotion", "WheelSpeeds", "VehiclePosition", "VehicleHeading"):
        assert s["links"]["can"][name]["sent"] == RATE_SCALE * FRAMES
    assert s["links"]["can"]["SteeringCommand"]["sent"] == RATE_SCALE * (FRAMES - 1)
    assert all(set(st["counts"]) == {"OK"} for st in s["e2e"].values()), s["e2e"]
    with open(run.out / "run.mcap", "rb") as f:
        mcap_summary = make_reader(f).get_summary()
    counts = mcap_summary.statistics.channel_message_counts
    assert sum(counts.values()) == sum(s["recorder"]["per_topic"].values())
    assert not s["recorder"]["missing"]
    per_topic = {ch.topic: counts.get(cid, 0) for cid, ch in mcap_summary.channels.items()}
    for kind in ("can", "udp"):
        for name, c in s["links"][kind].items():
            assert per_topic[f"/{kind}/{name}"] == c["sent"], name
    load = s["can_bus_load"]
    print(f"\n[load] 100 VRUs, 60 s, rate x{RATE_SCALE}: {s['totals']['can']['sent']} CAN frames, "
          f"{s['totals']['udp']['sent']} datagrams, {sum(counts.values())} records, nothing lost; "
          f"real-time factor {s['realtime_factor']}; CAN bus load at {load['bitrate_bps']} bit/s "
          f"{load['load_min_pct']}-{load['load_max_pct']} %")
    assert "load test: every periodic message sent 10 times per cycle" in run.stdout
    assert "and 95 more VRUs" in run.stdout  # one screen: the closest VRUs only

