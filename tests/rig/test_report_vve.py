"""``rig report`` of VVE runs: the real path beside the virtual one (seed thesis fig. 5.16), the yaw
history (fig. 5.17) and when the ECU first reacted against the time to collision.

Unit tests on a small VVE recording written with the rig's own recorder (a known arc driven with an
antenna lever arm, a known transform, TTC and intervention times set by hand); then ``rig report`` as a
user runs it on real ``rig up --vve --trace`` runs of FARS 145 (the RTK drive as recorded, and the same
drive with three RTK-float fixes), each checked against the recording read independently with the
seeking MCAP reader and pymap3d.
"""
from __future__ import annotations

import json
import math
import re
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from mcap.reader import make_reader

from runtime.control_plane import encode_records
from recorder.main import McapRecorder
from rig.report import VVE_PNGS, load_run, load_vve, report, vve_figures
from virtual_env.frame_transform import FrameTransform, enu_to_geodetic

CAR_DRIVE = Path(__file__).resolve().parents[1] / "gnss" / "data" / "rtklib-py_demo5_b34f_f.pos"
START_S = 2571.0   # seconds into the drive the automatic segment starts (the car at about 8.4 m/s)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BASE_PNGS = ("trajectories.png", "speed.png", "steering.png", "acceleration.png", "distance.png", "time_to_zone.png",
        "time_to_zone_classes.png")


def _check_png(path: Path, min_w: int = 800, min_h: int = 400) -> None:
    """A valid PNG of a real plot: signature, IHDR size, many colours on a mostly white page."""
    from matplotlib.image import imread
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR", f"{path} is not a PNG"
    w, h = struct.unpack(">II", data[16:24])
    assert w >= min_w and h >= min_h, (path, w, h)
    img = imread(path)[..., :3]
    assert img.shape[:2] == (h, w)
    colours = np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    inked = float(np.mean(img.min(axis=2) < 0.9))
    assert len(colours) > 100 and 0.02 < inked < 0.9, f"{path}: {len(colours)} colours, {inked:.3f} inked"


def _mcap_messages(path: Path) -> dict[str, list[tuple[float, dict]]]:
    """Per topic [(simulated time s, message)] of the rig's JSON channels, with the seeking reader
    (independent of the report's); the simulated time is publish_time (log_time is wall-clock time)."""
    out: dict[str, list[tuple[float, dict]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                out.setdefault(channel.topic, []).append((message.publish_time / 1e9, json.loads(message.data)))
    return out


def _polyline_m(x, y) -> float:
    return float(np.sum(np.hypot(np.diff(x), np.diff(y))))


def _wrapped_about(d: np.ndarray, centre: float) -> np.ndarray:
    return centre + (d - centre + math.pi) % (2 * math.pi) - math.pi


# --- unit: a small VVE recording with known geometry -------------------------------------------------

DATUM = (48.137154, 11.576124, 520.0)
LEVER_ARM_M = (1.2, 0.3, 0.0)          # antenna 1.2 m ahead of and 0.3 m left of the reference point
ROTATION_RAD, OFFSET_M = 0.7, (5.0, -20.0)
RADIUS_M, OMEGA_RADPS = 40.0, 0.1      # the reference point drives a left arc at 4 m/s
T0_UTC_S = 3600.0


def _arc(t_s: float) -> tuple[float, float, float]:
    """Reference point (e, n) and ENU yaw on the arc: east at first, turning north."""
    psi = OMEGA_RADPS * t_s
    return RADIUS_M * math.sin(psi), RADIUS_M * (1.0 - math.cos(psi)), psi


def _write_vve_run(run_dir: Path, vve: bool = True) -> FrameTransform:
    """Six 1 Hz fixes of the arc (the fourth RTK float), the world's placement of each, a 10 Hz
    world and ECU; the ECU intervenes from t = 2.0 s, the TTC to VRU 1 is 5 - t, contact at 3.995 s."""
    run_dir.mkdir(parents=True, exist_ok=True)
    tf = FrameTransform(*DATUM, ROTATION_RAD, *OFFSET_M, LEVER_ARM_M)
    config = {"time_mode": "lockstep", "dt_s": 0.1, "seed": 1, "safety": True,
              "scenario": {"name": "unit", "title": "a left arc", "ego": {"start": {"x_m": 0, "y_m": 0, "yaw_rad": 0},
                                                                         "length_m": 4.8, "width_m": 1.9},
                           "map": {"lanes": [{"lane_id": "a", "centerline_m": [[0, -30], [0, 60]], "width_m": 3.5}]},
                           "actors": []},
              "options": {}}
    if vve:
        config["options"]["vve"] = {
            "mode": "replay", "trace": "synthetic.pos", "segment_start_s": 10.0, "utc_tod_at_start_s": T0_UTC_S,
            "rate_hz": 1.0, "start_heading_rad": math.pi / 2,
            "transform": {"datum_lat_deg": DATUM[0], "datum_lon_deg": DATUM[1], "datum_h_m": DATUM[2],
                          "rotation_rad": ROTATION_RAD, "offset_x_m": OFFSET_M[0], "offset_y_m": OFFSET_M[1],
                          "lever_arm_m": list(LEVER_ARM_M)},
            "min_quality": "RTK_FIXED", "fix_lost_timeout_s": 1.0, "actors_moved": []}
    (run_dir / "config.json").write_text(json.dumps(config))
    rec = McapRecorder(run_dir)
    for k in range(51):
        t = k * 0.1
        e, n, psi = _arc(t)
        x, y, yaw = tf.enu_to_map(e, n, psi)
        records = [
            ("/telemetry/world", {"ego_x_m": x, "ego_y_m": y, "ego_speed_mps": RADIUS_M * OMEGA_RADPS,
                                  "vru1_distance_m": 30.0 - 6.0 * t, "vru1_ttc_s": 5.0 - t}),
            ("/udp/EgoState", {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": 4.0}),
            ("/telemetry/ecu", {"safety_intervened": 1.0 if t >= 1.999 else 0.0,
                                "accel_cmd_mps2": -3.0 if t >= 1.999 else 0.0, "accel_nominal_mps2": 0.0}),
            ("/world/actors", {"actors": [{"actor_id": 1, "kind": "pedestrian", "x_m": x + 20.0 - 5.0 * t, "y_m": y,
                                           "yaw_rad": math.pi, "speed_mps": 1.0, "length_m": 0.5, "width_m": 0.5}]}),
        ]
        if vve and k % 10 == 0:
            # the antenna, where the receiver is; course = heading of the car (it does not slip)
            ae = e + math.cos(psi) * LEVER_ARM_M[0] - math.sin(psi) * LEVER_ARM_M[1]
            an = n + math.sin(psi) * LEVER_ARM_M[0] + math.cos(psi) * LEVER_ARM_M[1]
            lat, lon, h = enu_to_geodetic(ae, an, 0.0, *DATUM)
            course = math.degrees(math.pi / 2 - psi) % 360.0
            q = "RTK_FLOAT" if k == 30 else "RTK_FIXED"
            records.append(("/gnss/world", {"nmea": "", "t_s": T0_UTC_S + t, "lat_deg": lat, "lon_deg": lon,
                                            "height_m": h, "quality": q, "speed_mps": 4.0, "course_deg": course,
                                            "heading_deg": None}))
            vx, vy, vyaw = tf.to_virtual(lat, lon, h, math.radians(course))
            records.append(("/world/gnss_fix", {"t_fix_utc_s": T0_UTC_S + t, "x_m": vx, "y_m": vy, "yaw_rad": vyaw,
                                                "speed_mps": 4.0, "quality": q, "heading_source": "course",
                                                "lat_deg": lat, "lon_deg": lon}))
        if abs(t - 3.0) < 1e-9 and vve:
            records.append(("/events", {"source": "ecu", "event": "rtk_fix_lost", "detail": {"quality": "RTK_FLOAT"}}))
        if abs(t - 4.0) < 1e-9:
            records.append(("/events", {"source": "world", "event": "collision",
                                        "detail": {"actor_id": 1, "t_s": 3.995}}))
        t_ns = int(round(t * 1e9))
        rec.add_batch("unit", encode_records([(topic, t_ns, json.dumps(d).encode()) for topic, d in records]))
    rec.close()
    return tf


def test_the_real_path_is_the_reference_point_in_enu_and_the_numbers_are_the_hand_values(tmp_path):
    _write_vve_run(tmp_path / "run")
    view = load_run(tmp_path / "run")
    vv = load_vve(view)
    assert vv is not None
    r, v = vv.real, vv.virtual
    assert len(r) == len(v) == 6 and vv.pairs.tolist() == [[k, k] for k in range(6)]
    np.testing.assert_allclose(r.t_run_s, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0], atol=1e-9)
    truth = np.array([_arc(t) for t in r.t_run_s])
    # the lever arm is taken off: the real path is the reference point's, not the antenna's
    np.testing.assert_allclose(r.x_m, truth[:, 0], atol=1e-3)
    np.testing.assert_allclose(r.y_m, truth[:, 1], atol=1e-3)
    np.testing.assert_allclose(r.yaw_rad, truth[:, 2], atol=1e-9)
    assert r.quality == ["RTK_FIXED"] * 3 + ["RTK_FLOAT", "RTK_FIXED", "RTK_FIXED"]
    fx = vve_figures(view, vv)
    chord = 2 * RADIUS_M * math.sin(OMEGA_RADPS / 2)   # 5 chords of 1 s on the arc
    assert fx["real_path_length_m"] == pytest.approx(5 * chord, abs=2e-3)
    assert fx["virtual_path_length_m"] == pytest.approx(5 * chord, abs=2e-3)
    assert fx["yaw_difference_mean_deg"] == pytest.approx(math.degrees(ROTATION_RAD), abs=1e-6)
    assert fx["yaw_difference_max_deviation_deg"] < 1e-6
    assert fx["first_intervention_t_s"] == pytest.approx(2.0)
    assert fx["ttc_at_first_intervention_s"] == pytest.approx(3.0) and fx["ttc_vru_id"] == 1
    assert fx["contact_t_s"] == pytest.approx(3.995) and fx["contact_with"] == 1
    assert fx["time_before_contact_s"] == pytest.approx(1.995)
    assert fx["accel_cmd_at_first_intervention_mps2"] == -3.0
    assert fx["quality_sent"] == {"RTK_FIXED": 5, "RTK_FLOAT": 1}
    assert [(e["event"], round(e["t_s"], 3)) for e in fx["events"]] == [("rtk_fix_lost", 3.0)]


def test_a_wrong_rotation_in_the_config_shows_as_a_yaw_difference_off_the_rotation(tmp_path):
    """The check can fail: a config whose rotation is not the one the world used."""
    _write_vve_run(tmp_path / "run")
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    cfg["options"]["vve"]["transform"]["rotation_rad"] = ROTATION_RAD + math.radians(1.0)
    (tmp_path / "run" / "config.json").write_text(json.dumps(cfg))
    view = load_run(tmp_path / "run")
    fx = vve_figures(view, load_vve(view))
    assert fx["yaw_difference_max_deviation_deg"] == pytest.approx(1.0, abs=1e-6)


def test_report_of_the_small_vve_recording_writes_the_vve_figures(tmp_path):
    _write_vve_run(tmp_path / "run")
    lines: list[str] = []
    result = report(tmp_path / "run", progress=lines.append)
    out = tmp_path / "run" / "report"
    for name in VVE_PNGS:
        assert f"wrote {out / name}" in lines
        _check_png(out / name)
        assert name in result["files"]
    assert result["vve"]["ttc_at_first_intervention_s"] == pytest.approx(3.0)
    page = (out / "report.html").read_text()
    assert "<h2>VVE: the recorded car in the virtual world</h2>" in page
    assert "synthetic.pos" in page and "3.00 s (VRU 1)" in page and "rtk_fix_lost" in page


def test_a_report_of_a_run_that_is_not_vve_has_no_vve_section(tmp_path):
    _write_vve_run(tmp_path / "run", vve=False)
    assert load_vve(load_run(tmp_path / "run")) is None
    result = report(tmp_path / "run", progress=None)
    out = tmp_path / "run" / "report"
    assert "vve" not in result
    assert result["files"] == [*BASE_PNGS, "foxglove_layout.json", "report.html", "report.json"]
    assert not any((out / name).exists() for name in VVE_PNGS)
    page = (out / "report.html").read_text()
    assert len(re.findall(r"src='data:image/png", page)) == len(BASE_PNGS)
    text = re.sub(r"base64,[A-Za-z0-9+/=]+", "", page)
    assert "VVE" not in text and "vve_" not in text


# --- end to end: rig up --vve, then rig report --------------------------------------------------------

def _rig_report(rig, run_dir: Path, out: Path) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    p = subprocess.run([*rig.command(), "report", str(run_dir), "--out", str(out)], capture_output=True,
                       text=True, timeout=120, stdin=subprocess.DEVNULL)
    return p, time.perf_counter() - t0


class Reported:
    def __init__(self, run, out: Path, wall_s: float) -> None:
        self.run, self.out, self.wall_s = run, out, wall_s
        self.summary = run.summary
        self.config = json.loads((run.out / "config.json").read_text())
        self.json = json.loads((out / "report.json").read_text())
        self.page = (out / "report.html").read_text()
        self.recorded = _mcap_messages(run.out / "run.mcap")


def _up_and_report(tmp_path_factory, rig, name: str, *args: str) -> Reported:
    base = tmp_path_factory.mktemp(name)
    t0 = time.perf_counter()
    run = rig.up(base / "run", "--scenario", "fars145", "--vve", *args)
    up_s = time.perf_counter() - t0
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    p, wall_s = _rig_report(rig, run.out, base / "report")
    assert p.returncode == 0, f"exit {p.returncode}\n{p.stdout}\n{p.stderr[-3000:]}"
    print(f"\n[report-vve] {name}: rig up {up_s:.1f} s, rig report {wall_s:.1f} s")
    return Reported(run, base / "report", wall_s)


@pytest.fixture(scope="module")
def vve_report(tmp_path_factory, rig) -> Reported:
    return _up_and_report(tmp_path_factory, rig, "vve_fars145", "--trace", str(CAR_DRIVE))


@pytest.fixture(scope="module")
def vve_float_report(tmp_path_factory, rig) -> Reported:
    """The same drive with the fixes 2, 3 and 4 s into the run at RTK float (GGA quality 2)."""
    lines = CAR_DRIVE.read_text().split("\n")
    data = [i for i, line in enumerate(lines) if line and not line.startswith("%")]
    for k in range(int(START_S) + 2, int(START_S) + 5):   # the trace is 1 Hz from its first data line
        cols = lines[data[k]].split()
        cols[5] = "2"   # date, time, lat, lon, height, Q
        lines[data[k]] = "  ".join(cols)
    trace = tmp_path_factory.mktemp("float_trace") / "drive.pos"
    trace.write_text("\n".join(lines))
    return _up_and_report(tmp_path_factory, rig, "vve_fars145_float", "--trace", str(trace),
                          "--trace-start", str(START_S))


@pytest.mark.e2e
def test_vve_report_has_the_three_figures_and_the_vve_section(vve_report):
    r = vve_report
    assert r.summary["verdict"] == "replayed"   # r.wall_s is printed by _up_and_report, not asserted
    for name in VVE_PNGS:
        _check_png(r.out / name)
    for name in BASE_PNGS:   # the figures of every run are still there
        _check_png(r.out / name, min_h=300)
    assert r.json["files"][-len(VVE_PNGS) - 3:-3] == list(VVE_PNGS)
    assert len(re.findall(r"src='data:image/png", r.page)) == len(VVE_PNGS) + len(BASE_PNGS)
    assert r.page.index("<h2>VVE: the recorded car in the virtual world</h2>") < r.page.index("<h2>Plots</h2>")
    vve = r.summary["vve"]
    fx = r.json["vve"]
    assert fx["trace"] == vve["trace"] and fx["segment_start_s"] == vve["segment_start_s"] == START_S
    assert fx["transform"]["rotation_rad"] == vve["transform"]["rotation_rad"]
    assert fx["actors_moved"] == vve["actors_moved"] and fx["finding"] == vve["finding"]
    assert fx["fixes_sent"] == fx["fixes_placed"] == vve["fixes_sent"]
    assert fx["quality_sent"] == vve["quality_sent"] == {"RTK_FIXED": vve["fixes_sent"]}
    for text in ("rtklib-py_demo5_b34f_f.pos", "2571.0 s into the trace", f"rotation {fx['transform']['rotation_deg']:.3f}°",
                 "actor 1: conflict point", vve["finding"]):
        assert text in r.page, text


@pytest.mark.e2e
def test_ttc_at_the_first_intervention_is_the_worlds_recorded_ttc_at_that_tick(vve_report):
    r = vve_report
    ecu = r.recorded["/telemetry/ecu"]
    t_first = next(t for t, m in ecu if m.get("safety_intervened"))
    assert t_first == pytest.approx(r.summary["vve"]["first_intervention_t_s"], abs=1e-9)
    world = {round(t, 6): m for t, m in r.recorded["/telemetry/world"]}
    ttc = world[round(t_first, 6)]["vru1_ttc_s"]
    fx = r.json["vve"]
    print(f"\n[report-vve] first intervention {t_first:.2f} s, TTC {ttc:.3f} s, contact {fx['contact_t_s']:.3f} s")
    assert fx["first_intervention_t_s"] == pytest.approx(t_first, abs=1e-9)
    assert fx["ttc_vru_id"] == 1 and fx["ttc_at_first_intervention_s"] == ttc
    assert 0.5 < ttc < 5.0   # the ECU reacts before contact, with time to spare
    contact = r.summary["vve"]["contact_t_s"]
    assert fx["contact_t_s"] == contact and fx["contact_with"] == 1
    assert fx["time_before_contact_s"] == pytest.approx(contact - t_first, abs=1e-12)
    assert f"{ttc:.2f} s (VRU 1)" in r.page and f"{contact - t_first:.2f} s" in r.page


@pytest.mark.e2e
def test_real_and_virtual_path_lengths_agree_and_the_yaws_differ_by_the_rotation(vve_report):
    r = vve_report
    tf = r.config["options"]["vve"]["transform"]
    sent = [m for _, m in r.recorded["/gnss/world"]]
    placed = [m for _, m in r.recorded["/world/gnss_fix"]]
    assert [m["t_s"] for m in sent] == [m["t_fix_utc_s"] for m in placed]
    e, n, _ = pymap3d.geodetic2enu(np.array([m["lat_deg"] for m in sent]), np.array([m["lon_deg"] for m in sent]),
                                   np.array([m["height_m"] for m in sent]), tf["datum_lat_deg"],
                                   tf["datum_lon_deg"], tf["datum_h_m"])
    real_m = _polyline_m(e, n)
    virtual_m = _polyline_m([m["x_m"] for m in placed], [m["y_m"] for m in placed])
    fx = r.json["vve"]
    print(f"\n[report-vve] path real {real_m:.3f} m, virtual {virtual_m:.3f} m; "
          f"rotation {math.degrees(tf['rotation_rad']):.3f} deg")
    assert real_m > 50.0
    assert virtual_m == pytest.approx(real_m, rel=0.01)
    assert fx["real_path_length_m"] == pytest.approx(real_m, rel=1e-9)
    assert fx["virtual_path_length_m"] == pytest.approx(virtual_m, rel=1e-9)
    # the car moves (course over ground) and has no heading sensor: ENU yaw = pi/2 - course
    assert all(m["heading_deg"] is None and m["speed_mps"] > 1.0 for m in sent)
    real_yaw = np.unwrap(math.pi / 2 - np.radians([m["course_deg"] for m in sent]))
    virtual_yaw = np.unwrap([m["yaw_rad"] for m in placed])
    d = _wrapped_about(virtual_yaw - real_yaw, tf["rotation_rad"])
    assert np.degrees(np.abs(d - tf["rotation_rad"])).max() < 0.1
    assert fx["yaw_difference_mean_deg"] == pytest.approx(math.degrees(tf["rotation_rad"]), abs=0.1)
    assert fx["yaw_difference_max_deviation_deg"] < 0.1


@pytest.mark.e2e
def test_lower_fix_quality_and_the_safe_state_are_in_the_vve_report(vve_float_report):
    r = vve_float_report
    fx = r.json["vve"]
    assert fx["quality_sent"] == {"RTK_FIXED": fx["fixes_sent"] - 3, "RTK_FLOAT": 3} == r.summary["vve"]["quality_sent"]
    assert fx["quality_placed"] == fx["quality_sent"]
    recorded = [(round(t, 6), m["event"]) for t, m in r.recorded["/events"]
                if m["event"] in ("rtk_fix_lost", "rtk_fix_regained", "safe_state_entered", "safe_state_recovered")]
    assert [e for _, e in recorded] == ["rtk_fix_lost", "safe_state_entered", "rtk_fix_regained", "safe_state_recovered"]
    assert [(round(e["t_s"], 6), e["event"]) for e in fx["events"]] == recorded
    for _, event in recorded:
        assert event in r.page
    _check_png(r.out / "vve_reaction.png")


@pytest.mark.e2e
def test_the_replay_speed_plot_shows_the_replayed_cars_speed(vve_report):
    """A replay has no plant: its speed plot draws the car's GNSS speed, not only the target line."""
    view = load_run(vve_report.run.out)
    sources = {s.source for s in view.speed}
    assert "/world/gnss_fix.speed_mps" in sources, sources
    gnss = next(s for s in view.speed if s.source == "/world/gnss_fix.speed_mps")
    assert len(gnss.t_s) >= 5 and 5.0 < float(np.median(gnss.v)) < 15.0   # the drive at about 9.6 m/s
