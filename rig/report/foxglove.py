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


def foxglove_layout(vru_ids: Sequence[int]) -> dict:
    """A Foxglove Studio layout (import it with Layouts > Import) for a run with these VRUs: plots of
    the ego's speed, steering and acceleration, distance and time to zone per VRU, the /events
    messages, and XY plots (map-less bird's-eye views) of the ego's and each VRU's x/y. The recording
    has no Foxglove scene schemas, so a 3D panel would stay empty: the XY plots stand in for it."""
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
    return {"configById": cfg, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": layout}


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
    problems = []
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
