"""The registry: one row per comparison of a report figure (or claim) with what the rig does.

A :class:`Row` names its figure, what is compared, the report's value or shape (quoted briefly,
with its section), the criterion it is judged by, the sources it needs (``sources.SOURCES`` keys),
a check that reads them and returns an :class:`~rig.reproduce.context.Outcome`, and the picture
written as ``DIR/figures/<figure>[-<tag>].png``. A figure with no counterpart in the rig has a row
with ``not_run`` set to the reason. ``fast`` rows make up ``rig reproduce --fast``.

Figure numbers are the captions' (the report's prose calls figs. 4.18 / 4.19 "4.17 / 4.18"; "TTZ"
is a time to zone). The rig's scenarios, speeds and geometry are its own where the report gives
none (see ``docs/report_fidelity.md``); the criteria say what is checked, not more.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .context import Context, Outcome, fmt
from .criteria import (Check, all_of, deviates_and_returns, heading_change_in_window, lane_sequence,
                       one_closest_approach, out_and_back, pid_fails_early, speed_profile, time_in_window,
                       ttz_gap_mostly_above, ttz_stays_above, wrap_angle)
from .sources import (RIG_HOCLF_SAFETY, REPORT_SAFETY, Artefact, InProcess, Source, SweepRun, Training, UpRun,
                      fars230_merge_missing, grid_report_agent, policy_timing, report_unicycle_fig_4_9,
                      unicycle_fig_4_9)

# ---------------------------------------------------------------------------------------- sources

NEAR_OBSTACLE_M = 10.0   # fig. 4.10: "while avoiding the obstacle": its centre this close
DEVIATION_NEAR_M = 20.0  # fig. 4.9 (report variant): off the path only with the obstacle's centre this close (its
                         # barrier starts acting about 20 m out, ecu/controllers/report_clf_cbf_unicycle.py)
GRID_TRACK_LIMIT_CELLS = 0.25   # fig. 4.13: the driven path within a quarter cell of the cell-to-cell segments
LANE_LIMIT_M = 0.8   # lane_change.toml: out of its lane beyond 1.75 m - half the ego's width
REPORT_TYRES = "report"   # the report's Modified Dugoff tyre and Delta-omega wheel (eqs. 5.4-5.6)


def _report_and_own(key: str, scenario: str) -> list[UpRun]:
    return [UpRun(f"{key}_report_ctrl", scenario, safety=REPORT_SAFETY, tyre_wheel_model=REPORT_TYRES),
            UpRun(f"{key}_rig_hoclf", scenario, safety=RIG_HOCLF_SAFETY)]


SOURCE_LIST: list[Source] = [
    SweepRun("latency_sweep", "lane_change", ("--delay", "ecu-plant=0,0.1,0.2,0.3,0.4", "--lateral", "pid,cdob_pid",
                                              "--overlay", "0.3", "--check", "delay-tolerance")),
    UpRun("lane_change_cdob_pid_0.3s_realtime", "lane_change", ("--lateral", "cdob_pid", "--delay", "ecu-plant=0.3"),
          realtime=True),
    InProcess("report_unicycle_fig4_9", report_unicycle_fig_4_9,
              "the report's unicycle CLF-CBF-QP as written (ecu.controllers.report_clf_cbf_unicycle, "
              "report_fig_4_9_scenario), in process"),
    InProcess("unicycle_fig4_9", unicycle_fig_4_9,
              "the rig's reconstruction of the unicycle CLF-CBF-QP (ecu.controllers.clf_cbf_unicycle, "
              "fig_4_9_scenario), in process"),
    UpRun("fig4_9", "fig4_9_circling_obstacle"),
    Artefact("card_grid", "grid"),
    Artefact("card_grid_report", "grid_report"),
    InProcess("grid_report_agent", grid_report_agent,
              "the shipped grid_report agent with the rig's unicycle CLF-CBF-QP as its low level, 20 held-out "
              "episodes of the report's grid (vve-rig/UnicycleGridReport-v0, low_level=clf_cbf), in process"),
    Artefact("card_lane3", "lane3"),
    Artefact("card_lane3_report", "lane3_report"),
    Artefact("card_lane2_report", "lane2_report"),
    Training("train_grid", "grid", ("--seed", "1", "--preset", "dqn", "--steps", "300000",
                                    "--set", "eps_decay_steps=100000")),
    Training("train_grid_report", "grid_report", ("--seed", "1", "--preset", "dqn", "--steps", "300000",
                                                  "--set", "eps_decay_steps=100000")),
    Training("train_lane3", "lane3", ("--seed", "1", "--preset", "ddqn", "--steps", "600000",
                                      "--set", "eps_decay_steps=200000", "--env", "time_limit_s=40")),
    Training("train_lane2", "lane2", ("--seed", "1", "--preset", "ddqn", "--steps", "600000",
                                      "--set", "eps_decay_steps=200000")),
    *_report_and_own("lane_change", "lane_change"),
    *_report_and_own("fig4_16", "fig4_16_static_obstacle"),
    *_report_and_own("fig4_17", "fig4_17_three_obstacles"),
    *_report_and_own("fig4_18", "fig4_18_dynamic_obstacle"),
    UpRun("fars230_merge_no_safety", "fars230", ("--no-safety",), precondition=fars230_merge_missing),
    UpRun("fars230_merge_report_ctrl", "fars230", safety=REPORT_SAFETY, tyre_wheel_model=REPORT_TYRES,
          precondition=fars230_merge_missing),
    UpRun("highway2", "highway2"),
    UpRun("highway3", "highway3"),
    UpRun("highway3_report", "highway3_report"),
    UpRun("highway2_report_agent", "highway2", decision_policy="lane2_report"),
    UpRun("highway3_report_report_agent", "highway3_report", decision_policy="lane3_report"),
    InProcess("policy_timing", policy_timing,
              "3000 greedy decisions of ecu/policies/lane3 in the ECU's numpy policy, in process"),
    UpRun("crosswalk_agent", "crosswalk_agent"),
    UpRun("crosswalk_agent_realtime", "crosswalk_agent", realtime=True),
    UpRun("crosswalk_agent_profile", "crosswalk_agent_profile"),
    UpRun("crosswalk_agent_profile_realtime", "crosswalk_agent_profile", realtime=True),
    UpRun("vve_closed_loop_fig4_16", "fig4_16_static_obstacle", ("--vve", "--closed-loop")),
    UpRun("vve_closed_loop_lane_change", "vve_bicyclist_lane_change", ("--vve", "--closed-loop")),
    UpRun("vve_replay_fars145", "fars145", ("--vve", "--trace", "{car_drive}"), needs_trace=True),
]
SOURCES: dict[str, Source] = {s.key: s for s in SOURCE_LIST}


# ------------------------------------------------------------------------------------------- rows

@dataclass(frozen=True)
class Row:
    figure: str
    what: str
    report: str
    criterion: str
    needs: tuple[str, ...] = ()
    check: Callable[[Context], Outcome] | None = None
    picture: Callable[[Context, "Row"], object] | None = None   # returns a Path (copied) or draws into one
    tag: str = ""                  # "" for the figure's main row; else its picture is <figure>-<tag>.png
    fast: bool = False
    not_run: str | None = None     # the reason, for a figure with no counterpart in the rig
    optional: tuple[str, ...] = ()   # sources used when this invocation runs them anyway
    retrain_needs: tuple[str, ...] = ()   # with --retrain: these instead of ``needs``
    context: str = ""              # appended to the why of a row that does not agree

    @property
    def label(self) -> str:
        return self.figure + (f" ({self.tag})" if self.tag else "")

    @property
    def picture_name(self) -> str:
        return self.figure + (f"-{self.tag}" if self.tag else "") + ".png"

    def needed(self, retrain: bool) -> tuple[str, ...]:
        return self.retrain_needs if retrain and self.retrain_needs else self.needs


def _measured(ctx: Context, key: str) -> str:
    r = ctx.result(key)
    return f"measured in this run: `{r.extra.get('command', r.source.describe())}`"


def _report_png(key: str, name: str):
    """The run's ``rig report`` figure ``name``, drawn straight into DIR/figures/."""
    return lambda ctx, row: ctx.run(key).plot(name, ctx.out / "figures" / row.picture_name)


# ---- ch. 3: delay-tolerant path tracking

def _sweep_point(rows: list[dict], lateral: str, delay: float) -> dict:
    dax = next(k for k in rows[0] if k.startswith("delay:"))
    return next(r for r in rows if r.get("lateral") == lateral and abs(float(r[dax]) - delay) < 1e-9)


def check_3_10(ctx: Context) -> Outcome:
    from rig.sweep import check_delay_tolerance
    rows = ctx.data("latency_sweep")
    pid, cdob, cdob0 = (_sweep_point(rows, "pid", 0.3), _sweep_point(rows, "cdob_pid", 0.3),
                        _sweep_point(rows, "cdob_pid", 0.0))
    t, e = ctx.folder(ctx.result("latency_sweep").out / Path(pid["run_dir"]).name).lateral_error()
    early = pid_fails_early(t, e, LANE_LIMIT_M, 10.0, bool(pid.get("diverged")))
    ok, lines = check_delay_tolerance(rows)
    held = Check(ok and cdob["max_lateral_error_m"] <= LANE_LIMIT_M,
                 f"CDOB+PID at 0.3 s: max {cdob['max_lateral_error_m']:.3f} m / "
                 f"RMS {cdob['rms_lateral_error_m']:.3f} m "
                 f"(at 0 s: {cdob0['max_lateral_error_m']:.3f} m)", "; ".join(lines) if not ok else
                 ("" if cdob["max_lateral_error_m"] <= LANE_LIMIT_M else "CDOB+PID leaves its lane"),
                 {"cdob_max_error_m": cdob["max_lateral_error_m"], "cdob0_max_error_m": cdob0["max_lateral_error_m"],
                  "pid_max_error_m": pid["max_lateral_error_m"]})
    chk = all_of(early, held)
    return Outcome(chk.value, _measured(ctx, "latency_sweep") + " (lockstep; FMU plant over CAN/UDP)", chk)


def realtime_note(summary: dict) -> str:
    """For a real-time run that went wrong: how far its processes fell behind the wall clock."""
    import os
    rates = {k: c.get("deadline_miss_rate") for k, c in (summary.get("clocks") or {}).items()
             if c.get("deadline_miss_rate") is not None}
    if not rates or max(rates.values()) <= 0.1:
        return ""
    worst = max(rates, key=rates.get)
    return (f" (real time not held on this machine: {worst} missed {100 * rates[worst]:.0f} % of its deadlines; "
            f"load average now {os.getloadavg()[0]:.1f})")


def check_3_11(ctx: Context) -> Outcome:
    run = ctx.run("lane_change_cdob_pid_0.3s_realtime")
    s = run.summary
    lat = s.get("lateral") or {}
    misses = s.get("deadline_misses") or {}
    mx = lat.get("max_abs_error_m")
    ok = s.get("verdict") == "pass" and mx is not None and mx <= LANE_LIMIT_M
    chk = Check(ok, f"verdict {s.get('verdict')}; max {fmt(mx, 'm', 3)} / RMS {fmt(lat.get('rms_error_m'), 'm', 3)}; "
                    f"deadline misses {', '.join(f'{k} {v}' for k, v in sorted(misses.items()))}",
                "" if ok else f"verdict {s.get('verdict')}: {s.get('reason')}" + realtime_note(s),
                {"max_lateral_error_m": mx, "rms_lateral_error_m": lat.get("rms_error_m"), "deadline_misses": misses})
    return Outcome(chk.value, _measured(ctx, "lane_change_cdob_pid_0.3s_realtime") + " (real time, wall-clock 100 Hz)",
                   chk)


# ---- 4.3.1: the unicycle CLF-CBF-QP

def check_4_9_unicycle(ctx: Context) -> Outcome:
    d = ctx.data("unicycle_fig4_9")
    sim = d["sim"]
    safe = Check(bool(sim.min_h.min() > 0 and sim.fallback.sum() == 0),
                 f"least barrier value {sim.min_h.min():.3f} (> 0: no overlap), {int(sim.fallback.sum())} fallbacks; "
                 f"least speed {sim.command[:, 0].min():.2f} m/s",
                 "the ellipses overlap or the QP fell back", {"min_h": float(sim.min_h.min())})
    dev = deviates_and_returns(sim.t_s, sim.cross_track_m, 0.5, 0.1)
    chk = all_of(safe, dev)
    return Outcome(chk.value, _measured(ctx, "unicycle_fig4_9"), chk)


def check_4_9_report_unicycle(ctx: Context) -> Outcome:
    d = ctx.data("report_unicycle_fig4_9")
    sim = d["sim"]
    t = sim.t_s
    broke, sat = d["saturation_broke_barrier"], d["saturated_steps"]
    safe = Check(bool(sim.min_h.min() > 0 and sim.fallback.sum() == 0 and broke == 0),
                 f"least barrier value {sim.min_h.min():.3f} (> 0: no overlap), {int(sim.fallback.sum())} fallbacks, "
                 f"{sat} saturated steps, {broke} with a barrier row broken by the saturation; least speed "
                 f"{sim.command[t >= 1.0, 0].min():.2f} m/s",
                 "the ellipses overlap, the QP fell back or the saturation after it broke a barrier row",
                 {"min_h": float(sim.min_h.min()), "saturated_steps": sat, "saturation_broke_barrier": broke})
    dev = deviates_and_returns(t, sim.cross_track_m, 1.0, 0.1)
    gap = _obstacle_gap(sim)
    k = int(np.argmax(sim.cross_track_m))
    off = sim.cross_track_m > 0.5
    far = float(gap[off].max()) if off.any() else 0.0
    near = Check(bool(far <= DEVIATION_NEAR_M),
                 f"more than 0.5 m off the B-spline only with the obstacle's centre within {far:.1f} m "
                 f"({gap[k]:.1f} m at the largest deviation)",
                 f"it is off the path with the obstacle's centre {far:.1f} m away (> {DEVIATION_NEAR_M:g} m): "
                 f"not because of it", {"obstacle_distance_at_max_deviation_m": float(gap[k]),
                                        "obstacle_distance_max_while_off_path_m": far})
    chk = all_of(safe, dev, near)
    return Outcome(chk.value, _measured(ctx, "report_unicycle_fig4_9"), chk)


def _obstacle_gap(sim) -> np.ndarray:
    return np.array([math.hypot(obs[0].x_m - x[0], obs[0].y_m - x[1]) if obs else math.inf
                     for x, obs in zip(sim.state, sim.obstacles)])


def _heading_check(ctx: Context, key: str) -> Check:
    d = ctx.data(key)
    sim = d["sim"]
    t = sim.t_s
    dev = np.abs(np.degrees(wrap_angle(sim.state[:, 2] - d["path_heading_rad"])))
    k = int(np.argmax(dev))
    gap = _obstacle_gap(sim)
    near = gap <= NEAR_OBSTACLE_M
    end = float(dev[t >= t[-1] - 2.0].max())
    why = []
    if dev.max() > 30.0:
        why.append(f"the heading leaves the path's direction by {dev.max():.1f} deg (> 30)")
    if not near[k]:
        why.append(f"the largest deviation is at {t[k]:.1f} s, with the obstacle {gap[k]:.1f} m away "
                   f"(not while avoiding it, within {NEAR_OBSTACLE_M:g} m)")
    if end > 2.0:
        why.append(f"{end:.1f} deg off the path's direction over the last 2 s (> 2)")
    span = (float(t[near][0]), float(t[near][-1])) if near.any() else None
    return Check(not why, f"largest heading deviation {dev.max():.1f} deg at {t[k]:.1f} s of {t[-1]:.1f} s "
                          f"(obstacle centre {gap[k]:.1f} m away; within {NEAR_OBSTACLE_M:g} m from "
                          f"{fmt(span and span[0], 's', 1)} to {fmt(span and span[1], 's', 1)}); "
                          f"{end:.2f} deg over the last 2 s", "; ".join(why),
                 {"max_heading_deviation_deg": float(dev.max()), "at_s": float(t[k]), "end_deviation_deg": end,
                  "obstacle_distance_at_max_m": float(gap[k])})


def check_4_10(ctx: Context) -> Outcome:
    chk = _heading_check(ctx, "unicycle_fig4_9")
    return Outcome(chk.value, _measured(ctx, "unicycle_fig4_9"), chk)


YAW_RATE_STEP_MAX_RADPS = 0.15   # fig. 4.10 "stable steering": no chattering of w from one 10 ms step to the next


def check_4_10_report(ctx: Context) -> Outcome:
    sim = ctx.data("report_unicycle_fig4_9")["sim"]
    w = sim.command[:, 1]
    step = float(np.abs(np.diff(w)).max()) if len(w) > 1 else 0.0
    turns = int(np.count_nonzero(np.diff(np.sign(w[np.abs(w) > 0.05])) != 0))
    smooth = Check(step < YAW_RATE_STEP_MAX_RADPS,
                   f"yaw rate within {np.abs(w).max():.2f} rad/s, changing by at most {step:.3f} rad/s per "
                   f"{sim.t_s[1] - sim.t_s[0]:.2f} s step, {turns} reversals",
                   f"the yaw rate chatters ({step:.2f} rad/s in one step, >= {YAW_RATE_STEP_MAX_RADPS:g})",
                   {"max_yaw_rate_step_radps": step, "yaw_rate_reversals": turns})
    chk = all_of(_heading_check(ctx, "report_unicycle_fig4_9"), smooth)
    return Outcome(chk.value, _measured(ctx, "report_unicycle_fig4_9"), chk)


def check_4_9_rig(ctx: Context) -> Outcome:
    run = ctx.run("fig4_9")
    s = run.summary
    t, e = run.lateral_error()
    safe = Check(not s["collision"] and (s["min_distance_m"] or 0) >= 2.0 and bool(s["ego_finished"]),
                 run.safety_outcome(), f"{s['verdict']}: {s['reason']}")
    dev = deviates_and_returns(t, e, 0.5, 0.3)
    v = run.view.speed[0].v if run.view.speed else np.array([np.nan])
    chk = all_of(safe, dev, Check(True, f"least speed {np.nanmin(v):.2f} m/s"))
    return Outcome(chk.value, _measured(ctx, "fig4_9"), chk)


# ---- training curves (figs. 4.11, 4.22)

def _last_episodes(ctx: Context, train_key: str, card_key: str) -> tuple[dict, str, "object | None"]:
    """(last-100-episode numbers, source words, episodes table or None)."""
    import csv
    if ctx.retrain and ctx.has(train_key):
        res = ctx.result(train_key)
        with open(res.out / "episodes.csv", newline="") as f:
            eps = list(csv.DictReader(f))
        last = eps[-100:]
        num = lambda k: float(np.mean([float(r[k]) for r in last]))
        stats = {"mean_reward": num("reward"), "mean_steps": num("steps"), "success_rate": num("success"),
                 "collision_rate": num("collision"), "episodes": len(eps), "steps": int(float(eps[-1]["end_step"]))}
        return stats, _measured(ctx, train_key), eps
    card, folder = ctx.data(card_key), _artefact_folder(ctx, card_key)
    tr = card["training"]
    stats = {**tr["last_100_episodes"], "episodes": tr["episodes"], "steps": tr["steps"]}
    eps = None
    if (folder / "episodes.csv").is_file():   # shipped with the artefacts trained to the report's schedule
        with open(folder / "episodes.csv", newline="") as f:
            eps = list(csv.DictReader(f))
    return stats, (f"read from the shipped artefact {_rel(folder)}/model_card.json "
                   f"(`{card.get('command', '')}`)"), eps


def _artefact_folder(ctx: Context, card_key: str) -> Path:
    """The shipped agent's folder (ecu/policies/NAME: NAME may differ from the task it was trained on)."""
    return ctx.result(card_key).source.folder


def _rel(folder: Path) -> str:
    from .sources import REPO
    try:
        return str(folder.relative_to(REPO))
    except ValueError:
        return str(folder)


def check_4_11_reward(train_key: str, card_key: str):
    return lambda ctx: _reward_at_end(ctx, train_key, card_key)


def _reward_at_end(ctx: Context, train_key: str, card_key: str) -> Outcome:
    st, source, _ = _last_episodes(ctx, train_key, card_key)
    per_step = st["mean_reward"] / max(st["mean_steps"], 1e-9)
    ok = st["mean_reward"] >= 0.0 and per_step >= 0.0
    greedy = _greedy_eval(ctx, train_key, card_key)
    chk = Check(ok, f"{st['steps']} steps, {st['episodes']} episodes; last 100 episodes: mean reward "
                    f"{st['mean_reward']:.2f} over {st['mean_steps']:.1f} steps ({per_step:.2f} per step), success "
                    f"{100 * st['success_rate']:.0f} %, collisions {100 * st['collision_rate']:.0f} %" + greedy,
                "" if ok else f"the reward at the end of training is {st['mean_reward']:.2f} per episode "
                              f"({per_step:.2f} per step), not near +0.5", st)
    return Outcome(chk.value, source, chk)


def _greedy_eval(ctx: Context, train_key: str, card_key: str) -> str:
    """The greedy policy's evaluation beside the training curve (training episodes explore at epsilon
    0.05 to the end, and each exploring move into a wall or the obstacle costs -300)."""
    folder = ctx.result(train_key).out if ctx.retrain and ctx.has(train_key) else _artefact_folder(ctx, card_key)
    try:
        ev = json.loads((folder / "eval_cbf.json").read_text())["summary"]
    except (OSError, ValueError, KeyError):
        return ""
    return (f"; the greedy policy on {ev['episodes']} held-out seeds: success {100 * ev['success_rate']:.0f} %, "
            f"{ev['collisions']} collisions, mean reward {ev['mean_reward']:.2f} over {ev['mean_steps']:.1f} moves "
            f"({ev['mean_reward'] / max(ev['mean_steps'], 1e-9):.2f} per move; {folder.name}/eval_cbf.json)")


def check_4_11_loss_q(train_key: str, card_key: str):
    def check(ctx: Context) -> Outcome:
        return _loss_q(ctx, train_key, card_key)
    return check


def _loss_q(ctx: Context, train_key: str, card_key: str) -> Outcome:
    import csv
    if ctx.retrain and ctx.has(train_key):
        path, source = ctx.result(train_key).out / "learning.csv", _measured(ctx, train_key)
    else:
        card = ctx.data(card_key)
        path = _artefact_folder(ctx, card_key) / "learning.csv"
        source = f"read from the shipped artefact {_rel(path.parent)}/learning.csv (`{card.get('command', '')}`)"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    step = np.array([float(r["env_step"]) for r in rows])
    loss = np.array([float(r["loss_mean"]) for r in rows])
    q = np.array([float(r["mean_q"]) for r in rows])
    first = float(np.mean(loss[step <= step[0] + 10_000]))
    late = step >= 100_000
    loss_late, q_late = float(np.mean(loss[late])), float(np.mean(q[late]))
    why = []
    if not loss_late < 0.5 * first:
        why.append(f"the loss after 100k steps ({loss_late:.2f}) is not below half its first-10k mean ({first:.2f})")
    if not 10.0 <= q_late <= 30.0:
        why.append(f"mean Q after 100k steps is {q_late:.2f}, not about 20 (10-30)")
    chk = Check(not why, f"loss: first 10k steps {first:.2f}, after 100k {loss_late:.2f}; "
                         f"mean Q after 100k {q_late:.2f}",
                "; ".join(why), {"loss_first": first, "loss_after_100k": loss_late, "mean_q_after_100k": q_late})
    return Outcome(chk.value, source, chk)


# ---- figs. 4.12-4.13: the report's grid agent over the CLF-CBF-QP

def _grid_demo(d: dict) -> dict:
    """The episode the figures show: of the successful ones, the one whose obstacle came closest."""
    ok = [e for e in d["episodes"] if e["success"]] or d["episodes"]
    return min(ok, key=lambda e: min(abs(a[0] - b[0]) + abs(a[1] - b[1])
                                     for a, b in zip(e["cells"], e["obstacle_cells"])))


def check_4_12(ctx: Context) -> Outcome:
    d = ctx.data("grid_report_agent")
    eps = d["episodes"]
    n, succ = len(eps), sum(e["success"] for e in eps)
    coll = sum(e["collision"] for e in eps)
    left = all(e["cells"][0][0] == 0 for e in eps)
    demo = _grid_demo(d)
    gap = min(abs(a[0] - b[0]) + abs(a[1] - b[1]) for a, b in zip(demo["cells"], demo["obstacle_cells"]))
    ok = succ >= 0.9 * n and coll == 0 and left
    value = (f"{succ}/{n} held-out episodes reach the goal on the right from the left edge, {coll} collisions, "
             f"{sum(e['blocked_moves'] for e in eps)} moves stopped by the barriers; mean "
             f"{np.mean([e['moves'] for e in eps]):.1f} moves; shown: seed {demo['seed']}, {demo['moves']} moves, "
             f"the obstacle {gap} cell(s) away at the closest")
    why = [] if ok else [f"{succ}/{n} reach the goal (criterion >= 90 %)" if succ < 0.9 * n else "",
                         f"{coll} collisions" if coll else "", "" if left else "not every start is on the left edge"]
    return Outcome(value, _measured(ctx, "grid_report_agent"),
                   Check(ok, value, "; ".join(w for w in why if w),
                         {"episodes": n, "successes": succ, "collisions": coll}))


def _cross_track_m(xy: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Each point's distance to the polyline through ``centres``."""
    if len(centres) < 2:
        return np.linalg.norm(xy - centres[0], axis=1)
    a, b = centres[:-1], centres[1:]
    ab = b - a
    L2 = np.maximum((ab ** 2).sum(axis=1), 1e-12)
    t = np.clip(((xy[:, None, :] - a[None]) * ab[None]).sum(axis=2) / L2[None], 0.0, 1.0)
    near = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(xy[:, None, :] - near, axis=2).min(axis=1)


def check_4_13(ctx: Context) -> Outcome:
    d = ctx.data("grid_report_agent")
    eps = d["episodes"]
    limit = GRID_TRACK_LIMIT_CELLS * d["cell_size_m"]
    worst = max(float(_cross_track_m(e["trajectory"][:, 1:3], e["centres"]).max()) for e in eps)
    min_h = min(e["min_h"] for e in eps)
    coll = sum(e["collision"] for e in eps)
    ends = sum(e["success"] for e in eps)
    ok = worst <= limit and min_h >= -1e-3 and coll == 0
    value = (f"over {len(eps)} episodes the driven path stays within {worst:.2f} m of the cell-to-cell segments "
             f"(limit {limit:g} m), least barrier value {min_h:.3f}, {coll} collisions, {ends} reach the goal")
    why = "; ".join(w for w in (f"{worst:.2f} m off the segments (> {limit:g} m)" if worst > limit else "",
                                f"least barrier value {min_h:.3f} < 0" if min_h < -1e-3 else "",
                                f"{coll} collisions" if coll else "") if w)
    return Outcome(value, _measured(ctx, "grid_report_agent"),
                   Check(ok, value, why, {"max_cross_track_m": worst, "min_h": min_h, "collisions": coll}))


def check_4_22_level(card_key: str = "card_lane3_report", train_key: str = "train_lane3"):
    """``train_key`` "" : always the shipped card (a row about that artefact, --retrain or not)."""
    return lambda ctx: _lane3_level(ctx, card_key, train_key)


def _lane3_level(ctx: Context, card_key: str, train_key: str) -> Outcome:
    st, source, _ = _last_episodes(ctx, train_key, card_key)
    ok = st["mean_reward"] > 0.0 and st["success_rate"] >= 0.9
    chk = Check(ok, f"{st['steps']} steps, {st['episodes']} episodes; last 100 episodes: mean reward "
                    f"{st['mean_reward']:.1f}, {st['mean_steps']:.0f} steps, success {100 * st['success_rate']:.0f} %, "
                    f"collisions {100 * st['collision_rate']:.0f} %",
                "" if ok else "the last 100 training episodes do not stay at a high reward", st)
    return Outcome(chk.value, source, chk)


def check_4_22_episodes(ctx: Context) -> Outcome:
    st, source, eps = _last_episodes(ctx, "train_lane3", "card_lane3_report")
    if eps is not None:
        r = np.array([float(e["reward"]) for e in eps])
        mean100 = np.convolve(r, np.ones(100) / 100, mode="valid")
        above = np.nonzero(mean100 > 0)[0]
        rise = int(above[0]) + 100 if len(above) else None
        level = np.nonzero(mean100 >= 0.9 * mean100[-1])[0] if len(mean100) else np.array([], int)
        at90 = int(level[0]) + 100 if len(level) else None
        value = (f"the 100-episode mean reward first exceeds 0 at episode {rise}" if rise else
                 "the 100-episode mean reward never exceeds 0") + \
            (f"; it reaches 90 % of its final level ({mean100[-1]:.1f}) at episode {at90} of {len(eps)}"
             if at90 else "")
    else:
        rise = st["episodes"] if st["mean_reward"] > 0 else None
        value = (f"trained {st['episodes']} episodes in all; its last-100 mean reward ({st['mean_reward']:.1f}) is "
                 f"above 0, so it rose by episode {st['episodes']}" if rise else
                 f"trained {st['episodes']} episodes; the reward never rose above 0")
    ok = rise is not None and 1500 <= rise <= 3500
    why = "" if ok else ("the reward never rises above 0" if rise is None else
                         f"the rise comes by episode {rise}, not after about 2500 (1500-3500)")
    return Outcome(value, source, Check(ok, value, why, {"rise_episode": rise, "episodes": st["episodes"]}))


def _compose(paths: list, titles: list[str], out, suptitle: str):
    import matplotlib.image as mpimg
    from rig.report.plotting import new_figure
    fig = new_figure(5.0 * len(paths), 4.2)
    axes = fig.subplots(1, len(paths))
    for ax, p, t in zip(np.atleast_1d(axes), paths, titles):
        ax.imshow(mpimg.imread(str(p)))
        ax.set_axis_off()
        ax.set_title(t, fontsize=9)
    fig.suptitle(suptitle, fontsize=10)
    fig.savefig(out)
    return out


def _curves_picture(train_key: str, card_key: str, names: tuple[str, ...], what: str):
    def draw(ctx: Context, row: Row):
        if ctx.retrain and ctx.has(train_key):
            folder, src = ctx.result(train_key).out, "rig train (this run)"
        else:
            folder, src = _artefact_folder(ctx, card_key), "shipped artefact"
        return _compose([folder / f"{n}.png" for n in names], list(names), ctx.out / "figures" / row.picture_name,
                        f"{what}: {folder.name} ({src})")
    return draw


# ---- 4.3.2: the HOCLF-HOCBF-QP on the single-track model (figs. 4.15-4.19)

def _tracking(run, max_error_m: float) -> Check:
    s = run.summary
    lat = s.get("lateral") or {}
    mx = lat.get("max_abs_error_m")
    ok = mx is not None and mx <= max_error_m and bool(s.get("ego_finished")) and not s.get("collision")
    return Check(ok, f"max lateral error {fmt(mx, 'm', 3)}, RMS {fmt(lat.get('rms_error_m'), 'm', 3)}; "
                     f"route {'finished' if s.get('ego_finished') else 'NOT finished'}; "
                     f"{(s.get('ecu') or {}).get('safety_interventions', 0)} intervening frames",
                 "" if ok else (f"max lateral error {fmt(mx, 'm', 3)} (> {max_error_m:g} m)" if mx is not None and
                                mx > max_error_m else f"{s.get('verdict')}: {s.get('reason')}"),
                 {"max_lateral_error_m": mx, "rms_lateral_error_m": lat.get("rms_error_m")})


def check_4_15(key: str):
    def check(ctx: Context) -> Outcome:
        chk = _tracking(ctx.run(key), 0.3)
        return Outcome(chk.value, _measured(ctx, key), chk)
    return check


def _passes(run, vru_ids: list[int] | None = None) -> Check:
    s = run.summary
    vrus = s.get("vru") or {}
    ids = vru_ids if vru_ids is not None else sorted(int(k) for k in vrus)
    dists = {i: (vrus.get(str(i)) or {}).get("min_distance_m") for i in ids}
    close = [i for i, d in dists.items() if d is None or d < 2.0]
    ok = not s.get("collision") and not close and bool(s.get("ego_finished"))
    why = []
    if s.get("collision"):
        why.append("a collision")
    if close:
        why.append("closer than 2 m to " + ", ".join(f"VRU {i} ({fmt(dists[i], 'm')})" for i in close))
    if not s.get("ego_finished"):
        why.append(f"the route is not finished ({s.get('reason')})")
    return Check(ok, run.safety_outcome() + ("; per VRU " + ", ".join(f"{i}: {fmt(d, 'm')}" for i, d in dists.items())
                                             if len(dists) > 1 else ""), "; ".join(why),
                 {"min_distance_m": s.get("min_distance_m"), "collision": s.get("collision")})


def check_avoid_and_rejoin(key: str):
    def check(ctx: Context) -> Outcome:
        run = ctx.run(key)
        t, e = run.lateral_error()
        chk = all_of(_passes(run), deviates_and_returns(t, e, 1.0, 0.3))
        return Outcome(chk.value, _measured(ctx, key), chk)
    return check


def check_4_17(key: str):
    def check(ctx: Context) -> Outcome:
        chk = _passes(ctx.run(key), [1, 2, 3])
        return Outcome(chk.value, _measured(ctx, key), chk)
    return check


def _vru1_distance(run) -> tuple[np.ndarray, np.ndarray]:
    c = run.view.vrus[1]
    return c.t_s, c.distance_m


def check_4_19(ctx: Context) -> Outcome:
    t, d = _vru1_distance(ctx.run("fig4_18_report_ctrl"))
    chk = one_closest_approach(t, d, 2.0)
    return Outcome(chk.value, _measured(ctx, "fig4_18_report_ctrl"), chk)


def check_4_19_time(ctx: Context) -> Outcome:
    t, d = _vru1_distance(ctx.run("fig4_18_report_ctrl"))
    k = int(np.nanargmin(d))
    chk = time_in_window(float(t[k]), (1.0, 3.0), "the minimum distance")
    return Outcome(chk.value, _measured(ctx, "fig4_18_report_ctrl"), chk)


def check_4_20(ctx: Context) -> Outcome:
    run = ctx.run("fars230_merge_no_safety")
    s = run.summary
    hit = [e for _, e in run.view.events if e.get("event") == "collision"]
    who = (hit[0].get("detail") or {}).get("actor_id") if hit else None
    kind = run.view.actors[who].kind if who in run.view.actors else "?"
    ok = bool(s.get("collision")) and kind == "bicyclist"
    t = (hit[0].get("detail") or {}).get("t_s") if hit else None
    what = f"collision with the {kind} at {fmt(t, 's')}" if hit else \
        f"no collision, min distance {fmt(s.get('min_distance_m'), 'm')}"
    chk = Check(ok, f"verdict {s.get('verdict')}: {what}",
                "" if ok else "path following alone does not run into the bicyclist", {"collision": s.get("collision")})
    return Outcome(chk.value, _measured(ctx, "fars230_merge_no_safety"), chk)


# ---- the hierarchical controller (figs. 4.23, 4.24)

def _lanes(run) -> tuple[list[tuple[float, int]], int]:
    params = ((run.view.config.get("scenario") or {}).get("ecu") or {}).get("params") or {}
    width = float((params.get("decision") or {}).get("lane_width_m") or 4.0)
    t, off = run.series("/telemetry/ecu", "decision_lane_offset_m")
    seq = lane_sequence(t, off, width)
    return seq, len(seq) - 1


def check_highway(key: str, steps: int):
    def check(ctx: Context) -> Outcome:
        run = ctx.run(key)
        s = run.summary
        seq, n = _lanes(run)
        lanes = [lane for _, lane in seq]
        shape = out_and_back(lanes, steps)
        safe = Check(not s.get("collision") and bool(s.get("ego_finished")),
                     f"verdict {s.get('verdict')}, {'COLLISION' if s.get('collision') else 'no collision'}, "
                     f"{s.get('sim_time_s')} s, route {'finished' if s.get('ego_finished') else 'NOT finished'}",
                     f"{s.get('verdict')}: {s.get('reason')}")
        seq_txt = " -> ".join(f"{lane} ({tt:.1f} s)" for tt, lane in seq)
        move = Check(shape, f"{n} lane change(s), decided lane offsets/width: {seq_txt}",
                     "" if shape else f"no {steps} consecutive lane change(s) one way and {steps} back",
                     {"lane_sequence": seq})
        chk = all_of(safe, move)
        return Outcome(chk.value, _measured(ctx, key), chk)
    return check


# ---- 4.3.2 computation time

def _update_times(ctx: Context, keys: list[str], field: str) -> tuple[np.ndarray, list[str]]:
    vals, used = [], []
    for k in keys:
        if not ctx.has(k):
            continue
        _, v = ctx.run(k).series("/telemetry/ecu", field)
        v = v[np.isfinite(v)]
        if len(v):
            vals.append(v)
            used.append(k)
    return (np.concatenate(vals) if vals else np.array([])), used


def _cycle_ms(ctx: Context, key: str) -> float:
    t, _ = ctx.run(key).series("/telemetry/ecu", "speed_mps")
    return float(np.median(np.diff(t)) * 1e3)


def _timing_check(us: np.ndarray, budget_us: float, cycle_ms: float, what: str) -> Check:
    import os
    if not len(us):
        return Check(False, f"no {what} recorded", f"no {what} recorded")
    mean = float(us.mean())
    load = os.getloadavg()
    ok = mean <= budget_us
    return Check(ok, f"{what}: mean {mean / 1e3:.3f} ms ({100 * mean / 1e3 / cycle_ms:.1f} % of the {cycle_ms:.0f} ms "
                     f"cycle), median {np.median(us) / 1e3:.3f} ms, p99 {np.percentile(us, 99) / 1e3:.3f} ms, "
                     f"{len(us)} steps; load average now {load[0]:.1f}",
                 "" if ok else f"the mean {mean / 1e3:.3f} ms is above {budget_us / 1e3:.2f} ms "
                               f"(median {np.median(us) / 1e3:.3f} ms: the mean carries the steps pre-empted on "
                               f"this shared 2-core machine, load average {load[0]:.1f})",
                 {"mean_us": mean, "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                  "steps": int(len(us)), "cycle_ms": cycle_ms, "load_average": load[0]})


REPORT_CTRL_RUNS = ["lane_change_report_ctrl", "fig4_16_report_ctrl", "fig4_17_report_ctrl", "fig4_18_report_ctrl"]


def check_timing_hoclf(ctx: Context) -> Outcome:
    us, used = _update_times(ctx, REPORT_CTRL_RUNS, "safety_update_time_us")
    chk = _timing_check(us, 660.0, _cycle_ms(ctx, used[0]) if used else 10.0,
                        "the report's HOCLF-HOCBF-QP, whole update per step")
    return Outcome(chk.value, "measured in this run: ECU telemetry `safety_update_time_us` of " + ", ".join(used), chk)


def check_timing_hocbf(ctx: Context) -> Outcome:
    us, used = _update_times(ctx, ["highway3"], "safety_solve_time_us")
    chk = _timing_check(us, 660.0, _cycle_ms(ctx, "highway3"), "hocbf_qp solve per step (the solve only)")
    return Outcome(chk.value, "measured in this run: ECU telemetry `safety_solve_time_us` of " + ", ".join(used), chk)


def check_timing_ddqn(ctx: Context) -> Outcome:
    from ecu.main import DECISION_PERIOD_FRAMES
    d = ctx.data("policy_timing")
    period_ms = DECISION_PERIOD_FRAMES * 10.0
    ok = d["mean_us"] <= 600.0
    share = 100 * d["mean_us"] / 1e3 / period_ms
    chk = Check(ok, f"numpy policy ({d['task']}): mean {d['mean_us']:.1f} us ({share:.3f} % "
                    f"of the {period_ms:.0f} ms decision cycle, every {DECISION_PERIOD_FRAMES} ECU frames), median "
                    f"{d['median_us']:.1f} us, p99 {d['p99_us']:.1f} us over {d['decisions']} decisions",
                "" if ok else f"the mean {d['mean_us']:.1f} us is above 600 us",
                {k: d[k] for k in ("mean_us", "median_us", "p99_us", "decisions")} | {"decision_period_ms": period_ms})
    return Outcome(chk.value, _measured(ctx, "policy_timing") + " (ecu/main.py DECISION_PERIOD_FRAMES for the rate)",
                   chk)


def draw_timing(ctx: Context, row: Row):
    from rig.report.plotting import new_figure
    fig = new_figure(8.0, 3.8)
    ax = fig.subplots()
    us, used = _update_times(ctx, REPORT_CTRL_RUNS, "safety_update_time_us")
    if len(us):
        ax.hist(np.clip(us / 1e3, 0, 5.0), bins=100, color="#1f5fbf", alpha=0.8,
                label=f"report_hoclf_hocbf_qp update per step ({len(us)} steps of {len(used)} run(s); clipped at 5 ms)")
        ax.axvline(us.mean() / 1e3, color="#1f5fbf", ls=":", label=f"its mean {us.mean() / 1e3:.3f} ms")
    ax.axvline(0.66, color="#d62828", ls="--", label="report: 0.66 ms per step (Gurobi, Colab)")
    ax.set_yscale("log")
    ax.set_xlabel("time per 10 ms ECU step [ms]")
    ax.set_ylabel("steps")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("sec. 4.3.2: low-level controller time per step", fontsize=10)
    out = ctx.out / "figures" / row.picture_name
    fig.savefig(out)
    return out


# ---- ch. 5: crosswalk agent, VVE

def _crosswalk(run) -> Check:
    s = run.summary
    cws = s.get("crosswalks") or []
    stopped = bool(cws) and all(c.get("stopped_before") for c in cws)
    entered = any(c.get("entered_while_occupied") for c in cws)
    v = run.view.speed[0]
    prof = speed_profile(v.t_s, v.v, 15.0, 1.0)
    stop_ok = stopped and not entered and prof["stop_t_s"] is not None and not s.get("collision")
    why = []
    if not stop_ok:
        why.append("it does not stop short of the occupied crosswalk" if not stopped else
                   "it entered the occupied crosswalk" if entered else f"{s.get('verdict')}: {s.get('reason')}")
    if not prof["monotonic"]:
        why.append(f"the speed rises again by {prof['max_rise_mps']:.2f} m/s on the way down (> 0.3)")
    return Check(not why, f"standstill at {fmt(prof['stop_t_s'], 's')} "
                          f"{'short of the crosswalk' if stopped else 'NOT short of the crosswalk'}, "
                          f"{'ON it while occupied' if entered else 'never on it while occupied'}; min distance "
                          f"{fmt(s.get('min_distance_m'), 'm')}; largest rise on the way down "
                          f"{prof['max_rise_mps']:.2f} m/s", "; ".join(why), prof)


def check_crosswalk_stop(key: str):
    def check(ctx: Context) -> Outcome:
        run = ctx.run(key)
        chk = _crosswalk(run)
        if ctx.result(key).source.realtime:
            misses = run.summary.get("deadline_misses") or {}
            chk.value += "; deadline misses " + ", ".join(f"{k} {v}" for k, v in sorted(misses.items()))
            if not chk.ok:
                chk.why += realtime_note(run.summary)
        return Outcome(chk.value, _measured(ctx, key), chk)
    return check


def check_crosswalk_profile(key: str, hold: bool):
    def check(ctx: Context) -> Outcome:
        run = ctx.run(key)
        v = run.view.speed[0]
        p = speed_profile(v.t_s, v.v, 15.0, 1.0)
        why = []
        if hold and not p["hold_ok"]:
            why.append(f"it holds 15 m/s for {p['hold_s']:.2f} s only (needs >= 1 s)")
        harder = p["max_decel_low_speed_mps2"] > p["max_decel_high_speed_mps2"]
        if not harder:
            why.append("it does not brake harder at low speed")
        chk = Check(not why, (f"holds 15 m/s for {p['hold_s']:.2f} s; " if hold else "")
                    + f"largest deceleration {p['max_decel_low_speed_mps2']:.2f} m/s^2 below 7.5 m/s, "
                      f"{p['max_decel_high_speed_mps2']:.2f} m/s^2 above", "; ".join(why), p)
        return Outcome(chk.value, _measured(ctx, key), chk)
    return check


def check_ttz(key: str, gap: bool):
    def check(ctx: Context) -> Outcome:
        run = ctx.run(key)
        parts = []
        for vid, c in sorted(run.view.vrus.items()):
            name = f"pedestrian {vid}"
            parts.append(ttz_gap_mostly_above(c.ttz_ego_s, c.ttz_vru_s, name) if gap
                         else ttz_stays_above(c.ttz_ego_s, c.ttz_vru_s, name))
        chk = all_of(*parts) if parts else Check(False, "no VRU", "no VRU in the run")
        return Outcome(chk.value, _measured(ctx, key) + " (times to zone as the world records them)", chk)
    return check


def _vve_consistency(run) -> Check:
    from rig.report import load_vve, vve_figures
    vv = load_vve(run.view)
    fx = vve_figures(run.view, vv) if vv is not None else {}
    diff, dev = fx.get("path_length_difference_pct"), fx.get("yaw_difference_max_deviation_deg")
    ok = diff is not None and dev is not None and diff <= 0.1 and dev <= 0.05
    return Check(ok, f"{fx.get('fixes_paired', 0)} fixes: real {fmt(fx.get('real_path_length_m'), 'm', 1)} vs virtual "
                     f"{fmt(fx.get('virtual_path_length_m'), 'm', 1)} ({fmt(diff, '%', 4)}), yaw offset "
                     f"{fmt(fx.get('yaw_difference_mean_deg'), 'deg', 3)} +- {fmt(dev, 'deg', 4)}",
                 "" if ok else "the real and virtual paths differ", {k: fx.get(k) for k in (
                     "fixes_paired", "path_length_difference_pct", "yaw_difference_mean_deg",
                     "yaw_difference_max_deviation_deg")})


def check_5_16_closed_loop(ctx: Context) -> Outcome:
    run = ctx.run("vve_closed_loop_fig4_16")
    t, e = run.lateral_error()
    chk = all_of(_passes(run), deviates_and_returns(t, e, 2.0, 0.3), _vve_consistency(run))
    return Outcome(chk.value, _measured(ctx, "vve_closed_loop_fig4_16"), chk)


VVE_YAW_MEDIAN_S = 1.0      # fig. 5.17: the VVE yaw comes from the RTK fixes (about +-2 deg of noise at 5 m/s)
VVE_TRACKING_LIMIT_M = 0.5   # fig. 5.16 (a): "closely follows the reference path, though small tracking errors"


def check_5_16_lane_change(ctx: Context) -> Outcome:
    run = ctx.run("vve_closed_loop_lane_change")
    _, e = run.lateral_error()
    worst = float(np.nanmax(np.abs(e))) if len(e) else math.nan
    track = Check(worst <= VVE_TRACKING_LIMIT_M, f"pure pursuit within {worst:.3f} m of the planned lane change",
                  f"{worst:.3f} m off the planned path (> {VVE_TRACKING_LIMIT_M:g} m)", {"max_abs_error_m": worst})
    chk = all_of(_passes(run), track, _vve_consistency(run))
    return Outcome(chk.value, _measured(ctx, "vve_closed_loop_lane_change"), chk)


def check_5_16_replay(ctx: Context) -> Outcome:
    run = ctx.run("vve_replay_fars145")
    chk = _vve_consistency(run)
    s = run.summary
    chk.value += f"; verdict {s.get('verdict')}: {s.get('reason')}"
    return Outcome(chk.value, _measured(ctx, "vve_replay_fars145"), chk)


def check_5_17(key: str):
    def check(ctx: Context) -> Outcome:
        from rig.report import load_vve
        run = ctx.run(key)
        ego = load_vve(run.view).ego
        chk = heading_change_in_window(ego.t_s, ego.yaw_rad, (15.0, 23.0), median_s=VVE_YAW_MEDIAN_S)
        return Outcome(chk.value, _measured(ctx, key) + " (the virtual ego's yaw, every tick)", chk)
    return check


# ---- pictures drawn here

def draw_unicycle(which: str, key: str = "unicycle_fig4_9"):
    """Fig. 4.9 (``which`` = "path") or 4.10 ("theta") from an in-process unicycle run: the report's
    variant (its data has ``waypoints_m``: waypoints as blue dots, the B-spline in orange, the
    vehicle in green, the obstacle as a red circle) or the reconstruction (straight path)."""
    def draw(ctx: Context, row: Row):
        from matplotlib.patches import Ellipse
        from rig.report.plotting import COLORS, new_figure
        d = ctx.data(key)
        sim = d["sim"]
        report = "waypoints_m" in d
        k = int(np.argmax(sim.cross_track_m))
        if which == "path" and report:
            fig = new_figure(10.0, 5.0)
            full, zoom = fig.subplots(2, 1, height_ratios=(1.0, 2.8))
            wp = d["waypoints_m"]
            o = sim.obstacles[k][0]
            a, b = d["ego_semi_axes_m"]
            for ax in (full, zoom):
                ax.plot(wp[:, 0], wp[:, 1], "o", ms=5, color="#1f77b4", label="path waypoints", zorder=3)
                ax.plot(d["path_xy"][:, 0], d["path_xy"][:, 1], color="#ff7f0e", lw=1.4, label="fitted B-spline")
                ax.plot(sim.state[:, 0], sim.state[:, 1], color="#2e9a3a", lw=1.8, label="vehicle (unicycle centre)")
                ob = d["obstacle_xy"]
                ax.plot(ob[:, 0], ob[:, 1], color="#d62828", lw=0.8, ls=":", label="obstacle centre (circling)")
                ax.add_patch(Ellipse((o.x_m, o.y_m), 2 * o.semi_major_m, 2 * o.semi_minor_m,
                                     angle=math.degrees(o.yaw_rad), color="#d62828", alpha=0.55,
                                     label=f"obstacle at {sim.t_s[k]:.1f} s (largest deviation)"))
                ax.add_patch(Ellipse(tuple(sim.state[k, :2]), 2 * a, 2 * b, angle=math.degrees(sim.state[k, 2]),
                                     fill=False, ec="#2e9a3a", lw=1.0, label=f"vehicle ellipse at {sim.t_s[k]:.1f} s"))
                ax.set_aspect("equal")
                ax.grid(True, alpha=0.3)
                ax.set_ylabel("y [m]")
            zoom.set_xlim(35.0, 85.0)
            zoom.set_ylim(-1.0, 17.0)
            zoom.set_xlabel("x [m]")
            fig.suptitle("fig. 4.9 (rig): the report's CLF-CBF-QP (report_clf_cbf_unicycle), an obstacle circling "
                         "across the path (below: x 35-85 m)", fontsize=10)
            full.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
            out = ctx.out / "figures" / row.picture_name
            fig.savefig(out)
            return out
        fig = new_figure(9.0, 4.0)
        ax = fig.subplots()
        if which == "path":
            xs = np.linspace(min(sim.state[:, 0].min(), 0), sim.state[:, 0].max(), 50)
            ax.plot(xs, np.zeros_like(xs), "o", ms=2.5, color="#1f77b4", label="path (straight)")
            ax.plot(sim.state[:, 0], sim.state[:, 1], color="#2e9a3a", lw=1.8, label="vehicle (unicycle)")
            ob = d["obstacle_xy"]
            ax.plot(ob[:, 0], ob[:, 1], color="#d62828", lw=0.8, ls=":", label="obstacle centre (circling)")
            o = sim.obstacles[k][0]
            ax.add_patch(Ellipse((o.x_m, o.y_m), 2 * o.semi_major_m, 2 * o.semi_minor_m, angle=math.degrees(o.yaw_rad),
                                 color="#d62828", alpha=0.5, label=f"obstacle at {sim.t_s[k]:.1f} s"))
            ax.plot(*sim.state[k, :2], "o", color=COLORS["ego"])
            ax.set_aspect("equal")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.set_title("fig. 4.9 (rig): the reconstructed CLF-CBF-QP (clf_cbf_unicycle) and an obstacle circling "
                         "across its path", fontsize=10)
        else:
            ax.plot(sim.t_s, np.degrees(sim.state[:, 2]), color="#1f5fbf", lw=1.6, label="heading theta")
            ax.plot(sim.t_s, np.degrees(d["path_heading_rad"]), "k--", lw=0.9, label="path direction")
            near = _obstacle_gap(sim) <= NEAR_OBSTACLE_M
            if near.any():
                ax.axvspan(sim.t_s[near][0], sim.t_s[near][-1], color="#ffd8a8", alpha=0.6,
                           label=f"obstacle centre within {NEAR_OBSTACLE_M:g} m")
            ax.set_xlabel("time [s]")
            ax.set_ylabel("theta [deg]")
            ax.set_title("fig. 4.10 (rig): " + ("the report's CLF-CBF-QP (report_clf_cbf_unicycle)" if report else
                                                 "the reconstructed CLF-CBF-QP (clf_cbf_unicycle)") +
                         ", unicycle heading", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        out = ctx.out / "figures" / row.picture_name
        fig.savefig(out)
        return out
    return draw


def draw_grid_report(which: str):
    """Fig. 4.12 (``which`` = "cells": the agent's cell-to-cell moves in blue, the obstacle's in red)
    or 4.13 ("path": the path the CLF-CBF-QP drove over those moves) of the shown episode."""
    def draw(ctx: Context, row: Row):
        from matplotlib.patches import Rectangle
        from rig.report.plotting import new_figure
        d = ctx.data("grid_report_agent")
        e, s = _grid_demo(d), d["cell_size_m"]
        fig = new_figure(10.5, 4.6)
        ax = fig.subplots()
        for c in range(d["grid_w"] + 1):
            ax.axvline(c * s, color="0.85", lw=0.7)
        for r in range(d["grid_h"] + 1):
            ax.axhline(r * s, color="0.85", lw=0.7)
        gx, gy = d["goal"]
        ax.add_patch(Rectangle((gx * s, gy * s), s, s, color="#8fd18f", alpha=0.7, label="goal"))
        sx, sy = e["cells"][0]
        ax.add_patch(Rectangle((sx * s, sy * s), s, s, color="#ffe066", alpha=0.7, label="start"))
        ob = np.array([((c + 0.5) * s, (r + 0.5) * s) for c, r in e["obstacle_cells"]])
        ax.plot(ob[:, 0], ob[:, 1], color="#d62828", lw=1.6, marker="s", ms=4, label="moving obstacle (cells)")
        if which == "cells":
            ax.plot(e["centres"][:, 0], e["centres"][:, 1], color="#1f5fbf", lw=1.8, marker="o", ms=4,
                    label="agent's moves (cell centres)")
            title = "fig. 4.12 (rig): the grid_report DQN agent and a moving obstacle"
        else:
            ax.plot(e["centres"][:, 0], e["centres"][:, 1], "k--", lw=0.9, label="agent's moves (cell centres)")
            ax.plot(e["trajectory"][:, 1], e["trajectory"][:, 2], color="#1f5fbf", lw=1.8,
                    label="path driven by the CLF-CBF-QP (100 Hz)")
            title = "fig. 4.13 (rig): the path the CLF-CBF-QP drove for the agent's moves"
        for k in range(0, len(e["cells"]), 4):   # move numbers: where each was at the same move
            for xy, color in ((e["centres"][k], "#1f5fbf"), (ob[k], "#d62828")):
                ax.annotate(str(k), xy, xytext=(3, 3), textcoords="offset points", fontsize=7, color=color)
        ax.set_xlim(0, d["grid_w"] * s)
        ax.set_ylim(0, d["grid_h"] * s)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{title} (seed {e['seed']}; numbers: move)", fontsize=10)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        out = ctx.out / "figures" / row.picture_name
        fig.savefig(out)
        return out
    return draw


def _crosswalk_pair(figure: str, what: str, report: str, criterion: str, check, png: str | None, tag: str = "",
                    realtime: bool = False) -> list["Row"]:
    """A crosswalk figure's two rows: the report's variant (crosswalk_agent_profile, its desired braking
    profile) and the rig's step stop (crosswalk_agent, tagged ``step-stop``). ``what`` may hold
    ``{variant}``, filled with the run's own words."""
    rows = []
    for key, variant, row_tag in (("crosswalk_agent_profile", " and the report's desired braking profile "
                                                              "(crosswalk_agent_profile", tag),
                                  ("crosswalk_agent", " (crosswalk_agent", "step-stop" + (f"-{tag}" if tag else ""))):
        key += "_realtime" if realtime else ""
        rows.append(Row(figure, what.format(variant=variant), report, criterion, (key,), check(key),
                        _report_png(key, png) if png else None, tag=row_tag))
    return rows


def _sweep_png(name: str):
    return lambda ctx, row: ctx.result("latency_sweep").out / name


# ------------------------------------------------------------------------------------------ the rows

def _report_ctrl_rows(fig: str, key: str, what: str, report: str, criterion: str, check, png: str,
                      fast: bool) -> list[Row]:
    return [
        Row(fig, f"{what}, with the report's HOCLF-HOCBF-QP ({REPORT_SAFETY}, steering only, u_ref = 0) on the "
                 f"report's tyre/wheel model ([plant] tyre_wheel_model = \"report\"); lockstep",
            report, criterion, (f"{key}_report_ctrl",), check(f"{key}_report_ctrl"),
            _report_png(f"{key}_report_ctrl", png), fast=fast),
        Row(fig, f"{what}, with the RIG'S OWN HOCLF-HOCBF-QP ({RIG_HOCLF_SAFETY}: a safety filter over pure pursuit, "
                 f"acceleration and steering; not the report's design); lockstep",
            report, criterion, (f"{key}_rig_hoclf",), check(f"{key}_rig_hoclf"),
            _report_png(f"{key}_rig_hoclf", png), tag="rig-hoclf"),
    ]


ROWS: list[Row] = [
    Row("3.10", "single lane change at 15 m/s (lane_change), 0.3 s delay on the actuation CAN link: PID alone vs "
                "CDOB+PID, over 0-0.4 s",
        "PID alone \"will fail in very early stage without the CDOB feature\"; CDOB+PID tracks \"with reasonably small "
        "path-tracking errors\" (sec. 3.5.1, Simulink, table 3.2, t_d = 0.3 s)",
        f"at 0.3 s PID alone leaves its lane (|e| > {LANE_LIMIT_M} m) within the first 10 s of the 20 s run; CDOB+PID "
        f"stays in its lane within 2x its zero-delay max error (`--check delay-tolerance`)",
        ("latency_sweep",), check_3_10, _sweep_png("trajectories_delay_0.3s.png"),
        context="The rig's counterpart is its lockstep sweep over the FMU plant, not a Simulink model."),
    Row("3.11", "the same lane change, CDOB+PID at 0.3 s delay, in real time (wall-clock 100 Hz, deadlines counted)",
        "HIL: \"even for online operation in HIL simulator, the proposed control scheme is able to follow the desired "
        "path effectively with small path-tracking errors\" (sec. 3.5.2)",
        f"verdict pass: in its lane all the way (max |e| <= {LANE_LIMIT_M} m), route finished",
        ("lane_change_cdob_pid_0.3s_realtime",), check_3_11,
        _report_png("lane_change_cdob_pid_0.3s_realtime", "trajectories.png")),
    Row("4.9", "the report's CLF-CBF-QP on the unicycle as written (ecu.controllers.report_clf_cbf_unicycle: "
               "B-spline through waypoints, gamma' = gamma_d + g(e), min |u|^2 + q eps^2 solved exactly, saturation "
               "after the QP; 5 m/s), a circular obstacle (r = 1.5 m) circling across the path's crest, closed loop "
               "in process",
        "\"when the obstacle moves to the top and blocks a section of the pre-planned trajectory, the vehicle is "
        "required to deviate from the original path to avoid a collision\"; smooth, \"minimal deviation\" "
        "(sec. 4.3.1)",
        "no overlap (barrier h > 0 at every step, no fallback, no barrier row broken by the saturation after the "
        "QP); it deviates >= 1 m from the B-spline, is more than 0.5 m off it only while the obstacle's centre is "
        f"within {DEVIATION_NEAR_M:g} m, and is back within 0.1 m at the end", ("report_unicycle_fig4_9",),
        check_4_9_report_unicycle, draw_unicycle("path", "report_unicycle_fig4_9"), fast=True),
    Row("4.9", "the rig's reconstruction of the unicycle CLF-CBF-QP (ecu.controllers.clf_cbf_unicycle: OSQP, bounds "
               "in the QP, a reference input; 5 m/s), an ellipse (2 x 1 m) circling across a straight path, closed "
               "loop in process",
        "as above: the vehicle deviates from the original path round the circling obstacle (sec. 4.3.1)",
        "no overlap (barrier h > 0, no fallback); it deviates >= 0.5 m from the path and is back within 0.1 m at the "
        "end", ("unicycle_fig4_9",), check_4_9_unicycle, draw_unicycle("path"), tag="rig-unicycle", fast=True),
    Row("4.9", "the rig's fig4_9_circling_obstacle scenario (single-track ego at 10 m/s, a bicyclist circling across "
               "the route, the rig's hocbf_qp filter); lockstep",
        "as above: the vehicle deviates from the original path round the circling obstacle (sec. 4.3.1)",
        "no collision, >= 2 m, route finished; it deviates >= 0.5 m from the route and comes back within 0.3 m",
        ("fig4_9",), check_4_9_rig, _report_png("fig4_9", "trajectories.png"), tag="rig-scenario"),
    Row("4.10", "heading theta of the unicycle in the fig. 4.9 run of the report's CLF-CBF-QP above",
        "\"stable steering behavior throughout the scenario, with minor oscillations in the middle phase as the "
        "vehicle adjusts to the desired trajectory while avoiding the obstacle\" (sec. 4.3.1)",
        "theta within 30 deg of the path's direction throughout; its largest deviation while the obstacle's centre is "
        "within 10 m (avoiding it); within 2 deg over the last 2 s; no chattering (the yaw rate changes by < "
        f"{YAW_RATE_STEP_MAX_RADPS:g} rad/s per 10 ms step)",
        ("report_unicycle_fig4_9",), check_4_10_report, draw_unicycle("theta", "report_unicycle_fig4_9"), fast=True),
    Row("4.10", "heading theta of the unicycle in the fig. 4.9 run of the rig's reconstruction (clf_cbf_unicycle)",
        "as above (sec. 4.3.1)",
        "theta within 30 deg of the path's direction throughout; its largest deviation while the obstacle's centre is "
        "within 10 m (avoiding it); within 2 deg over the last 2 s",
        ("unicycle_fig4_9",), check_4_10, draw_unicycle("theta"), tag="rig-unicycle", fast=True),
    Row("4.11", "DQN agent on the report's grid (grid_report: a moving obstacle, the distance state): reward at the "
                "end of training",
        "reward \"starting from a highly negative value -6.2 and stabilizing near 0.5 after 300,000 steps\" "
        "(sec. 4.3.1)",
        "the reward has risen to a positive level by the end (last 100 training episodes: >= 0 per episode and per "
        "step)",
        ("card_grid_report",), check_4_11_reward("train_grid_report", "card_grid_report"),
        _curves_picture("train_grid_report", "card_grid_report", ("reward", "loss", "mean_q"),
                        "fig. 4.11 (rig): DQN training on the report's grid"),
        fast=True, retrain_needs=("train_grid_report",)),
    Row("4.11", "the same agent: loss and mean Q during training",
        "loss \"decreases rapidly from an initial high value 106 to a more stable range after 100,000 steps\"; mean Q "
        "\"stable value range around 20 after 100,000 steps\" (sec. 4.3.1)",
        "after 100k steps the loss is below half its first-10k mean, and the mean Q is within 10-30",
        ("card_grid_report",), check_4_11_loss_q("train_grid_report", "card_grid_report"), tag="loss-q", fast=True,
        retrain_needs=("train_grid_report",)),
    Row("4.11", "DQN agent on the rig's own grid task (a static maze, the map state): reward at the end of training",
        "as above (sec. 4.3.1)",
        "as above",
        ("card_grid",), check_4_11_reward("train_grid", "card_grid"),
        _curves_picture("train_grid", "card_grid", ("reward", "loss", "mean_q"), "fig. 4.11 (rig): DQN training"),
        tag="rig-grid", fast=True, retrain_needs=("train_grid",)),
    Row("4.12", "the grid_report agent deciding each move, the rig's unicycle CLF-CBF-QP driving it, on 20 held-out "
                "episodes",
        "\"the agent can navigate through the grid while avoiding obstacles ... begins from the starting position on "
        "the left and successfully reaches the goal area on the right\" (sec. 4.3.1)",
        ">= 90 % of the episodes reach the goal from the left edge, none collides (the figure shows the successful "
        "episode whose obstacle came closest)",
        ("grid_report_agent",), check_4_12, draw_grid_report("cells"), fast=True),
    Row("4.13", "the path the CLF-CBF-QP drove for those moves",
        "\"the rough sketch generated by the DRL high-level agent is successfully converted into a control feasible "
        "path that can be tracked by the vehicle ... without colliding with obstacles\" (sec. 4.3.1)",
        f"the driven path within a quarter cell ({GRID_TRACK_LIMIT_CELLS:g} x 5 m) of the segments between the cells "
        "it moved through, least barrier value >= 0, no collision, in every episode",
        ("grid_report_agent",), check_4_13, draw_grid_report("path"), fast=True),
    *_report_ctrl_rows(
        "4.15", "lane_change", "single lane change at 15 m/s (lane_change), no obstacle",
        "HOCLF-QP: \"the tracking performance is highly accurate throughout the entire path ... minimal lateral "
        "deviation\" (sec. 4.3.2; V = 5 m/s, table 4.3)",
        "max |lateral error| <= 0.3 m (under a tenth of the 3.5 m lane change), route finished", check_4_15,
        "trajectories.png", fast=False),
    *_report_ctrl_rows(
        "4.16", "fig4_16", "fig4_16_static_obstacle: a bicyclist stopped at the lane's edge 60 m ahead, ego at 10 m/s",
        "the controller \"successfully leads the vehicle to change its trajectory to avoid potential collision ... "
        "while still tracking the desired path after passing the obstacle\" (sec. 4.3.2)",
        "no collision, >= 2 m, route finished; it deviates >= 1 m from the route and is back within 0.3 m over the "
        "last 1 s", check_avoid_and_rejoin, "trajectories.png", fast=False),
    *_report_ctrl_rows(
        "4.17", "fig4_17", "fig4_17_three_obstacles: to a goal 75 m ahead among three standing pedestrians, 5 m/s",
        "reference-point tracking: from the origin to the destination, \"the trajectory deviates smoothly around all "
        "three obstacles\" (sec. 4.3.2)",
        "reaches the goal (route finished), no collision, every one of the three pedestrians >= 2 m away",
        check_4_17, "trajectories.png", fast=False),
    *_report_ctrl_rows(
        "4.18", "fig4_18", "fig4_18_dynamic_obstacle: lane change at 15 m/s, a pedestrian walks onto the lane-change "
                           "path",
        "(prose: \"Figure 4.17\") the ego \"deviated from the reference path to maintain safety but smoothly rejoined "
        "the original trajectory once the obstacle was passed\" (sec. 4.3.2)",
        "no collision, >= 2 m, route finished; it deviates >= 1 m from the route and is back within 0.3 m over the "
        "last 1 s", check_avoid_and_rejoin, "trajectories.png", fast=True),
    Row("4.19", "distance between the ego and the pedestrian over time, in the fig. 4.18 run with the report's "
                "HOCLF-HOCBF-QP",
        "(prose: \"Figure 4.18\") \"the minimum distance remains above the predefined safety threshold of 2 meters\", "
        "one closest approach (sec. 4.3.2)",
        "the distance comes within 1 m of its minimum only once (one closest approach), and the minimum is >= 2 m",
        ("fig4_18_report_ctrl",), check_4_19, _report_png("fig4_18_report_ctrl", "distance.png"), fast=True),
    Row("4.19", "time of the closest approach in the same run",
        "\"the minimum distance occurs at around 2.0 seconds\" (sec. 4.3.2)",
        "the minimum lies within [1, 3] s of the run's start",
        ("fig4_18_report_ctrl",), check_4_19_time, tag="time", fast=True,
        context="The rig's scenario starts the ego 50 m before the lane change and times the pedestrian by a "
                "trigger (fig4_18_dynamic_obstacle.toml); the report gives no timeline for its scenario."),
    Row("4.20", "FARS 230 as the report stages it (scenarios/fars230.toml): a wrong merge into a bicyclist's lane, "
                "path following alone (pure pursuit, --no-safety); lockstep",
        "the high-level planner merges into the bicyclist's lane; path following alone \"fails to react to the "
        "bicyclist's presence, leading to a collision\" (sec. 4.3.2)",
        "the run ends in a collision with the bicyclist",
        ("fars230_merge_no_safety",), check_4_20, _report_png("fars230_merge_no_safety", "trajectories.png")),
    Row("4.21", "the same wrong merge with the report's HOCLF-HOCBF-QP (report_hoclf_hocbf_qp) on the report's "
                "tyre/wheel model; lockstep",
        "the controller \"dynamically adjust[s] the steering and lateral position to avoid the bicyclist while "
        "maintaining close adherence to the original reference path\" (sec. 4.3.2)",
        "no collision, >= 2 m, route finished; it deviates >= 1 m from the merge path and is back within 0.3 m over "
        "the last 1 s",
        ("fars230_merge_report_ctrl",), check_avoid_and_rejoin("fars230_merge_report_ctrl"),
        _report_png("fars230_merge_report_ctrl", "trajectories.png")),
    Row("4.22", "DDQN three-lane agent trained with the report's schedule (lane3_report: epsilon over 200,000 of "
                "600,000 steps, about the report's 3,500 episodes): the level reached at the end of training",
        "after about 3500 episodes \"both rewards and steps per episode are maintained at a relatively high level\" "
        "(sec. 4.3.2)",
        "last 100 training episodes: mean reward > 0 and success >= 90 %",
        ("card_lane3_report",), check_4_22_level(), _curves_picture("train_lane3", "card_lane3_report",
                                                                    ("reward", "episode_steps"),
                                                                    "fig. 4.22 (rig): DDQN training"),
        fast=True, retrain_needs=("train_lane3",)),
    Row("4.22", "the same agent: when the reward rises",
        "\"after approximately 2500 episodes, a significant improvement is observed: the total reward begins to rise "
        "rapidly\" (sec. 4.3.2; epsilon 1 -> 0.05 over 200,000 steps, table 4.4)",
        "the 100-episode mean reward first exceeds 0 between episode 1500 and 3500",
        ("card_lane3_report",), check_4_22_episodes, tag="episodes", fast=True, retrain_needs=("train_lane3",),
        context="In the rig's task the CBF-QP layer is under the agent in training too, so even random decisions "
                "collide rarely and collect the progress reward: the reward is positive from the first episodes, "
                "where the report's starts negative."),
    Row("4.22", "the shipped lane3 agent (epsilon over 100,000 of 200,000 steps): the level at the end of training",
        "as above (sec. 4.3.2)",
        "as above",
        ("card_lane3",), check_4_22_level("card_lane3", train_key=""), tag="100k-schedule", fast=True),
    Row("4.22", "DDQN two-lane agent trained with the report's schedule (lane2_report: epsilon over 200,000 of "
                "600,000 steps): the level reached at the end of training",
        "as above (sec. 4.3.2)",
        "last 100 training episodes: mean reward > 0 and success >= 90 %",
        ("card_lane2_report",), check_4_22_level("card_lane2_report", "train_lane2"), tag="lane2", fast=True,
        retrain_needs=("train_lane2",)),
    Row("4.23", "two-lane highway with the shipped lane2 DDQN agent over the ECU's low level (highway2); lockstep",
        "the ego changes lanes before an obstacle, \"after passing the obstacle ... returns to the upper lane\"; "
        "collision-free to the destination (sec. 4.3.2)",
        "no collision, route finished; one lane change out of its start lane and one back",
        ("highway2",), check_highway("highway2", 1), _report_png("highway2", "trajectories.png")),
    Row("4.23", "the same highway with the agent trained with the report's schedule (lane2_report); lockstep",
        "as above (sec. 4.3.2)",
        "as above",
        ("highway2_report_agent",), check_highway("highway2_report_agent", 1),
        _report_png("highway2_report_agent", "trajectories.png"), tag="report-schedule"),
    Row("4.24", "the report's three-lane test case (highway3_report: from the upper lane, one group of slower cars "
                "fills the upper two lanes, the next the lower two) with the shipped lane3 DDQN agent; lockstep",
        "\"two consecutive lane-change maneuvers to transition smoothly into the lower lane ... then another two "
        "consecutive lane-change maneuvers and returns to the upper lane\", collision-free (sec. 4.3.2)",
        "no collision, route finished; two consecutive lane changes one way, then two back",
        ("highway3_report",), check_highway("highway3_report", 2), _report_png("highway3_report", "trajectories.png"),
        context="The report gives no traffic layout; highway3_report's is the rig's (its TOML header)."),
    Row("4.24", "the rig's own three-lane highway (highway3: the ego starts in the middle lane) with the same agent",
        "as above (sec. 4.3.2)",
        "as above",
        ("highway3",), check_highway("highway3", 2), _report_png("highway3", "trajectories.png"), tag="rig-layout",
        context="The rig's highway3 is its own fixed traffic layout (moving cars), not the report's."),
    Row("4.24", "the report's three-lane test case (highway3_report) with the lane3 agent trained with the report's "
                "schedule (lane3_report); lockstep",
        "as above (sec. 4.3.2)",
        "as above",
        ("highway3_report_report_agent",), check_highway("highway3_report_report_agent", 2),
        _report_png("highway3_report_report_agent", "trajectories.png"), tag="report-schedule",
        context="The report gives no traffic layout; highway3_report's is the rig's (its TOML header)."),
    Row("4.3.2", "low-level HOCLF-HOCBF-QP time per 10 ms step: the report's controller in the lockstep runs of "
                 "this invocation",
        "\"average solve time of approximately 0.66 ms per step using the Gurobi optimizer\", 6.6 % of the 10 ms "
        "cycle (sec. 4.3.2; Colab CPU, single thread)",
        "mean time per step <= 0.66 ms (<= 6.6 % of the 10 ms cycle)",
        ("fig4_18_report_ctrl",), check_timing_hoclf, draw_timing, fast=True, optional=tuple(REPORT_CTRL_RUNS)),
    Row("4.3.2", "the rig's own HOCBF-QP (hocbf_qp, exact 2-variable solver) in the three-lane case (highway3), solve "
                 "time only",
        "0.66 ms per step for the low level \"in complex test case settings\" (sec. 4.3.2)",
        "mean solve time per step <= 0.66 ms",
        ("highway3",), check_timing_hocbf, tag="rig-hocbf"),
    Row("4.3.2", "high-level DDQN decision time: the shipped lane3 agent in the ECU's numpy policy",
        "\"the high-level DDQN decision-making agent requires an average computational time of approximately 0.60 ms "
        "per step\", 0.3 % of the 200 ms cycle; low level 100 Hz, high level 5 Hz (sec. 4.3.2)",
        "mean time per decision <= 0.60 ms (<= 0.3 % of the 200 ms cycle); decisions every 200 ms",
        ("policy_timing",), check_timing_ddqn, tag="ddqn", fast=True),
    *_crosswalk_pair(
        "5.12", "crosswalk with the shipped DDQN brake agent{variant}, 15 m/s); lockstep (simulated time: the "
                "rig's stand-in for MIL)",
        "MIL: the vehicle \"decelerates to follow the desired braking profile which is decreasing its speed smoothly "
        "from 15 m/s to 0 m/s\" and stops before the crosswalk (sec. 5.3.1)",
        "a standstill (<= 0.1 m/s) short of the occupied crosswalk, never on it, and the speed never rising again by "
        "more than 0.3 m/s on the way down",
        check_crosswalk_stop, "speed.png"),
    *_crosswalk_pair(
        "5.12", "the same run: the speed profile's shape",
        "\"initially, the vehicle maintains the set speed of 15 m/s\"; \"at lower speeds, the vehicle exhibits some "
        "abrupt braking behavior\" (sec. 5.3.1)",
        "15 m/s held (within 0.5 m/s) for >= 1 s; the largest deceleration below 7.5 m/s exceeds the largest above it",
        lambda key: check_crosswalk_profile(key, hold=True), None, tag="profile"),
    *_crosswalk_pair(
        "5.13", "times to zone of the ego and each pedestrian in the same run",
        "MIL: \"the TTZ correspondence between the vehicle and the two pedestrians consistently remains above 4 "
        "seconds and often exceeds 6 seconds\" (no red/orange points; sec. 5.3.1)",
        "no sample with both TTZ < 4 s; both < 6 s in at most half the samples (per pedestrian; a road user that "
        "does not reach the zone counts as never)",
        lambda key: check_ttz(key, gap=False), "time_to_zone.png"),
    *_crosswalk_pair(
        "5.14", "the same crosswalk in real time (wall-clock 100 Hz: the rig's stand-in for HIL)",
        "HIL: \"the trained model successfully tracks the desired speed profile and comes to a complete stop before "
        "the crosswalk under real-time HIL simulation conditions\" (sec. 5.3.2)",
        "a standstill short of the occupied crosswalk, never on it, the speed never rising again by more than 0.3 m/s",
        check_crosswalk_stop, "speed.png", realtime=True),
    *_crosswalk_pair(
        "5.14", "the same real-time run: braking at low speed",
        "\"the agent exhibits a sudden increase in braking intensity at lower speeds\" (sec. 5.3.2)",
        "the largest deceleration below 7.5 m/s exceeds the largest above it",
        lambda key: check_crosswalk_profile(key, hold=False), None, tag="profile", realtime=True),
    *_crosswalk_pair(
        "5.15", "times to zone in the real-time run",
        "HIL: \"the TTZ difference between the pedestrian and the vehicle is also larger than 4 seconds most of time\" "
        "(sec. 5.3.2)",
        "|TTZ_ego - TTZ_pedestrian| > 4 s in more than half the samples, per pedestrian (one that does not reach "
        "the zone: a gap larger than any bound)",
        lambda key: check_ttz(key, gap=True), "time_to_zone.png", realtime=True),
    Row("5.16", "VVE closed loop (the plant plays the car through the RTK receiver model): the report's test, a "
                "bicyclist standing in the ego's lane and a planned single lane change past it that pure pursuit "
                "follows (vve_bicyclist_lane_change, 5 m/s); real (ENU) and virtual paths",
        "(a) the real trajectory follows the reference \"though small tracking errors are present\"; (b) virtual: "
        "\"the pure pursuit controller can successfully execute the single-lane change maneuver to avoid the "
        "bicyclist obstacle\" (sec. 5.3.3)",
        f"no collision, >= 2 m, route finished; within {VVE_TRACKING_LIMIT_M:g} m of the planned path; real and "
        "virtual paths of equal length (0.1 %) and a constant yaw offset (0.05 deg)",
        ("vve_closed_loop_lane_change",), check_5_16_lane_change,
        _report_png("vve_closed_loop_lane_change", "vve_paths.png")),
    Row("5.16", "VVE closed loop with the safety filter doing the avoiding (pure pursuit + hocbf_qp): a "
                "bicyclist stopped at the lane edge ahead (fig4_16_static_obstacle); real (ENU) and virtual paths",
        "(a) the real trajectory follows the reference \"though small tracking errors are present\"; (b) virtual: "
        "\"the pure pursuit controller can successfully execute the single-lane change maneuver to avoid the "
        "bicyclist obstacle\" (sec. 5.3.3)",
        "no collision, >= 2 m, route finished; the ego leaves its path by >= 2 m and is back within 0.3 m; real and "
        "virtual paths of equal length (0.1 %) and a constant yaw offset (0.05 deg)",
        ("vve_closed_loop_fig4_16",), check_5_16_closed_loop, _report_png("vve_closed_loop_fig4_16", "vve_paths.png"),
        tag="fig4_16"),
    Row("5.16", "VVE replay of a real car drive (RTKLIB, RTK fixed, 1 Hz) in fars145: open loop, the recorded car "
                "cannot react",
        "real and virtual trajectories of the same drive (sec. 5.3.3, fig. 5.16 (a), (b))",
        "real and virtual paths of equal length (0.1 %) and a constant yaw offset (0.05 deg)",
        ("vve_replay_fars145",), check_5_16_replay, _report_png("vve_replay_fars145", "vve_paths.png"), tag="replay"),
    Row("5.17", "yaw history of the report's VVE test above (vve_bicyclist_lane_change)",
        "\"the vehicle heading remains relatively stable for most of the time, except for a significant change "
        "between approximately 17 s and 21 s\", steady again after the lane change (sec. 5.3.3)",
        "the yaw (a 1 s moving median) is more than 2 deg off its start value only within [15, 23] s, for at most "
        "6 s, and steady over the last 1 s",
        ("vve_closed_loop_lane_change",), check_5_17("vve_closed_loop_lane_change"),
        _report_png("vve_closed_loop_lane_change", "vve_yaw.png"),
        context="The scenario's lane change is placed at 17-21 s (its TOML header): the report gives the window, "
                "not the geometry."),
    Row("5.17", "yaw history of the fig4_16 VVE run (the filter steering round the bicyclist)",
        "as above (sec. 5.3.3)",
        "as above",
        ("vve_closed_loop_fig4_16",), check_5_17("vve_closed_loop_fig4_16"), _report_png("vve_closed_loop_fig4_16", "vve_yaw.png"),
        tag="fig4_16",
        context="The rig's scenario puts the bicyclist 60 m ahead of an ego at 10 m/s; the report's drive timeline "
                "is not given."),
]

FIGURE_IDS: list[str] = list(dict.fromkeys(r.figure for r in ROWS))


def normalise_figure_id(text: str) -> str:
    """``fig4.16``, ``Fig. 4.16``, ``4.16`` -> ``4.16``; ``timing`` -> ``4.3.2``."""
    t = text.strip().lower().removeprefix("figure").removeprefix("fig").lstrip(". _-")
    return "4.3.2" if t in ("timing", "4.3.2") else t
