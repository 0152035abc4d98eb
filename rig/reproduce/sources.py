"""What makes the report's figures in the rig: runs, a sweep, in-process simulations, shipped artefacts.

Each source has a key (its folder name under ``DIR/runs/`` or ``DIR/train/``); figures name the
keys they need, so a source that two figures need runs once per invocation.

* :class:`UpRun`: one ``rig up`` (lockstep unless ``realtime``), as a user runs it, optionally on a
  copy of the scenario file with another ``[ecu] safety`` controller and ``[plant]
  tyre_wheel_model`` written into ``DIR/scenarios/`` (:func:`scenario_variant`);
* :class:`SweepRun`: one ``rig sweep``;
* :class:`InProcess`: a closed-loop simulation or a timing run in this process (no I/O);
* :class:`Artefact`: a shipped agent's model card (``ecu/policies/TASK/``);
* :class:`Training`: ``rig train`` with the report's schedule (only with ``--retrain``).

``available()`` says why a source cannot run in this build (None when it can); ``command`` is what
the table quotes as the rig value's origin.
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rig.runner import Run, rig_command, run_up
from runtime.errors import RigError

REPO = Path(__file__).resolve().parents[2]
POLICIES = REPO / "ecu" / "policies"
CAR_DRIVE_CANDIDATES = (REPO / "tests" / "gnss" / "data" / "rtklib-py_demo5_b34f_f.pos",
                        REPO.parent / "shared" / "data" / "gnss" / "rtklib-py_demo5_b34f_f.pos")
REPORT_SAFETY = "report_hoclf_hocbf_qp"   # the report's steering-only HOCLF-HOCBF-QP (sec. 4.2.2.4)
RIG_HOCLF_SAFETY = "hoclf_hocbf_qp"       # the rig's own HOCLF-HOCBF-QP safety filter


def car_drive() -> Path | None:
    """The recorded car drive (RTKLIB .pos, RTK fixed) that VVE replay plays, where this checkout has it."""
    return next((p for p in CAR_DRIVE_CANDIDATES if p.is_file()), None)


def safety_controller_missing(name: str) -> str | None:
    from ecu.controllers import known_controllers
    if name in known_controllers("safety"):
        return None
    if name == REPORT_SAFETY:
        return f"the report's HOCLF-HOCBF-QP ({REPORT_SAFETY}) is not in this build"
    return f"the safety controller {name!r} is not in this build (known: {', '.join(known_controllers('safety'))})"


def fars230_merge_missing() -> str | None:
    """Figs. 4.20-4.21 need the report's FARS 230 case, a wrong merge into a bicyclist's lane avoided by
    the report's controller: ``scenarios/fars230.toml`` with ``[ecu] safety = "report_hoclf_hocbf_qp"``
    (the rig's follow-and-brake variant, fars230_follow, runs the rig's own filter)."""
    from runtime.scenario import SCENARIO_DIR, load_scenario
    why = "needs the report's FARS 230 case (a wrong merge into the bicyclist's lane)"
    if not (SCENARIO_DIR / "fars230.toml").is_file():
        return f"{why}: scenarios/fars230.toml is not in this checkout"
    try:
        safety = load_scenario("fars230").ecu.safety
    except ValueError as exc:
        return f"{why}: scenarios/fars230.toml does not load ({exc})"
    if safety != REPORT_SAFETY:
        return (f"{why}; scenarios/fars230.toml here is not it (its safety is {safety!r}: the rig's "
                f"follow-and-brake case)")
    return None


def tyre_model_missing(name: str) -> str | None:
    from runtime.scenario import TYRE_WHEEL_MODEL_NAMES
    return None if name in TYRE_WHEEL_MODEL_NAMES else \
        f"the plant has no tyre_wheel_model {name!r} in this build (known: {', '.join(TYRE_WHEEL_MODEL_NAMES)})"


# ------------------------------------------------------------------------------------- scenario copies

_TABLE = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")


def scenario_variant(name: str, out_dir: Path, safety: str | None = None, tyre_wheel_model: str | None = None,
                     decision_policy: str | None = None) -> Path:
    """A copy of ``scenarios/NAME.toml`` in ``out_dir`` with ``[ecu] safety = SAFETY``, ``[plant]
    tyre_wheel_model = MODEL`` and ``[ecu.params.decision] policy = POLICY`` (a shipped agent in
    ``ecu/policies/``; the file must name one). The file's ``[ecu.params.safety]`` table is left out with a new safety
    controller: its keys are the shipped controller's parameters (e.g. hocbf_qp's weight_lat_accel),
    which another controller does not take. Every other line is kept. The copy is loaded back and
    checked; ``RigError`` if it does not say what was asked."""
    from runtime.scenario import load_scenario, scenario_path
    src = scenario_path(name)
    lines, table, skip, plant_done, policy_done = [], None, False, False, False
    for line in src.read_text(encoding="utf-8").splitlines():
        m = _TABLE.match(line)
        if m:
            if table == "plant" and tyre_wheel_model and not plant_done:
                lines.append(f'tyre_wheel_model = "{tyre_wheel_model}"')
                plant_done = True
            if table == "ecu.params.decision" and decision_policy and not policy_done:
                lines.append(f'policy = "{decision_policy}"   # rig reproduce: was the slot\'s default')
                policy_done = True
            table = m.group(1).strip()
            skip = safety is not None and table == "ecu.params.safety"
            if skip:
                lines.append(f"# [ecu.params.safety] of {src.name} left out: those are the shipped controller's")
                continue
        if skip:
            continue
        if safety is not None and table == "ecu" and re.match(r"^\s*safety\s*=", line):
            line = f'safety = "{safety}"   # rig reproduce: was {line.split("=", 1)[1].strip()}'
        if decision_policy and table == "ecu.params.decision" and re.match(r"^\s*policy\s*=", line):
            line = f'policy = "{decision_policy}"   # rig reproduce: was {line.split("=", 1)[1].strip()}'
            policy_done = True
        if tyre_wheel_model and table == "plant" and re.match(r"^\s*tyre_wheel_model\s*=", line):
            line = f'tyre_wheel_model = "{tyre_wheel_model}"'
            plant_done = True
        lines.append(line)
    if tyre_wheel_model and not plant_done:
        if table == "plant":
            lines.append(f'tyre_wheel_model = "{tyre_wheel_model}"')
        else:
            lines += ["", "[plant]", f'tyre_wheel_model = "{tyre_wheel_model}"']
    if decision_policy and not policy_done:
        if table == "ecu.params.decision":
            lines.append(f'policy = "{decision_policy}"   # rig reproduce: was the slot\'s default')
        else:
            lines += ["", "[ecu.params.decision]", f'policy = "{decision_policy}"']
    changed = ([f"[ecu] safety = {safety!r}"] if safety else []) + \
        ([f"[plant] tyre_wheel_model = {tyre_wheel_model!r}"] if tyre_wheel_model else []) + \
        ([f"[ecu.params.decision] policy = {decision_policy!r}"] if decision_policy else [])
    head = f"# Written by rig reproduce from scenarios/{src.name}: " + ", ".join(changed)
    parts = [src.stem] + ([safety] if safety else []) + ([f"tyre_{tyre_wheel_model}"] if tyre_wheel_model else []) \
        + ([f"policy_{decision_policy}"] if decision_policy else [])
    out = Path(out_dir) / ("__".join(parts) + ".toml")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(head + "\n" + "\n".join(lines) + "\n", encoding="utf-8")
    sc = load_scenario(str(out))
    if (safety and sc.ecu.safety != safety) or (tyre_wheel_model and sc.plant.tyre_wheel_model != tyre_wheel_model) \
            or (decision_policy and (sc.ecu.params.get("decision") or {}).get("policy") != decision_policy):
        raise RigError(f"{out}: the copy of {src} does not say [ecu] safety = {safety!r} / "
                       f"[plant] tyre_wheel_model = {tyre_wheel_model!r} / [ecu.params.decision] policy = "
                       f"{decision_policy!r}")
    return out


# ------------------------------------------------------------------------------------------ sources

@dataclass(frozen=True)
class UpRun:
    """One ``rig up --scenario SCENARIO ARGS`` into ``DIR/runs/KEY``."""
    key: str
    scenario: str
    args: tuple[str, ...] = ()
    safety: str | None = None            # run a copy of the file with this [ecu] safety
    tyre_wheel_model: str | None = None  # ... and this [plant] tyre_wheel_model
    decision_policy: str | None = None   # ... and this shipped agent in [ecu.params.decision] policy
    realtime: bool = False
    needs_trace: bool = False            # args hold the car drive (VVE replay)
    precondition: Callable[[], str | None] | None = None   # why the scenario cannot stand for the figure


    @property
    def kind(self) -> str:
        return "rig up"

    def available(self) -> str | None:
        if self.safety and (why := safety_controller_missing(self.safety)):
            return why
        if self.tyre_wheel_model and (why := tyre_model_missing(self.tyre_wheel_model)):
            return why
        if self.needs_trace and car_drive() is None:
            return "the recorded car drive (rtklib-py_demo5_b34f_f.pos) is not in this checkout"
        return self.precondition() if self.precondition is not None else None

    def up_args(self, out: Path) -> list[str]:
        scenario = self.scenario
        if self.safety or self.tyre_wheel_model or self.decision_policy:
            scenario = str(scenario_variant(self.scenario, out / "scenarios", self.safety, self.tyre_wheel_model,
                                            self.decision_policy))
        args = [a if a != "{car_drive}" else str(car_drive()) for a in self.args]
        return ["--scenario", scenario, "--quiet", *args, *(["--realtime"] if self.realtime else [])]

    def describe(self) -> str:
        what = [self.scenario] + ([f"safety {self.safety}"] if self.safety else []) + \
               ([f"tyres {self.tyre_wheel_model}"] if self.tyre_wheel_model else []) + \
               ([f"agent {self.decision_policy}"] if self.decision_policy else [])
        args = [a if a != "{car_drive}" else "TRACE" for a in self.args]
        return f"rig up {', '.join(what)}" + (f" {' '.join(args)}" if args else "") + \
               (" --realtime" if self.realtime else " (lockstep)")


@dataclass(frozen=True)
class SweepRun:
    """One ``rig sweep --scenario SCENARIO ARGS`` into ``DIR/runs/KEY``."""
    key: str
    scenario: str
    args: tuple[str, ...] = ()
    realtime: bool = False

    @property
    def kind(self) -> str:
        return "rig sweep"

    def available(self) -> str | None:
        return None

    def describe(self) -> str:
        return f"rig sweep --scenario {self.scenario} {' '.join(self.args)}"


@dataclass(frozen=True)
class InProcess:
    """A computation in this process: ``fn(out_dir) -> data``."""
    key: str
    fn: Callable[[Path], Any]
    what: str
    realtime: bool = False

    @property
    def kind(self) -> str:
        return "in process"

    def available(self) -> str | None:
        return None

    def describe(self) -> str:
        return self.what


@dataclass(frozen=True)
class Artefact:
    """A shipped agent: ``ecu/policies/TASK/model_card.json`` and its curves."""
    key: str
    task: str
    realtime: bool = False

    @property
    def kind(self) -> str:
        return "artefact"

    @property
    def folder(self) -> Path:
        return POLICIES / self.task

    def available(self) -> str | None:
        return None if (self.folder / "model_card.json").is_file() else \
            f"the shipped agent {self.folder / 'model_card.json'} is not in this checkout"

    def describe(self) -> str:
        return f"read {self.folder.relative_to(REPO)}/model_card.json"


@dataclass(frozen=True)
class Training:
    """``rig train TASK ARGS --out DIR/train/KEY`` (``--retrain`` only)."""
    key: str
    task: str
    args: tuple[str, ...]
    realtime: bool = False

    @property
    def kind(self) -> str:
        return "rig train"

    def available(self) -> str | None:
        return None

    def describe(self) -> str:
        return f"rig train {self.task} {' '.join(self.args)}"


Source = UpRun | SweepRun | InProcess | Artefact | Training


@dataclass
class Result:
    """What one source gave: ``data`` (a :class:`~rig.runner.Run`, sweep rows, a card, ...) or
    ``error`` (a rig error: the figures that need it are not run, and the exit code is 2)."""
    source: Source
    data: Any = None
    error: str | None = None
    wall_s: float = 0.0
    out: Path | None = None
    returncode: int | None = None
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.error is None


def _last_line(text: str) -> str:
    return (text.strip().splitlines() or [""])[-1]


def execute(src: Source, out: Path) -> Result:
    """Run one source; never raises for a failure of what it runs (that is ``Result.error``)."""
    t0 = time.monotonic()
    try:
        if isinstance(src, UpRun):
            folder = out / "runs" / src.key
            args = src.up_args(out)
            run: Run = run_up(folder, *args, save_stdout=True)
            res = Result(src, run, out=folder, returncode=run.returncode)
            if run.returncode not in (0, 1):
                last = _last_line(run.stderr) or _last_line(run.stdout)
                res.error = f"rig up exited with code {run.returncode}: {last}"
            else:
                try:
                    run.summary
                except (OSError, ValueError) as exc:
                    res.error = f"rig up left no readable summary.json ({exc})"
            res.extra["command"] = " ".join(["rig", "up", "--out", str(folder), *args])
        elif isinstance(src, SweepRun):
            folder = out / "runs" / src.key
            cmd = [*rig_command(), "sweep", "--scenario", src.scenario, "--out", str(folder), "--quiet", *src.args]
            p = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
            (folder / "rig_sweep.stdout.txt").write_text(p.stdout) if folder.is_dir() else None
            res = Result(src, out=folder, returncode=p.returncode)
            res.extra["command"] = " ".join(["rig", *cmd[len(rig_command()):]])
            if p.returncode not in (0, 1):
                res.error = f"rig sweep exited with code {p.returncode}: {_last_line(p.stderr)}"
            else:
                try:
                    res.data = json.loads((folder / "results.json").read_text())
                except (OSError, ValueError) as exc:
                    res.error = f"rig sweep left no readable results.json ({exc})"
        elif isinstance(src, Training):
            folder = out / "train" / src.key
            cmd = [*rig_command(), "train", src.task, *src.args, "--out", str(folder), "--quiet"]
            p = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
            res = Result(src, out=folder, returncode=p.returncode)
            res.extra["command"] = " ".join(["rig", *cmd[len(rig_command()):]])
            if p.returncode != 0:
                res.error = f"rig train exited with code {p.returncode}: {_last_line(p.stderr)}"
            else:
                res.data = json.loads((folder / "model_card.json").read_text())
        elif isinstance(src, Artefact):
            res = Result(src, json.loads((src.folder / "model_card.json").read_text()), out=src.folder)
            res.extra["command"] = src.describe()
        else:
            res = Result(src, src.fn(out), out=out)
            res.extra["command"] = src.describe()
    except (RigError, OSError, ValueError) as exc:
        res = Result(src, error=f"{type(exc).__name__}: {exc}")
    res.wall_s = time.monotonic() - t0
    return res


# -------------------------------------------------------------------------------- in-process sources

def unicycle_fig_4_9(_out: Path) -> dict:
    """The rig's reconstruction of the unicycle CLF-CBF-QP (``ecu.controllers.clf_cbf_unicycle``: OSQP,
    bounds in the QP, a reference input) on its fig. 4.9 set-up (straight path, an ellipse driving
    circles across it), closed loop on the exact flow."""
    from ecu.controllers.clf_cbf_unicycle import ClfCbfUnicycleController, fig_4_9_scenario, simulate_unicycle
    sc = fig_4_9_scenario("straight")
    sim = simulate_unicycle(ClfCbfUnicycleController(), sc.path, sc.obstacles_at, sc.x0, sc.t_end_s)
    heading = np.array([np.arctan2(*sc.path.tangent(sc.path.project(x[:2]))[::-1]) for x in sim.state])
    obstacle = np.array([[o.x_m, o.y_m] for obs in sim.obstacles for o in obs[:1]])
    return {"sim": sim, "path_heading_rad": heading, "obstacle_xy": obstacle,
            "obstacle_semi_axes_m": (sim.obstacles[0][0].semi_major_m, sim.obstacles[0][0].semi_minor_m)
            if sim.obstacles and sim.obstacles[0] else (0.0, 0.0)}


def report_unicycle_fig_4_9(_out: Path) -> dict:
    """The report's CLF-CBF-QP for the unicycle as written (``ecu.controllers.report_clf_cbf_unicycle``:
    B-spline path through waypoints, gamma' = gamma_d + g(e), min |u|^2 + q epsilon^2 solved exactly,
    saturation after the QP) on its fig. 4.9 set-up (a circular obstacle circling across the path's
    crest), closed loop on the exact flow."""
    from ecu.controllers.report_clf_cbf_unicycle import (ReportClfCbfUnicycleController, report_fig_4_9_scenario,
                                                         simulate_report_unicycle)
    sc = report_fig_4_9_scenario()
    ctrl = ReportClfCbfUnicycleController()
    sim = simulate_report_unicycle(ctrl, sc.path, sc.obstacles_at, sc.x0, sc.t_end_s)
    g = np.linspace(0.0, sc.path.gamma_end_m, 600)
    obstacle = np.array([[o.x_m, o.y_m] for obs in sim.obstacles for o in obs[:1]])
    return {"sim": sim, "path_heading_rad": sim.path_heading_rad, "obstacle_xy": obstacle,
            "obstacle_semi_axes_m": (sim.obstacles[0][0].semi_major_m, sim.obstacles[0][0].semi_minor_m),
            "ego_semi_axes_m": (ctrl.params.ego_semi_major_m, ctrl.params.ego_semi_minor_m),
            "waypoints_m": sc.waypoints_m, "path_xy": sc.path.spline(g),
            "saturation_broke_barrier": int(sum(d["cbf_violated_after_saturation"] for d in sim.debug)),
            "saturated_steps": int(sum(d["saturated"] for d in sim.debug))}


def policy_timing(_out: Path, task: str = "lane3", decisions: int = 3000) -> dict:
    """Wall time of one greedy decision of the shipped ``task`` agent in the ECU's numpy policy
    (``ecu.policy.NumpyPolicy``), over ``decisions`` observations drawn in its box [-1, 1]."""
    import os
    from ecu.policy import NumpyPolicy
    policy = NumpyPolicy.load(POLICIES / task / "policy.npz")
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.0, 1.0, (decisions, *policy.obs_shape)).astype(np.float32)
    for o in obs[:200]:   # warm-up, not counted
        policy.greedy_action(o)
    ns = []
    for o in obs:
        t0 = time.perf_counter_ns()
        policy.greedy_action(o)
        ns.append(time.perf_counter_ns() - t0)
    us = np.asarray(ns, float) / 1e3
    return {"task": task, "decisions": decisions, "mean_us": float(us.mean()), "median_us": float(np.median(us)),
            "p99_us": float(np.percentile(us, 99)), "load_average": os.getloadavg()}


def grid_report_agent(_out: Path, episodes: int = 20, first_seed: int = 20_000) -> dict:
    """The shipped ``grid_report`` agent (the report's grid: a moving obstacle, the distance state)
    deciding every move and the rig's unicycle CLF-CBF-QP driving it (``low_level`` clf_cbf, barriers
    on) on ``episodes`` seeds it was not trained on (training draws from ``rig train --seed``'s
    stream): per episode its outcome, the cells it and the obstacle went through and the path it drove."""
    import gymnasium as gym
    import ecu.learning  # noqa: F401  (registers the ids)
    from ecu.policy import NumpyPolicy
    policy = NumpyPolicy.load(POLICIES / "grid_report" / "policy.npz")
    env = gym.make("vve-rig/UnicycleGridReport-v0", low_level="clf_cbf", keep_trajectory=True).unwrapped
    runs = []
    for seed in range(first_seed, first_seed + episodes):
        obs, info = env.reset(seed=seed)
        cells, obstacles, min_h, blocked = [info["cell"]], [info["obstacles"][0]], math.inf, 0
        while True:
            obs, _, term, trunc, info = env.step(policy.greedy_action(obs))
            cells.append(info["cell"])
            obstacles.append(info["obstacles"][0])
            min_h, blocked = min(min_h, info["min_h"]), blocked + int(info["blocked"])
            if term or trunc:
                break
        runs.append({"seed": seed, "success": info["success"], "collision": info["collision"], "moves": info["moves"],
                     "blocked_moves": blocked, "min_h": min_h, "time_s": info["time_s"], "cells": cells,
                     "obstacle_cells": obstacles, "trajectory": np.array(env.trajectory),
                     "centres": np.array([env.centre(c) for c in cells])})
    return {"episodes": runs, "goal": env.goal, "cell_size_m": env.config.cell_size_m, "grid_w": env.w,
            "grid_h": env.h}
