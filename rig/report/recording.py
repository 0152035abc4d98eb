"""Reading a ``run.mcap`` back: the messages per topic, Foxglove message paths, and time series."""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import RigError

MCAP_MAGIC = b"\x89MCAP0\r\n"

# Which recorded values the plots (and the Foxglove layout) show: label -> (topic, field path) sources,
# the first one the recording has wins. The Foxglove layout uses the first source of each.
SPEED = (("actual (plant, or in a VVE replay the car's GNSS)",
          (("/telemetry/plant", "speed_mps"), ("/can/VehicleDynamics", "signals.LongitudinalSpeed"),
           ("/world/gnss_fix", "speed_mps"))),
         ("target (ECU decision layer)", (("/telemetry/ecu", "decision_target_speed_mps"),)))
# the desired braking profile of a stop (ecu/braking_profile.py), drawn on the speed plot where the run
# has one (a decision with stop_profile on); not in SPEED, so the Foxglove layout stays as it is
STOP_PROFILE_SPEED = ("desired braking profile (ECU, while stopping)", (("/telemetry/ecu", "stop_profile_speed_mps"),))
STEERING = (("nominal (path tracker)", (("/telemetry/ecu", "steer_nominal_rad"),)),
            ("command (after the safety filter)", (("/telemetry/ecu", "steer_cmd_rad"),
                                                   ("/can/SteeringCommand", "signals.SteerAngleCmd"))),
            ("actual (plant)", (("/telemetry/plant", "steer_angle_rad"), ("/can/VehicleMotion", "signals.SteerAngle"))))
ACCELERATION = (("nominal (speed controller)", (("/telemetry/ecu", "accel_nominal_mps2"),)),
                ("command (after the safety filter)", (("/telemetry/ecu", "accel_cmd_mps2"),)),
                ("actual (plant)", (("/telemetry/plant", "ax_mps2"), ("/can/VehicleDynamics", "signals.LongAccel"))))
INTERVENING = (("/telemetry/ecu", "safety_intervened"), ("/can/SteeringCommand", "signals.SafetyFilterActive"))
BRAKING = (("/telemetry/ecu", "brake_torque_cmd_Nm"), ("/can/LongitudinalCommand", "signals.BrakeTorqueCmd"))
# The ego pose the world receives (EgoState), else the plant's own.
EGO_POSE = (("/udp/EgoState", ("x_m", "y_m", "yaw_rad", "speed_mps")),
            ("/telemetry/plant", ("x_m", "y_m", "yaw_rad", "speed_mps")))
WORLD = "/telemetry/world"
ACTORS = "/world/actors"
EVENTS = "/events"


class ReportError(RigError):
    """The run cannot be reported; the message names the file or folder and what is wrong with it."""


class Recording:
    """The messages of one ``run.mcap``, per topic in log order; JSON decoded on first use."""

    def __init__(self, path: Path, messages: list[tuple[str, int, bytes]], complete: bool) -> None:
        self.path = path
        self.complete = complete
        self.n_messages = len(messages)
        self._raw: dict[str, list[tuple[int, bytes]]] = {}
        for topic, t_ns, data in messages:
            self._raw.setdefault(topic, []).append((t_ns, data))
        self._decoded: dict[str, list[tuple[float, dict]]] = {}
        self.undecodable = 0

    @property
    def counts(self) -> dict[str, int]:
        return {t: len(v) for t, v in sorted(self._raw.items())}

    def has(self, topic: str) -> bool:
        return topic in self._raw

    def messages(self, topic: str) -> list[tuple[float, dict]]:
        """[(t_s, message)] of a topic; messages that are not JSON objects are skipped and counted."""
        got = self._decoded.get(topic)
        if got is None:
            got = []
            for t_ns, data in self._raw.get(topic, ()):
                try:
                    msg = json.loads(data)
                except (ValueError, UnicodeDecodeError):
                    msg = None
                if isinstance(msg, dict):
                    got.append((t_ns / 1e9, msg))
                else:
                    self.undecodable += 1
            self._decoded[topic] = got
        return got

    @property
    def t_end_s(self) -> float:
        return max((v[-1][0] for v in self._raw.values() if v), default=0) / 1e9


def read_recording(path: Path) -> Recording:
    """Every message of ``path`` without seeking (a recording cut short still reads)."""
    from recorder.recovery import recover_messages
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ReportError(f"{path}: cannot be read: {exc.strerror or exc}") from exc
    if not head:
        raise ReportError(f"{path}: empty file, not an MCAP recording")
    if head != MCAP_MAGIC:
        raise ReportError(f"{path}: not an MCAP recording (the file does not start with the MCAP magic)")
    try:
        messages, complete = recover_messages(path)
    except Exception as exc:  # a damaged file can make the third-party reader raise anything
        raise ReportError(f"{path}: damaged, the MCAP reader gave up: {type(exc).__name__}: {exc}") from exc
    if not messages:
        raise ReportError(f"{path}: holds no readable messages"
                          + ("" if complete else " (the file ends before its first whole chunk)"))
    return Recording(path, messages, complete)


_PATH_TOKEN = re.compile(r"\.(\w+)|\[(\d+)\]|\[(:)\]|\{(\w+)==([^}]*)\}")


def message_path_values(msg, path: str) -> list:
    """The values a Foxglove message path (the part after the topic, e.g. ``.signals.YawRate``,
    ``.actors[:]{actor_id==1}.x_m``, ``.objects[0].x_m``) selects in a decoded message."""
    values, pos = [msg], 0
    while pos < len(path):
        m = _PATH_TOKEN.match(path, pos)
        if m is None:
            raise ValueError(f"message path {path!r}: cannot parse at {path[pos:]!r}")
        pos = m.end()
        name, index, slice_all, fkey, fval = m.groups()
        nxt = []
        for v in values:
            if name is not None and isinstance(v, dict) and name in v:
                nxt.append(v[name])
            elif index is not None and isinstance(v, list) and int(index) < len(v):
                nxt.append(v[int(index)])
            elif slice_all is not None and isinstance(v, list):
                nxt.extend(v)
            elif fkey is not None:
                want = fval.strip().strip("'\"")
                if isinstance(v, dict) and fkey in v and str(v[fkey]) == want:
                    nxt.append(v)
        values = nxt
    return values


def number(v) -> float:
    """A recorded value as a float; NaN for anything that is not a number (None, text, lists)."""
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return math.nan


@dataclass
class Series:
    label: str
    t_s: np.ndarray
    v: np.ndarray
    source: str   # "/topic.path"


def series_of(rec: Recording, label: str, sources) -> Series | None:
    """The first of the (topic, field path) ``sources`` that the recording has a number for."""
    for topic, path in sources:
        msgs = rec.messages(topic)
        if not msgs:
            continue
        fpath = "." + path
        vals = []
        for _t, m in msgs:
            got = message_path_values(m, fpath)
            vals.append(number(got[0]) if got else math.nan)
        v = np.array(vals, dtype=float)
        if np.isfinite(v).any():
            return Series(label, np.array([t for t, _ in msgs]), v, f"{topic}{fpath}")
    return None


def intervals(s: Series | None, threshold: float = 0.5) -> list[tuple[float, float]]:
    """Spans [t_first, t_last + one tick] of consecutive samples at or above ``threshold``."""
    if s is None or len(s.t_s) == 0:
        return []
    on = np.nan_to_num(s.v) >= threshold
    dt = float(np.median(np.diff(s.t_s))) if len(s.t_s) > 1 else 0.01
    out, start = [], None
    for k, flag in enumerate(on):
        if flag and start is None:
            start = s.t_s[k]
        if start is not None and (not flag or k == len(on) - 1):
            end = s.t_s[k] if not flag else s.t_s[k] + dt
            out.append((float(start), float(end)))
            start = None
    return out
