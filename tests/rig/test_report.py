"""``rig report``: plots, an HTML page and a Foxglove layout of a run, read back from its run.mcap.

Unit tests on a small recording written with the rig's own recorder (known geometry, reference
values worked out by hand), then ``rig report`` as a user runs it on real ``rig up`` runs of FARS 145
with and without the safety filter, on a recording cut in half, and on folders that are not runs.
"""
from __future__ import annotations

import base64
import importlib.util
import json
import math
import os
import re
import shutil
import struct
import subprocess
import time
from html.parser import HTMLParser
from pathlib import Path
from typing import Sequence

import numpy as np
import pytest
from mcap.reader import make_reader

from runtime.control_plane import encode_records
from recorder.main import McapRecorder
from rig.report import (DOCS_LAYOUT, DOCS_LAYOUT_VRU_IDS, foxglove_layout, load_run, message_path_values, report,
                        split_message_path)

PNGS = ("trajectories.png", "speed.png", "steering.png", "acceleration.png", "distance.png", "time_to_zone.png",
        "time_to_zone_classes.png")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _rig_report(rig, *args: str, timeout_s: float = 120) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    p = subprocess.run([*rig.command(), "report", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout_s, stdin=subprocess.DEVNULL)
    return p, time.perf_counter() - t0


def _explain(p: subprocess.CompletedProcess) -> str:
    return f"exit {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr[-3000:]}"


def _check_png(path: Path, min_w: int = 800, min_h: int = 300, content: bool = True) -> None:
    """A valid PNG of a real plot: signature, IHDR size, and (``content``) many colours on a mostly
    white page."""
    from matplotlib.image import imread
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    assert w >= min_w and h >= min_h, (path, w, h)
    img = imread(path)[..., :3]
    assert img.shape[:2] == (h, w)
    if not content:
        return
    colours = np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    inked = float(np.mean(img.min(axis=2) < 0.9))
    assert len(colours) > 100 and 0.02 < inked < 0.9, f"{path}: {len(colours)} colours, {inked:.3f} inked"


def _mcap_messages(path: Path) -> dict[str, list[dict]]:
    """Per topic the decoded messages, with the seeking reader (an independent read of a finished file);
    the rig's JSON channels (the /foxglove/* ones are protobuf: tests/rig/test_foxglove_schemas.py)."""
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


# --- unit: a small recording with known geometry --------------------------------------------------

def _write_run(run_dir: Path, ticks: int = 40, with_world_metrics: bool = False,
               events: Sequence[tuple[int, dict]] = ()) -> None:
    """Ego northbound at 10 m/s from (0, -20); a pedestrian walking east at 1 m/s from (-5, 0) across
    the ego's route; the ECU brakes from tick 10 on; ``events`` more (t_ns, event) on /events. Written
    with the rig's recorder."""
    run_dir.mkdir(parents=True, exist_ok=True)
    config = {"time_mode": "lockstep", "dt_s": 0.01, "seed": 1, "safety": True,
              "scenario": {"name": "unit", "title": "unit scenario", "description": "known geometry",
                           "ego": {"route_m": [[0.0, -100.0], [0.0, 100.0]], "length_m": 4.8, "width_m": 1.9},
                           "actors": [{"actor_id": 7, "kind": "pedestrian", "path_m": [[-10.0, 0.0], [10.0, 0.0]],
                                       "conflict_radius_m": 2.5, "length_m": 0.5, "width_m": 0.5}],
                           "pass_criteria": {"min_distance_m": 2.0},
                           "ecu": {"lateral": "pure_pursuit", "safety": "hocbf_qp"}}}
    (run_dir / "config.json").write_text(json.dumps(config))
    rec = McapRecorder(run_dir)
    for k in range(ticks):
        t_s, t_ns = k * 0.01, k * 10_000_000
        records = [
            ("/udp/EgoState", t_ns, {"x_m": 0.0, "y_m": -20.0 + 10.0 * t_s, "yaw_rad": math.pi / 2,
                                     "speed_mps": 10.0}),
            ("/world/actors", t_ns, {"actors": [{"actor_id": 7, "kind": "pedestrian", "x_m": -5.0 + t_s, "y_m": 0.0,
                                                 "yaw_rad": 0.0, "speed_mps": 1.0, "length_m": 0.5, "width_m": 0.5,
                                                 "active": True}]}),
            ("/telemetry/ecu", t_ns, {"safety_intervened": 1.0 if k >= 10 else 0.0, "accel_cmd_mps2": -3.0 if k >= 10 else 0.0,
                                      "accel_nominal_mps2": 0.0, "brake_torque_cmd_Nm": 3000.0 if k >= 10 else 0.0}),
            ("/telemetry/plant", t_ns, {"speed_mps": 10.0, "x_m": 0.0, "y_m": -20.0 + 10.0 * t_s,
                                        "yaw_rad": math.pi / 2}),
        ]
        if with_world_metrics:
            records.append(("/telemetry/world", t_ns, {"vru7_distance_m": 99.0, "vru7_ttz_ego_s": None,
                                                       "vru7_ttz_vru_s": 1.0}))
        rec.add_batch("unit", encode_records([(t, n, json.dumps(d).encode()) for t, n, d in records]))
    rec.add_batch("world", encode_records([("/events", 200_000_000, json.dumps(
        {"source": "world", "event": "actor_triggered", "detail": {"actor_id": 7}}).encode())]
        + [("/events", t_ns, json.dumps(ev).encode()) for t_ns, ev in events]))
    rec.close()


def test_message_paths_select_as_foxglove_does():
    msg = {"signals": {"YawRate": 0.1}, "actors": [{"actor_id": 1, "x_m": 3.0}, {"actor_id": 2, "x_m": 4.0}],
           "objects": [{"x_m": 5.0}], "flag": True}
    assert message_path_values(msg, ".signals.YawRate") == [0.1]
    assert message_path_values(msg, ".actors[:].x_m") == [3.0, 4.0]
    assert message_path_values(msg, ".actors[:]{actor_id==2}.x_m") == [4.0]
    assert message_path_values(msg, ".objects[0].x_m") == [5.0]
    assert message_path_values(msg, ".objects[3].x_m") == []
    assert message_path_values(msg, ".nothing.here") == []
    assert split_message_path("/world/actors.actors[:]{actor_id==1}.x_m") == ("/world/actors",
                                                                              ".actors[:]{actor_id==1}.x_m")
    with pytest.raises(ValueError, match="cannot parse"):
        message_path_values(msg, ".actors[x]")


def test_distance_and_time_to_zone_computed_from_the_actors_match_hand_values(tmp_path):
    _write_run(tmp_path / "run")
    view = load_run(tmp_path / "run")
    c = view.vrus[7]
    assert c.source.startswith("computed from /world/actors")
    # tick 1 (t = 0.01 s) pairs with the ego pose sent at tick 0: ego footprint x in [-0.95, 0.95],
    # y in [-22.4, -17.6]; pedestrian x in [-5.24, -4.74], y in [-0.25, 0.25]: corner to corner
    k = int(np.argmin(abs(c.t_s - 0.01)))
    assert c.t_s[k] == pytest.approx(0.01)
    assert c.distance_m[k] == pytest.approx(math.hypot(4.74 - 0.95, 17.6 - 0.25), abs=1e-9)
    # zone: disc r = 2.5 at (0, 0); the ego's front at y = -17.6 reaches it after 15.1 m at 10 m/s,
    # the pedestrian's front at x = -4.74 after 2.24 m at 1 m/s
    assert c.ttz_ego_s[k] == pytest.approx(1.51, abs=1e-9)
    assert c.ttz_vru_s[k] == pytest.approx(2.24, abs=1e-9)
    keys = [m.key for m in view.moments]
    assert keys == ["start", "first_intervention", "min_distance"], keys
    assert view.moments[1].t_s == pytest.approx(0.10)
    assert view.interventions == [(pytest.approx(0.10), pytest.approx(0.40))]
    # a recorded world metric wins over the computed one
    _write_run(tmp_path / "run2", with_world_metrics=True)
    c2 = load_run(tmp_path / "run2").vrus[7]
    assert c2.source == "recorded by the world" and set(c2.distance_m) == {99.0}
    assert np.isnan(c2.ttz_ego_s).all() and set(c2.ttz_vru_s) == {1.0}
    assert load_run(tmp_path / "run2", prefer_recorded=False).vrus[7].distance_m[k] == pytest.approx(c.distance_m[k])


def test_report_of_a_small_recording_in_process(tmp_path):
    _write_run(tmp_path / "run")
    lines: list[str] = []
    result = report(tmp_path / "run", progress=lines.append)
    out = tmp_path / "run" / "report"
    for name in PNGS:
        assert f"wrote {out / name}" in lines
        _check_png(out / name, content=name in ("trajectories.png", "distance.png", "time_to_zone.png",
                                                     "time_to_zone_classes.png"))
    assert result["key_figures"]["verdict"] == "unknown"   # no summary.json
    assert any("no summary.json" in w for w in result["warnings"])
    page = (out / "report.html").read_text()
    assert "VERDICT: UNKNOWN" in page and "pure_pursuit" in page


# --- the page readable at a glance: legends, labels, colours, tables ---------------------------------

LEGEND_MIN_PT = 9.0   # legend text, read on the page at about the PNG's own size
TEXT_MIN_PT = 8.0     # every other text of a figure
MOMENT_LABELS = {"first intervention", "first brake", "min distance", "collision", "contact"}


def _write_vve_run(run_dir: Path) -> None:
    """The small VVE recording of test_report_vve.py (loaded from its file: the tests are no package)."""
    spec = importlib.util.spec_from_file_location("_report_vve_cases", Path(__file__).with_name("test_report_vve.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module._write_vve_run(run_dir)


def _report_figures(run_dir: Path, monkeypatch) -> dict:
    """Every figure ``report`` saves, by file name, drawn again on an Agg canvas so that its artists
    have their places on the image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    saved, original = {}, Figure.savefig

    def savefig(fig, fname, *args, **kwargs):
        saved[Path(fname).name] = fig
        return original(fig, fname, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(Figure, "savefig", savefig)
        report(run_dir, progress=None)
    for fig in saved.values():
        FigureCanvasAgg(fig).draw()
    return saved


def _legends(fig) -> list:
    return list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]


@pytest.fixture
def unit_and_vve_figures(tmp_path, monkeypatch) -> dict:
    _write_run(tmp_path / "unit")
    _write_vve_run(tmp_path / "vve")
    return {f"{run}/{name}": fig for run in ("unit", "vve")
            for name, fig in _report_figures(tmp_path / run, monkeypatch).items()}


def test_legend_and_label_text_is_large_enough_to_read_and_inside_the_figure(unit_and_vve_figures):
    from matplotlib.text import Text
    assert len(unit_and_vve_figures) == 7 + 10
    for name, fig in unit_and_vve_figures.items():
        renderer = fig.canvas.get_renderer()
        for leg in _legends(fig):
            assert min(t.get_fontsize() for t in leg.get_texts()) >= LEGEND_MIN_PT, name
            box = leg.get_window_extent(renderer)   # a legend wider than the figure is cut off
            assert box.x0 >= -1 and box.x1 <= fig.bbox.x1 + 1, (name, box, fig.bbox)
        small = [(t.get_text(), t.get_fontsize()) for t in fig.findobj(Text)
                 if t.get_visible() and t.get_text().strip() and t.get_fontsize() < TEXT_MIN_PT]
        assert not small, (name, small)
    assert all(_legends(fig) for fig in unit_and_vve_figures.values() if fig.axes[0].lines)


def test_moment_labels_are_off_the_shaded_intervention_band_and_the_title(unit_and_vve_figures):
    from matplotlib.colors import to_hex
    checked = []
    for name, fig in unit_and_vve_figures.items():
        renderer = fig.canvas.get_renderer()
        entries = [(t.get_text(), h) for leg in _legends(fig) for t, h in zip(leg.get_texts(), leg.legend_handles)]
        shade = {to_hex(h.get_facecolor()) for text, h in entries if text == "safety filter intervening"}
        bands = [p.get_window_extent(renderer) for ax in fig.axes for p in ax.patches
                 if to_hex(p.get_facecolor()) in shade]
        labels = [t for ax in fig.axes for t in ax.texts if t.get_text() in MOMENT_LABELS]
        titles = [ax.title.get_window_extent(renderer) for ax in fig.axes if ax.get_title()]
        if not bands or not labels:
            continue
        boxes = [t.get_window_extent(renderer) for t in labels]
        for text, box in zip(labels, boxes):
            assert not any(box.overlaps(b) for b in bands), (name, text.get_text(), box, bands)
            assert not any(box.overlaps(t) for t in titles), (name, text.get_text())
            assert fig.bbox.contains(box.x0, box.y0) and fig.bbox.contains(box.x1, box.y1), (name, text.get_text())
        assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:]), name
        checked.append(name)
    assert checked == ["unit/speed.png", "unit/acceleration.png", "unit/distance.png", "unit/time_to_zone.png",
                       "vve/speed.png", "vve/acceleration.png", "vve/distance.png", "vve/vve_reaction.png"]


def test_the_conflict_zone_has_the_same_colour_in_the_legend_as_on_the_map(tmp_path, monkeypatch):
    from matplotlib.colors import to_hex
    from matplotlib.patches import Circle
    _write_run(tmp_path / "run")
    fig = _report_figures(tmp_path / "run", monkeypatch)["trajectories.png"]
    plotted = {to_hex(p.get_edgecolor()) for ax in fig.axes for p in ax.patches if isinstance(p, Circle)}
    assert len(plotted) == 1   # the pedestrian's zone, in the overview and the zoom
    entries = [(t.get_text(), h) for leg in _legends(fig) for t, h in zip(leg.get_texts(), leg.legend_handles)]
    in_legend = {to_hex(h.get_color()) for text, h in entries if text.startswith("conflict zone")}
    assert in_legend == plotted


class _Tables(HTMLParser):
    """The page's tables, under the heading (h2) each follows: rows of (th|td, text) cells."""

    def __init__(self, page: str) -> None:
        super().__init__()
        self.tables: list[tuple[str, list[list[tuple[str, str]]]]] = []
        self._h2: str | None = None
        self._heading = ""
        self._cell: list[str] | None = None
        self.feed(page)

    def handle_starttag(self, tag, attrs):
        if tag == "h2":
            self._h2 = ""
        elif tag == "table":
            self.tables.append((self._heading, []))
        elif tag == "tr":
            self.tables[-1][1].append([])
        elif tag in ("td", "th"):
            self._cell = [tag, ""]

    def handle_endtag(self, tag):
        if tag == "h2":
            self._heading, self._h2 = self._h2, None
        elif tag in ("td", "th") and self._cell is not None:
            self.tables[-1][1][-1].append((self._cell[0], self._cell[1]))
            self._cell = None

    def handle_data(self, data):
        if self._h2 is not None:
            self._h2 += data
        if self._cell is not None:
            self._cell[1] += data

    def __getitem__(self, heading: str) -> list[list[tuple[str, str]]]:
        return next(rows for h, rows in self.tables if h == heading)


def _page_tables(tmp_path: Path, **run) -> _Tables:
    _write_run(tmp_path / "run", **run)
    report(tmp_path / "run", progress=None)
    return _Tables((tmp_path / "run" / "report" / "report.html").read_text())


def test_every_table_on_the_page_has_a_header_cell_for_every_column(tmp_path):
    tables = _page_tables(tmp_path)
    assert {h for h, _ in tables.tables} >= {"Key figures", "Run", "Key moments", "Events", "Recording"}
    for heading, rows in tables.tables:
        header, body = rows[0], rows[1:]
        assert header and all(tag == "th" and text.strip() for tag, text in header), (heading, header)
        assert len({text for _, text in header}) == len(header), (heading, header)
        assert body and all(len(r) == len(header) and all(tag == "td" for tag, _ in r) for r in body), heading


def test_key_moments_has_one_column_per_thing_and_none_repeats_another(tmp_path):
    rows = _page_tables(tmp_path)["Key moments"]
    header = [text for _, text in rows[0]]
    assert len(header) == 3 and all(header) and len(set(header)) == 3, header
    body = [[text for _, text in r] for r in rows[1:]]
    assert [r[0] for r in body] == ["start", "first safety intervention", "minimum distance"]
    assert [r[1] for r in body] == ["0.00 s", "0.10 s", "0.39 s"]
    for name, tick, what in body:   # the third column said the moment and its time again
        assert what and name not in what and tick not in what and "t =" not in what, (name, tick, what)
    assert "VRU 7 (pedestrian)" in body[2][2]


def test_events_are_rows_with_a_named_column_per_detail_field(tmp_path):
    finished = {"source": "world", "event": "ego_finished", "detail": {"t_s": 0.30000000000000004, "progress_m": 3.0}}
    stale = {"source": "ecu", "event": "safe_state_entered", "detail": {"udp": True, "can": False}}
    rows = _page_tables(tmp_path, events=[(300_000_000, finished), (350_000_000, stale)])["Events"]
    header = [text for _, text in rows[0]]
    assert header[1:3] == ["source", "event"]
    assert {"actor_id", "t_s", "progress_m", "udp", "can"} <= set(header), header
    body = [dict(zip(header, (text for _, text in r))) for r in rows[1:]]
    assert [r["event"] for r in body] == ["actor_triggered", "ego_finished", "safe_state_entered"]
    assert body[0]["actor_id"] == "7" and body[0]["t_s"] == ""
    assert body[1]["t_s"] == "0.3" and body[1]["progress_m"] == "3"
    assert body[2]["udp"] == "yes" and body[2]["can"] == "no"
    assert not any("{" in text or '"' in text for r in body for text in r.values())


@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="no chromium: the screenshot needs Debian's headless Chromium (apt-get install chromium)")
def test_a_headless_chromium_screenshot_of_the_page(tmp_path):
    _write_run(tmp_path / "run")
    report(tmp_path / "run", progress=None)
    shot = tmp_path / "page.png"
    p = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        f"--user-data-dir={tmp_path / 'chromium'}", f"--screenshot={shot}", "--window-size=1400,3000",
                        (tmp_path / "run" / "report" / "report.html").as_uri()],
                       capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert p.returncode == 0 and shot.is_file(), _explain(p)
    data = shot.read_bytes()
    assert struct.unpack(">II", data[16:24]) == (1400, 3000)
    _check_png(shot, min_w=1400, min_h=3000)


# --- end to end: rig up, then rig report ------------------------------------------------------------

@pytest.mark.e2e
def test_report_of_fars145_has_the_plots_the_verdict_and_the_key_figures(fars145_safe, rig, tmp_path):
    assert fars145_safe.returncode == 0, fars145_safe.stdout
    s = fars145_safe.summary
    out = tmp_path / "report"
    p, wall_s = _rig_report(rig, fars145_safe.out, "--out", out)
    assert p.returncode == 0, _explain(p)
    print(f"\n[report] fars145 ({s['sim_time_s']} s simulated): rig report took {wall_s:.1f} s")  # printed, not asserted
    for name in PNGS:
        assert re.search(rf"^wrote .*{re.escape(name)}$", p.stdout, re.M), p.stdout
        _check_png(out / name)
    page = (out / "report.html").read_text()
    assert "VERDICT: PASS" in page
    for name in PNGS:
        assert f"href='{name}'" in page
    embedded = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(embedded) == len(PNGS)
    assert base64.b64decode(embedded[0]) == (out / PNGS[0]).read_bytes()
    assert f"{s['min_distance_m']:.2f} m" in page
    for text in ("lockstep", "pure_pursuit", "hocbf_qp", "LongitudinalCommand", "every frame and datagram OK"):
        assert text in page, text
    r = json.loads((out / "report.json").read_text())
    assert [m["key"] for m in r["moments"]] == ["start", "first_intervention", "min_distance", "end"]
    t = {m["key"]: m["t_s"] for m in r["moments"]}
    assert t["first_intervention"] == pytest.approx(s["ecu"]["first_intervention_t_s"])
    assert t["min_distance"] == pytest.approx(s["vru"]["1"]["min_distance_t_s"])
    assert r["key_figures"]["min_distance_in_recording_m"] == pytest.approx(s["min_distance_m"])
    assert t["end"] == pytest.approx(s["sim_time_s"], abs=0.02)
    assert r["recording"]["complete"] and r["recording"]["messages"] == sum(s["recorder"]["per_topic"].values())
    assert r["layout_problems"] == []
    assert r["interventions_s"] and r["interventions_s"][0][0] == pytest.approx(t["first_intervention"])


def _numbers(msg, rest: str) -> list[float]:
    """The test's own reading of a message path (dotted fields and one {key==value} filter)."""
    vals = [msg]
    for part in re.findall(r"\.\w+|\[:\]\{\w+==\d+\}|\[:\]", rest):
        if part.startswith("."):
            vals = [v[part[1:]] for v in vals if isinstance(v, dict) and part[1:] in v]
        else:
            items = [i for v in vals for i in v]
            m = re.match(r"\[:\]\{(\w+)==(\d+)\}", part)
            vals = [i for i in items if m is None or i.get(m.group(1)) == int(m.group(2))]
    return [float(v) for v in vals if isinstance(v, (int, float)) and v is not None]


@pytest.mark.e2e
def test_foxglove_layout_reads_topics_and_fields_that_are_in_the_recording(fars145_safe, rig, tmp_path):
    out = tmp_path / "report"
    p, _ = _rig_report(rig, fars145_safe.out, "--out", out)
    assert p.returncode == 0, _explain(p)
    layout = json.loads((out / "foxglove_layout.json").read_text())
    assert set(layout) >= {"configById", "layout", "globalVariables", "playbackConfig"}
    recorded = _mcap_messages(fars145_safe.out / "run.mcap")
    panels = layout["configById"]
    paths = []
    for pid, cfg in panels.items():
        if pid.startswith("RawMessages!"):
            paths.append(cfg["topicPath"])
        for series in cfg.get("paths", []):
            if not re.fullmatch(r"[\d.]+", series["value"]):    # a number is a reference line
                paths.append(series["value"])
        if "xAxisPath" in cfg:
            paths.append(cfg["xAxisPath"]["value"])
    for path in paths:
        topic, rest = split_message_path(path)
        assert topic in recorded, f"{path}: {topic} not in run.mcap"
        if rest:
            assert any(math.isfinite(v) for m in recorded[topic] for v in _numbers(m, rest)), path
    values = set(paths)
    assert {"/telemetry/plant.speed_mps", "/telemetry/ecu.steer_cmd_rad", "/telemetry/plant.steer_angle_rad",
            "/telemetry/ecu.accel_cmd_mps2", "/telemetry/world.vru1_distance_m", "/events"} <= values
    assert panels["RawMessages!events"]["topicPath"] == "/events"
    xy = [c for c in panels.values() if c.get("xAxisVal") == "custom"]
    assert {c["xAxisPath"]["value"] for c in xy} == {"/udp/EgoState.x_m", "/world/actors.actors[:]{actor_id==1}.x_m"}
    assert any(s["value"] == "2" for s in panels["Plot!distance"]["paths"])
    # every panel is placed in the mosaic exactly once
    placed, stack = [], [layout["layout"]]
    while stack:
        node = stack.pop()
        if isinstance(node, str):
            placed.append(node)
        else:
            stack += [node["first"], node["second"]]
    assert sorted(placed) == sorted(panels)
    # the checked-in copy is what the code writes, and what this FARS 145 run got
    assert json.loads(DOCS_LAYOUT.read_text()) == foxglove_layout(DOCS_LAYOUT_VRU_IDS) == layout


@pytest.mark.e2e
def test_report_of_the_run_without_the_safety_filter_shows_the_collision(fars145_unsafe, rig, tmp_path):
    s = fars145_unsafe.summary
    assert s["collision"] is True
    out = tmp_path / "report"
    p, _ = _rig_report(rig, fars145_unsafe.out, "--out", out)
    assert p.returncode == 0, _explain(p)
    for name in PNGS:
        _check_png(out / name)
    page = (out / "report.html").read_text()
    assert "VERDICT: FAIL" in page
    assert re.search(r"<td>collision</td><td>YES, with bicyclist 1 at 6\.\d\d s</td>", page), page[:3000]
    assert "safety filter</td><td>OFF" in page
    r = json.loads((out / "report.json").read_text())
    keys = [m["key"] for m in r["moments"]]
    assert keys == ["start", "collision"], keys   # no intervention; the run ends at the collision
    assert r["moments"][1]["t_s"] == pytest.approx(s["vru"]["1"]["collision_t_s"], abs=0.011)
    assert r["key_figures"]["collision"] is True and r["key_figures"]["min_distance_in_recording_m"] == 0.0
    assert r["interventions_s"] == []


@pytest.mark.e2e
@pytest.mark.parametrize("which", ["fars145_safe", "fars145_unsafe"])
def test_distance_and_time_to_zone_computed_from_the_actors_equal_the_worlds(which, request):
    run = request.getfixturevalue(which)
    recorded = load_run(run.out).vrus[1]
    computed = load_run(run.out, prefer_recorded=False).vrus[1]
    assert recorded.source == "recorded by the world" and computed.source.startswith("computed")
    np.testing.assert_array_equal(recorded.t_s, computed.t_s)
    np.testing.assert_allclose(computed.distance_m, recorded.distance_m, rtol=0, atol=1e-6)
    for key in ("ttz_ego_s", "ttz_vru_s"):
        a, b = getattr(recorded, key), getattr(computed, key)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(b[~np.isnan(b)], a[~np.isnan(a)], rtol=0, atol=1e-6)


@pytest.mark.e2e
def test_a_recording_cut_in_half_still_reports(fars145_safe, rig, tmp_path):
    run = tmp_path / "cut"
    run.mkdir()
    shutil.copy(fars145_safe.out / "config.json", run / "config.json")
    # The recorder closes a chunk every 2 s of wall time, so how much simulated time one chunk holds
    # depends on how fast the machine ran (a slow CI run once left a last chunk of 0.09 s). The same
    # messages written again in 32 KiB chunks make "cut in half" mean half the run on any machine.
    rechunked = _rechunked(fars145_safe.out / "run.mcap", tmp_path / "rechunked.mcap", chunk_bytes=32 * 1024)
    data = rechunked.read_bytes()
    (run / "run.mcap").write_bytes(data[: len(data) // 2])   # no summary.json: a run that did not finish
    p, _ = _rig_report(rig, run)
    assert p.returncode == 0, _explain(p)
    assert "recording ends early" in p.stdout
    out = run / "report"   # the default place
    for name in PNGS:
        _check_png(out / name)
    r = json.loads((out / "report.json").read_text())
    assert r["recording"]["complete"] is False
    full = sum(fars145_safe.summary["recorder"]["per_topic"].values())
    assert 0.05 * full < r["recording"]["messages"] < full   # the whole chunks before the cut
    assert 0.5 < r["recording"]["t_end_s"] < fars145_safe.summary["sim_time_s"] - 0.1
    assert r["moments"][-1]["t_s"] == pytest.approx(r["recording"]["t_end_s"], abs=0.011)
    page = (out / "report.html").read_text()
    assert "VERDICT: UNKNOWN" in page and "ENDS EARLY" in page


def _rechunked(src: Path, dst: Path, chunk_bytes: int) -> Path:
    """``src``'s schemas, channels and messages, in order, written to ``dst`` in ``chunk_bytes`` chunks."""
    from mcap.writer import CompressionType, Writer
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        w = Writer(fout, chunk_size=chunk_bytes, compression=CompressionType.NONE)
        w.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, m in make_reader(fin).iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas.get(channel.schema_id, 0), channel.metadata)
            w.add_message(channels[channel.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return dst


def _garbage(d: Path) -> Path:
    (d / "run.mcap").write_bytes(os.urandom(4096))
    return d


def _empty(d: Path) -> Path:
    (d / "run.mcap").write_bytes(b"")
    return d


def _header_only(d: Path) -> Path:
    rec = McapRecorder(d)
    rec.add_batch("x", encode_records([("/telemetry/ecu", 0, b'{"speed_mps": 1.0}')]))
    rec.close()
    (d / "run.mcap").write_bytes((d / "run.mcap").read_bytes()[:40])   # magic and header, no chunk
    return d


@pytest.mark.parametrize("make, expect", [
    (lambda d: d / "missing", "no such run folder"),
    (lambda d: d, "no run.mcap in this folder"),
    (_garbage, "not an MCAP recording"),
    (_empty, "empty file"),
    (_header_only, "holds no readable messages"),
    (lambda d: _garbage(d) / "run.mcap", "not a folder"),
])
def test_what_is_not_a_run_gives_exit_2_and_names_the_path(make, expect, rig, tmp_path):
    target = make(tmp_path)
    p, _ = _rig_report(rig, target)
    assert p.returncode == 2, _explain(p)
    assert expect in p.stderr and str(target) in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "report").exists()
