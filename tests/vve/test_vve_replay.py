"""VVE replay end to end: a real car drive (RTKLIB .pos, RTK fixed) plays the real vehicle in fars145.

The replayer streams it as NMEA datagrams to the ECU and the world over real sockets; the world's
virtual ego path at every fix must equal the offline transform of the trace within 1 cm, and the
start pose must land on the scenario's spawn pose.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from recorder.recovery import recover_messages
from runtime.scenario import load_scenario
from rig.vve import VveOptions, prepare_vve, virtual_path
from virtual_env.frame_transform import transform_from_options
from virtual_env.trace_segment import segment_fixes

pytestmark = pytest.mark.e2e
CAR_DRIVE = Path(__file__).resolve().parents[1] / "gnss" / "data" / "rtklib-py_demo5_b34f_f.pos"


@pytest.fixture(scope="module")
def replay_run(tmp_path_factory, rig):
    out = tmp_path_factory.mktemp("vve") / "fars145_vve"
    run = rig.up(out, "--scenario", "fars145", "--vve", "--trace", str(CAR_DRIVE))
    assert run.returncode == 0, run.stderr[-3000:]
    return run


def test_the_offline_transform_maps_the_start_fix_exactly_onto_the_spawn_pose():
    sc = load_scenario("fars145")
    _, vve = prepare_vve(sc, VveOptions(trace=CAR_DRIVE), say=lambda *_: None)
    seg = segment_fixes(vve)
    path = virtual_path(seg, transform_from_options(vve), vve["start_heading_rad"])
    st = sc.ego.start
    assert path[0, 1] == pytest.approx(st.x_m, abs=1e-9) and path[0, 2] == pytest.approx(st.y_m, abs=1e-9)
    assert math.remainder(path[0, 3] - st.yaw_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_replay_runs_over_the_real_links_and_the_ecu_reacts(replay_run):
    s = replay_run.summary
    assert s["verdict"] == "replayed"
    for kind in ("udp", "gnss"):
        for name, c in s["links"][kind].items():
            assert c["sent"] > 0 and c["received"] == c["sent"] and c["invalid"] == 0, (name, c)
    assert s["links"]["can"]["SteeringCommand"]["sent"] > 0   # commands go out on CAN for the real car
    assert s["links"]["can"]["VehicleDynamics"]["sent"] == 0      # no plant in replay
    vve = s["vve"]
    assert vve["fixes_sent"] == s["links"]["gnss"]["GnssToWorld"]["sent"]
    assert vve["quality_sent"] == {"RTK_FIXED": vve["fixes_sent"]}
    # the recorded car drives on into the virtual bicyclist; the ECU brakes well before
    assert s["collision"] and vve["first_intervention_t_s"] < vve["contact_t_s"] - 1.0
    assert "the ECU first intervened" in s["reason"]


def test_virtual_ego_path_equals_the_transformed_trace_within_1_cm_at_every_fix(replay_run):
    cfg = json.loads((replay_run.out / "config.json").read_text())
    vve = cfg["options"]["vve"]
    expected = virtual_path(segment_fixes(vve), transform_from_options(vve), vve["start_heading_rad"])
    recorded, complete = recover_messages(replay_run.out / "run.mcap")
    assert complete
    fixes = [json.loads(d) for t, _, d in recorded if t == "/world/gnss_fix"]
    assert len(fixes) >= 7
    got = np.array([[f["t_fix_utc_s"], f["x_m"], f["y_m"], f["yaw_rad"]] for f in fixes])
    exp = expected[:len(got)]
    assert np.allclose(got[:, 0], exp[:, 0], atol=1e-3)             # the same fixes, in order
    err = np.hypot(got[:, 1] - exp[:, 1], got[:, 2] - exp[:, 2])
    yaw_err = np.abs(np.remainder(got[:, 3] - exp[:, 3] + math.pi, 2 * math.pi) - math.pi)
    print(f"\n[vve] {len(got)} fixes: virtual path vs transformed trace max {err.max() * 1e3:.2f} mm, "
          f"yaw {np.degrees(yaw_err.max()):.4f} deg")
    assert err.max() < 0.01 and yaw_err.max() < math.radians(0.05)
    st = load_scenario("fars145").ego.start
    assert math.hypot(got[0, 1] - st.x_m, got[0, 2] - st.y_m) < 1e-3       # NMEA resolution: 0.2 mm
