"""The Foxglove Studio layout of a run, checked against its recording, and the checked-in copy for FARS 145."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Sequence

from .read_run import DEFAULT_PASS_DISTANCE_M
from .recording import (ACCELERATION, ACTORS, EGO_POSE, EVENTS, INTERVENING, SPEED, STEERING, WORLD, Recording,
                        message_path_values, number)

DOCS_LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "vve_rig_layout.json"
DOCS_LAYOUT_VRU_IDS = (1,)    # FARS 145's bicyclist
# the recorder's Foxglove channels (recorder/foxglove.py): what the 3D and Map panels show
SCENE_TOPICS = ("/foxglove/map", "/foxglove/scene", "/foxglove/tf")
VVE_FRAME_TOPIC = "/foxglove/tf_static"
GNSS_FIX_TOPIC = "/foxglove/gnss_fix"
LIDAR_TOPICS = ("/foxglove/lidar", "/foxglove/perception")   # sensor kind lidar: the scans, the ECU's tracks


def _plot_path(topic: str, path: str, label: str) -> dict:
    return {"value": f"{topic}.{path}", "enabled": True, "timestampMethod": "receiveTime", "label": label}


def _plot_panel(title: str, paths: list[dict], **extra) -> dict:
    cfg = {"foxglovePanelTitle": title, "paths": paths, "showLegend": True, "legendDisplay": "floating",
           "showPlotValuesInLegend": True, "showXAxisLabels": True, "showYAxisLabels": True, "isSynced": True,
           "xAxisVal": "timestamp", "sidebarDimension": 240}
    cfg.update(extra)
    return cfg


def _xy_panel(title: str, topic: str, x: str, y: str, label: str) -> dict:
    return _plot_panel(title, [_plot_path(topic, y, label)], xAxisVal="custom",
                       xAxisPath={"value": f"{topic}.{x}", "enabled": True}, isSynced=False,
                       axisScalesMode="lockedScales")


def _mosaic(ids: list[str], direction: str):
    if len(ids) == 1:
        return ids[0]
    return {"first": ids[0], "second": _mosaic(ids[1:], direction), "direction": direction,
            "splitPercentage": round(100.0 / len(ids), 1)}


def _three_d_panel(enu: bool, lidar: bool = False) -> dict:
    """The 3D panel: the recorder's scene (map, actors' footprints, distance lines) seen from above
    and behind the ego, following the ego frame; ``enu``: also the VVE run's ``enu`` frame;
    ``lidar``: the LiDAR's point cloud (coloured by channel) and the ECU's tracked boxes."""
    topics = {t: {"visible": True} for t in SCENE_TOPICS + ((VVE_FRAME_TOPIC,) if enu else ())}
    if lidar:
        topics[LIDAR_TOPICS[0]] = {"visible": True, "pointSize": 2, "colorMode": "colormap", "colorField": "ring",
                                   "colorMap": "turbo"}
        topics[LIDAR_TOPICS[1]] = {"visible": True}
    return {"foxglovePanelTitle": "3D: map, actors' footprints, nearest and minimum distance (follows the ego)",
            "cameraState": {"distance": 45.0, "perspective": True, "phi": 45.0, "thetaOffset": -90.0,
                            "target": [0, 0, 0], "targetOffset": [8.0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                            "fovy": 45.0, "near": 0.5, "far": 5000.0},
            "followMode": "follow-pose", "followTf": "ego", "fixedFrame": "map",
            "scene": {"enableStats": False, "transforms": {"showLabel": True, "axisSize": 1.0}},
            "transforms": {}, "topics": topics,
            "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "instanceId": "grid", "label": "Grid",
                                "frameId": "map", "size": 300, "divisions": 30, "lineWidth": 1,
                                "color": "#ffffff20", "position": [0, 0, 0], "rotation": [0, 0, 0], "order": 1}},
            "publish": {"type": "point"}, "imageMode": {}}


def _map_panel() -> dict:
    """The Map panel: the car's GNSS fixes (VVE), coloured by fix quality, the view following them."""
    return {"foxglovePanelTitle": "map: the car's GNSS fixes (green RTK fixed, yellow float)",
            "layer": "map", "zoomLevel": 19, "followTopic": GNSS_FIX_TOPIC, "disabledTopics": [],
            "topicColors": {}, "customTileUrl": ""}


def foxglove_layout(vru_ids: Sequence[int], scene: bool = True, gnss: bool = False, enu: bool = False,
                    lidar: bool = False) -> dict:
    """A Foxglove Studio layout (import it with Layouts > Import) for a run with these VRUs: a 3D
    panel of the recorder's scene (``scene``: a recording with the ``/foxglove/*`` scene channels;
    ``enu``: with the VVE frame transform), a Map panel of the GNSS fixes (``gnss``: a VVE run),
    plots of the ego's speed, steering and acceleration, distance and time to zone per VRU, the
    /events messages, and XY plots (map-less bird's-eye views) of the ego's and each VRU's x/y,
    which read the rig's own channels only."""
    first = lambda table: [_plot_path(src[0][0], src[0][1], label) for label, src in table]
    ego_topic, (ex, ey, _yaw, _v) = EGO_POSE[0]
    cfg = {
        "Plot!speed": _plot_panel("ego speed [m/s]", first(SPEED)),
        "Plot!steering": _plot_panel("road-wheel angle [rad]", first(STEERING)),
        "Plot!acceleration": _plot_panel("longitudinal acceleration [m/s^2]; safety filter intervening (1)",
                                         first(ACCELERATION) + [_plot_path(*INTERVENING[0], "safety filter intervening")]),
        "Plot!distance": _plot_panel("footprint distance to each VRU [m]",
                                     [_plot_path(WORLD, f"vru{v}_distance_m", f"VRU {v}") for v in vru_ids]
                                     + [{"value": f"{DEFAULT_PASS_DISTANCE_M:g}", "enabled": True,
                                         "timestampMethod": "receiveTime", "label": "2 m socially acceptable distance"}]),
        "Plot!time_to_zone": _plot_panel("time to zone [s]",
                                         [p for v in vru_ids for p in (
                                             _plot_path(WORLD, f"vru{v}_ttz_ego_s", f"ego to the zone of VRU {v}"),
                                             _plot_path(WORLD, f"vru{v}_ttz_vru_s", f"VRU {v} to its zone"))]),
        "RawMessages!events": {"foxglovePanelTitle": "events", "topicPath": EVENTS, "diffEnabled": False,
                               "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False,
                               "expansion": "all"},
        "Plot!xy_ego": _xy_panel("bird's-eye: ego x/y [m]", ego_topic, ex, ey, "ego"),
    }
    for v in vru_ids:
        cfg[f"Plot!xy_vru{v}"] = _xy_panel(f"bird's-eye: VRU {v} x/y [m]", ACTORS,
                                           f"actors[:]{{actor_id=={v}}}.x_m", f"actors[:]{{actor_id=={v}}}.y_m",
                                           f"VRU {v}")
    left = ["Plot!xy_ego"] + [f"Plot!xy_vru{v}" for v in vru_ids] + ["RawMessages!events"]
    right = ["Plot!speed", "Plot!steering", "Plot!acceleration", "Plot!distance", "Plot!time_to_zone"]
    layout = {"first": _mosaic(left, "column"), "second": _mosaic(right, "column"), "direction": "row",
              "splitPercentage": 38}
    views = []
    if scene:
        cfg["3D!scene"] = _three_d_panel(enu, lidar)
        views.append("3D!scene")
    if gnss:
        cfg["map!gnss"] = _map_panel()
        views.append("map!gnss")
    if views:   # the 3D (and Map) panels on top, the plots below
        layout = {"first": _mosaic(views, "row"), "second": layout, "direction": "column", "splitPercentage": 55}
    return {"configById": cfg, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": layout}


def layout_topics(layout: dict) -> list[str]:
    """Every topic a layout's 3D and Map panels show (the whole topic, no message path)."""
    out = []
    for pid, cfg in layout["configById"].items():
        if pid.startswith("3D!"):
            out += list(cfg.get("topics", {}))
        if pid.startswith("map!") and cfg.get("followTopic"):
            out.append(cfg["followTopic"])
    return out


def layout_message_paths(layout: dict) -> list[str]:
    """Every message path a layout reads (plot series, x axes, raw-message topics); not reference lines."""
    out = []
    for cfg in layout["configById"].values():
        for p in cfg.get("paths", ()):
            if not re.fullmatch(r"-?\d+(\.\d*)?", p["value"]):
                out.append(p["value"])
        if cfg.get("xAxisPath"):
            out.append(cfg["xAxisPath"]["value"])
        if cfg.get("topicPath"):
            out.append(cfg["topicPath"])
    return out


def split_message_path(path: str) -> tuple[str, str]:
    """('/topic', '.field...') of a Foxglove message path."""
    m = re.match(r"(/[\w/]+)(.*)$", path)
    if m is None:
        raise ValueError(f"not a message path: {path!r}")
    return m.group(1), m.group(2)


def check_layout(layout: dict, rec: Recording) -> list[str]:
    """What in the layout the recording cannot fill: missing topics, paths that select no number."""
    problems = [f"{topic}: topic is not in the recording" for topic in layout_topics(layout) if not rec.has(topic)]
    for path in layout_message_paths(layout):
        topic, rest = split_message_path(path)
        if not rec.has(topic):
            problems.append(f"{path}: topic {topic} is not in the recording")
        elif rest and not any(math.isfinite(number(v)) for _, m in rec.messages(topic)
                              for v in message_path_values(m, rest)):
            problems.append(f"{path}: selects no number in any {topic} message")
    return problems


def write_docs_layout(path: Path = DOCS_LAYOUT) -> Path:
    """The checked-in layout (FARS 145's VRU set), from the same code as every run's."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(foxglove_layout(DOCS_LAYOUT_VRU_IDS), indent=2) + "\n")
    return path
