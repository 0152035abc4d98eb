"""``rig eval TASK``: a trained policy's success rate and collisions over held-out seeds.

Episode ``i`` starts from ``env.reset(seed=seed0 + i)`` (default ``seed0`` = 10 000, far from the
training seeds) and runs the greedy policy (:class:`~ecu.policy.NumpyPolicy`) until the
episode terminates or is truncated. ``success`` and ``collision`` are read from the final ``info``.
The environment is made with the task's CBF-QP layer on (``cbf=True``) or off, by the keywords
:func:`ecu.learning.tasks.layer_kwargs` gives (``safety=False`` for the lane-change and crosswalk
tasks; the grid runs its moves through the CLF-CBF-QP, with ``barriers`` on or off, since its
default "exact" moves have no layer to switch).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from ecu.learning.model_card import write_model_card
from ecu.learning.tasks import check_spaces, layer_kwargs, make_env, resolve_task
from runtime.output_dir import check_output_file


@dataclass(frozen=True)
class EvalOptions:
    task: str
    weights: Path
    episodes: int = 200
    seed0: int = 10_000
    cbf: bool = True
    out: Path | None = None          # results JSON (default: runs/eval-TASK-TIME/eval_[no_]cbf.json)
    replace: bool = False            # overwrite an existing ``out``
    max_steps: int = 100_000         # per episode, in case the environment has no time limit
    timing: bool = True              # measure numpy and torch time per decision on the episodes' observations
    update_card: bool = False        # add the summary to the model card beside the weights
    progress: bool = True
    env: dict = field(default_factory=dict)   # settings of the environment over the task's (--env), e.g. the
                                              # stop profile an agent was trained with

    def __post_init__(self) -> None:
        if self.episodes <= 0:
            raise ValueError(f"--episodes must be > 0, got {self.episodes}")
        if self.seed0 < 0:
            raise ValueError(f"--seed0 must be >= 0, got {self.seed0}")
        if self.max_steps <= 0:
            raise ValueError(f"max_steps must be > 0, got {self.max_steps}")


def default_out(task: str, layer: str) -> Path:
    """A new results file under ``runs/`` (never beside the weights: shipped ones are tracked files)."""
    name = task.replace("/", "_").replace(":", "_")
    return Path("runs") / f"eval-{name}-{datetime.now():%Y%m%d-%H%M%S}" / f"eval_{layer}.json"


def evaluate(opts: EvalOptions) -> dict[str, Any]:
    """Run the episodes; write and return the results (``summary``, per-episode rows, inference time)."""
    from ecu.learning.agents import NumpyPolicy, inference_times

    weights = Path(opts.weights)
    policy = NumpyPolicy.load(weights)
    layer = "cbf" if opts.cbf else "no_cbf"
    out = Path(opts.out) if opts.out is not None else default_out(opts.task, layer)
    check_output_file(out, opts.replace)  # before the episodes run, not after
    env_kwargs = {**layer_kwargs(opts.task, opts.cbf), **opts.env}
    env = make_env(opts.task, **env_kwargs)
    rows: list[dict[str, Any]] = []
    seen: list[np.ndarray] = []
    try:
        obs_shape, n_actions = check_spaces(env)
        if int(np.prod(obs_shape)) != policy.obs_dim or n_actions != policy.n_actions:
            raise ValueError(f"{weights}: policy takes {policy.obs_shape} -> {policy.n_actions} actions, "
                             f"task {opts.task!r} has {obs_shape} -> {n_actions}")
        last_print = time.perf_counter()
        for i in range(opts.episodes):
            seed = opts.seed0 + i
            obs, info = env.reset(seed=seed)
            reward, steps, terminated, truncated = 0.0, 0, False, False
            while not (terminated or truncated) and steps < opts.max_steps:
                if len(seen) < 1000 and steps % 5 == 0:
                    seen.append(np.asarray(obs, np.float32).reshape(-1))
                obs, r, terminated, truncated, info = env.step(policy.act(obs))
                reward += float(r)
                steps += 1
            rows.append({"seed": seed, "reward": round(reward, 6), "steps": steps,
                         "success": bool(info["success"]) if "success" in info else None,
                         "collision": bool(info["collision"]) if "collision" in info else None,
                         "terminated": bool(terminated), "truncated": bool(truncated or not terminated),
                         # the task's own end-of-episode flags and figures (crosswalk: busy, stopped...)
                         "info": {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                                  for k, v in info.items()
                                  if isinstance(v, (bool, int, float, np.bool_, np.integer, np.floating))
                                  and k not in ("success", "collision")}})
            if opts.progress and (time.perf_counter() - last_print > 5.0 or i + 1 == opts.episodes):
                last_print = time.perf_counter()
                print(f"eval {layer}: {i + 1}/{opts.episodes} episodes", file=sys.stderr, flush=True)
    finally:
        env.close()

    results = {
        "task": opts.task, "env_id": resolve_task(opts.task), "weights": str(weights), "layer": layer,
        "env_kwargs": env_kwargs, "seeds": [opts.seed0, opts.seed0 + opts.episodes - 1],
        "summary": summarize(rows, layer),
        "inference": inference_times(policy, np.stack(seen)) if opts.timing and seen else None,
        "episodes": rows,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    results["path"] = str(out)
    if opts.update_card:
        card_path = weights.parent / "model_card.json"
        if not card_path.exists():
            raise ValueError(f"--update-card: no model card at {card_path}")
        card = json.loads(card_path.read_text())
        if card.get("weights") != weights.name:
            raise ValueError(f"--update-card: {card_path} describes {card.get('weights')!r}, not {weights.name!r}")
        card.setdefault("evaluation", {})[layer] = results["summary"]
        write_model_card(weights.parent, card)
    return results


def crosswalk_finding(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The crosswalk done-when: in every episode whose crosswalk was occupied the ego stopped
    before it and never entered it while occupied."""
    busy = [r for r in rows if r.get("info", {}).get("crosswalk_occupied")]
    held = [r for r in busy if r["info"].get("stopped_before_crosswalk") and not r["info"].get("entered_while_occupied")]
    return {"occupied_episodes": len(busy), "stopped_before_in": len(held), "holds": len(held) == len(busy) > 0}


def summarize(rows: list[dict[str, Any]], layer: str) -> dict[str, Any]:
    n = len(rows)
    succ = [r["success"] for r in rows if r["success"] is not None]
    coll = [r["collision"] for r in rows if r["collision"] is not None]
    return {
        "layer": layer, "episodes": n,
        "successes": sum(succ) if succ else None,
        "success_rate": round(sum(succ) / len(succ), 4) if succ else None,
        "collisions": sum(coll) if coll else None,
        "mean_reward": round(float(np.mean([r["reward"] for r in rows])), 4),
        "mean_steps": round(float(np.mean([r["steps"] for r in rows])), 2),
        "truncated": sum(r["truncated"] for r in rows),
        **({"crosswalk": crosswalk_finding(rows)}
           if any("crosswalk_occupied" in r.get("info", {}) for r in rows) else {}),
    }


__all__ = ["EvalOptions", "evaluate", "summarize"]
