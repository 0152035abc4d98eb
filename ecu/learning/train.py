"""``rig train TASK``: train a DQN or DDQN agent (:mod:`ecu.learning.agents`) on a gymnasium task.

One run writes into its folder:

- ``episodes.csv``: one row per episode (reward, steps, loss mean, mean Q(s, a) over the episode's
  learning steps, epsilon at its end, success and collision from the final ``info``);
- ``learning.csv``: one row per ``log_every`` learning steps (loss mean/min/max, mean Q, epsilon);
- ``reward.png``, ``episode_steps.png``, ``loss.png``, ``mean_q.png``: the training curves per
  episode (as the seed's figs. 4.11 and 4.22);
- ``checkpoints/step_XXXXXXXX.pt``: torch state dicts (online and target nets, Adam) every
  ``checkpoint_every`` steps and at the end;
- ``policy.npz``: the final online net for :class:`~ecu.policy.NumpyPolicy`;
- ``model_card.json`` and ``model_card.md``: settings, seed, CPU time, curves, inference time and
  the evaluation (:mod:`ecu.learning.evaluate`) when one was run.

The run is repeatable: the seed fixes torch's RNG (the nets' initial weights), one numpy Generator
(exploration and minibatch sampling) and the environment's first reset; torch runs on one thread
with deterministic kernels.
"""
from __future__ import annotations

import csv
import math
import platform
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ecu.learning.evaluate import EvalOptions, evaluate
from ecu.learning.model_card import write_model_card
from ecu.learning.tasks import check_spaces, make_env, resolve_task
from runtime.output_dir import check_output_dir, make_output_dir

CURVES = {"reward": "reward.png", "episode_steps": "episode_steps.png", "loss": "loss.png", "mean_q": "mean_q.png"}
EPISODE_FIELDS = ["episode", "end_step", "reward", "steps", "loss_mean", "mean_q", "epsilon", "success",
                  "collision", "terminated", "truncated"]
LEARNING_FIELDS = ["learn_step", "env_step", "loss_mean", "loss_min", "loss_max", "mean_q", "epsilon"]


@dataclass(frozen=True)
class TrainOptions:
    task: str
    seed: int
    steps: int = 300_000
    out: Path | None = None
    replace: bool = False               # ``out`` holds an earlier training run: remove it first
    preset: str = "ddqn"
    overrides: Mapping[str, Any] = field(default_factory=dict)   # AgentConfig fields
    # settings of the training environment (gymnasium.make keywords, e.g. a shorter time limit as
    # shaping); evaluation uses the task's defaults
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    checkpoint_every: int = 50_000      # environment steps
    log_every: int = 100                # learning steps per learning.csv row
    eval_episodes: int = 0              # > 0: evaluate the final policy (with the env's defaults) for the card
    eval_seed0: int = 10_000
    plots: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"--seed must be a whole number >= 0, got {self.seed!r}")
        for name in ("steps", "checkpoint_every", "log_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be >= 0, got {self.eval_episodes}")


@dataclass
class TrainResult:
    out: Path
    env_id: str
    steps: int
    episodes: list[dict]
    losses: np.ndarray          # every learning step's loss, in order
    cpu_time_s: float
    wall_time_s: float
    card: dict

    @property
    def steps_per_s(self) -> float:
        return self.steps / max(self.wall_time_s, 1e-9)


def default_out(task: str, preset: str, seed: int) -> Path:
    name = task.replace("/", "_").replace(":", "_")
    return Path("runs") / f"train-{name}-{preset}-s{seed}-{datetime.now():%Y%m%d-%H%M%S}"


def _flag(info: Mapping[str, Any], key: str) -> int | str:
    return int(bool(info[key])) if key in info else ""


class _Progress:
    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total = enabled, total
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def __call__(self, step: int, episodes: int, rewards: list[float], eps: float, rate: float,
                 final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not final and (now - self.last < (0.5 if self.tty else 10.0)):
            return
        self.last = now
        recent = rewards[-20:]
        mean = f"{np.mean(recent):8.2f}" if recent else "       -"
        line = (f"step {step:>8d}/{self.total}  episodes {episodes:>6d}  mean reward (last 20) {mean}  "
                f"eps {eps:5.3f}  {rate:7.0f} steps/s")
        if self.tty:
            print("\r" + line, end="\n" if final else "", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)


def train(opts: TrainOptions) -> TrainResult:
    """Train, log, plot, export and write the model card (see the module docstring)."""
    from ecu.learning.agents import agent_config, seed_everything

    config = agent_config(opts.preset, opts.overrides)
    env_id = resolve_task(opts.task)
    out = Path(opts.out) if opts.out is not None else default_out(opts.task, opts.preset, opts.seed)
    check_output_dir(out, "training run", opts.replace)
    seed_everything(opts.seed)
    env = make_env(opts.task, **dict(opts.env_kwargs))
    try:
        session = _set_up(opts, config, env_id, out, env)
        run = _step_loop(session, env)
    finally:
        env.close()
    return _export(session, run)


@dataclass
class _Session:
    """What the set-up of a training run hands to the step loop and the export."""

    opts: TrainOptions
    config: Any
    env_id: str
    out: Path
    obs_shape: tuple
    n_actions: int
    rng: np.random.Generator
    agent: Any
    buffer: Any


@dataclass
class _Run:
    """What the step loop leaves: the losses (the first ``n_learn`` entries are used), the
    episode rows, the checkpoint paths (relative to the run's folder) and the times."""

    losses: np.ndarray
    n_learn: int = 0
    episodes: list[dict] = field(default_factory=list)
    checkpoints: list[str] = field(default_factory=list)
    cpu_s: float = 0.0
    wall_s: float = 0.0


def _set_up(opts: TrainOptions, config, env_id: str, out: Path, env) -> _Session:
    """Check the spaces, make the run's folder, the exploration Generator, the agent and the buffer."""
    from ecu.learning.agents import DQNAgent, ReplayBuffer

    obs_shape, n_actions = check_spaces(env)
    make_output_dir(out, "training run", opts.replace)
    (out / "checkpoints").mkdir(exist_ok=True)
    rng = np.random.default_rng(opts.seed)
    agent = DQNAgent(obs_shape, n_actions, config, opts.seed)
    buffer = ReplayBuffer(config.buffer_size, agent.obs_dim)
    return _Session(opts, config, env_id, out, obs_shape, n_actions, rng, agent, buffer)


class _Logs:
    """``episodes.csv`` and ``learning.csv`` with the running sums behind their rows."""

    def __init__(self, f_ep, f_ln, log_every: int) -> None:
        self.ep_log = csv.DictWriter(f_ep, EPISODE_FIELDS)
        self.ep_log.writeheader()
        self.ln_log = csv.DictWriter(f_ln, LEARNING_FIELDS)
        self.ln_log.writeheader()
        self.log_every = log_every
        self.episodes: list[dict] = []
        self.ep_rewards: list[float] = []
        self.ep_reward, self.ep_steps, self.ep_loss, self.ep_q, self.ep_learn = 0.0, 0, 0.0, 0.0, 0
        self.win_loss: list[float] = []
        self.win_q: list[float] = []

    def learned(self, loss: float, q: float, n_learn: int, done_steps: int, eps: float) -> None:
        """One learning step; a ``learning.csv`` row every ``log_every`` of them."""
        self.ep_loss += loss
        self.ep_q += q
        self.ep_learn += 1
        self.win_loss.append(loss)
        self.win_q.append(q)
        if len(self.win_loss) == self.log_every:
            win_loss, win_q = self.win_loss, self.win_q
            self.ln_log.writerow({"learn_step": n_learn, "env_step": done_steps,
                                  "loss_mean": f"{np.mean(win_loss):.6g}", "loss_min": f"{min(win_loss):.6g}",
                                  "loss_max": f"{max(win_loss):.6g}", "mean_q": f"{np.mean(win_q):.6g}",
                                  "epsilon": f"{eps:.4f}"})
            win_loss.clear()
            win_q.clear()

    def episode_end(self, done_steps: int, eps: float, info: Mapping[str, Any], terminated: bool,
                    truncated: bool) -> None:
        """The episode's row (kept and written to ``episodes.csv``); the sums start again."""
        ep_learn = self.ep_learn
        row = {"episode": len(self.episodes) + 1, "end_step": done_steps, "reward": self.ep_reward,
               "steps": self.ep_steps, "loss_mean": self.ep_loss / ep_learn if ep_learn else math.nan,
               "mean_q": self.ep_q / ep_learn if ep_learn else math.nan, "epsilon": eps,
               "success": _flag(info, "success"), "collision": _flag(info, "collision"),
               "terminated": int(terminated), "truncated": int(truncated)}
        self.episodes.append(row)
        self.ep_rewards.append(self.ep_reward)
        self.ep_log.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self.ep_reward, self.ep_steps, self.ep_loss, self.ep_q, self.ep_learn = 0.0, 0, 0.0, 0.0, 0


def _step_loop(session: _Session, env) -> _Run:
    """The environment steps: act, store, learn, log, checkpoint, report progress."""
    import torch
    from ecu.learning.agents import epsilon_at

    opts, config, out, agent, buffer, rng = (session.opts, session.config, session.out, session.agent,
                                             session.buffer, session.rng)
    progress = _Progress(opts.progress, opts.steps)
    run = _Run(np.zeros(opts.steps, np.float64))
    with open(out / "episodes.csv", "w", newline="") as f_ep, open(out / "learning.csv", "w", newline="") as f_ln:
        logs = _Logs(f_ep, f_ln, opts.log_every)
        obs, _ = env.reset(seed=opts.seed)
        env.action_space.seed(opts.seed)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for step in range(opts.steps):
            eps = epsilon_at(config, step)
            action = agent.act(obs, eps, rng)
            next_obs, reward, terminated, truncated, info = env.step(action)
            buffer.add(obs, action, reward, next_obs, terminated)
            logs.ep_reward += float(reward)
            logs.ep_steps += 1
            done_steps = step + 1

            if (done_steps >= config.warmup_steps and done_steps % config.train_every == 0
                    and len(buffer) >= config.batch_size):
                loss, q = agent.learn(buffer.sample(config.batch_size, rng))
                run.losses[run.n_learn] = loss
                run.n_learn += 1
                logs.learned(loss, q, run.n_learn, done_steps, eps)

            if terminated or truncated:
                logs.episode_end(done_steps, eps, info, terminated, truncated)
                obs, _ = env.reset()
            else:
                obs = next_obs

            if done_steps % opts.checkpoint_every == 0 or done_steps == opts.steps:
                path = out / "checkpoints" / f"step_{done_steps:08d}.pt"
                torch.save({**agent.state_dict(), "step": done_steps, "seed": opts.seed, "env_id": session.env_id},
                           path)
                run.checkpoints.append(str(path.relative_to(out)))
            progress(done_steps, len(logs.episodes), logs.ep_rewards, eps,
                     done_steps / max(time.perf_counter() - wall0, 1e-9), final=done_steps == opts.steps)
        run.cpu_s, run.wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
    run.episodes = logs.episodes
    return run


def _export(session: _Session, run: _Run) -> TrainResult:
    """Export the policy, write the model card (with the curves and the evaluation if asked for)."""
    opts, out, env_id = session.opts, session.out, session.env_id
    losses = run.losses[:run.n_learn]
    meta = {"task": opts.task, "env_id": env_id, "preset": opts.preset, "seed": opts.seed, "steps": opts.steps}
    weights = session.agent.export(out / "policy.npz", meta)
    card = _model_card(opts, session.config, env_id, session.obs_shape, session.n_actions, run.episodes,
                       run.n_learn, run.cpu_s, run.wall_s, run.checkpoints, weights, session.buffer)
    result = TrainResult(out, env_id, opts.steps, run.episodes, losses, run.cpu_s, run.wall_s, card)
    if opts.plots:
        plot_curves(run.episodes, out, title=f"{opts.task} {opts.preset} seed {opts.seed}")
        card["curves"] = dict(CURVES)
    if opts.eval_episodes:
        res = evaluate(EvalOptions(task=opts.task, weights=weights, episodes=opts.eval_episodes,
                                   seed0=opts.eval_seed0, out=out / "eval_cbf.json", progress=False))
        card["evaluation"] = {res["layer"]: res["summary"]}
    write_model_card(out, card)
    return result


def _model_card(opts: TrainOptions, config, env_id: str, obs_shape, n_actions: int, episodes: list[dict],
                n_learn: int, cpu_s: float, wall_s: float, checkpoints: list[str], weights: Path, buffer) -> dict:
    import gymnasium
    import torch
    from ecu.learning.agents import NumpyPolicy, inference_times

    policy = NumpyPolicy.load(weights)
    sample = np.random.default_rng(opts.seed).choice(len(buffer), size=min(len(buffer), 500), replace=False)
    timing = inference_times(policy, buffer.obs[sample])
    last = episodes[-100:]

    def rate(key: str) -> float | None:
        vals = [e[key] for e in last if e[key] != ""]
        return round(float(np.mean(vals)), 4) if vals else None

    return {
        "task": opts.task, "env_id": env_id, "preset": opts.preset, "seed": opts.seed,
        "settings": config.as_dict(), "overrides": {k: (list(v) if isinstance(v, tuple) else v)
                                                     for k, v in opts.overrides.items()},
        "env_kwargs": dict(opts.env_kwargs),
        "observation_shape": list(obs_shape), "n_actions": n_actions,
        "training": {"steps": opts.steps, "episodes": len(episodes), "learning_steps": n_learn,
                     "cpu_time_s": round(cpu_s, 2), "wall_time_s": round(wall_s, 2),
                     "steps_per_s": round(opts.steps / max(wall_s, 1e-9), 1),
                     "last_100_episodes": {"mean_reward": round(float(np.mean([e["reward"] for e in last])), 3)
                                           if last else None,
                                           "mean_steps": round(float(np.mean([e["steps"] for e in last])), 2)
                                           if last else None,
                                           "success_rate": rate("success"), "collision_rate": rate("collision")}},
        "weights": weights.name, "weights_bytes": weights.stat().st_size,
        "checkpoints": checkpoints, "logs": {"episodes": "episodes.csv", "learning": "learning.csv"},
        "curves": {}, "inference": timing, "evaluation": {},
        "command": _command(opts),
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "gymnasium": gymnasium.__version__, "numpy": np.__version__},
        "created": datetime.now().isoformat(timespec="seconds"),
    }


def _command(opts: TrainOptions) -> str:
    parts = ["rig", "train", opts.task, "--seed", str(opts.seed), "--steps", str(opts.steps), "--preset", opts.preset]
    for k, v in opts.overrides.items():
        parts += ["--set", f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"]
    for k, v in opts.env_kwargs.items():
        parts += ["--env", f"{k}={v}"]
    return " ".join(parts)


def parse_env_kwargs(items: Sequence[str]) -> dict[str, Any]:
    """``["time_limit_s=40"]`` -> {"time_limit_s": 40.0}: numbers as float (int when whole and
    written without a point), true/false as bool, anything else as text; the environment checks
    the keys and values."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--env takes KEY=VALUE, got {item!r}")
        text = text.strip()
        if text.lower() in ("true", "false"):
            out[key] = text.lower() == "true"
            continue
        try:
            out[key] = int(text) if text.lstrip("-").isdigit() else float(text)
        except ValueError:
            out[key] = text
    return out


def plot_curves(episodes: list[dict], out: Path, title: str = "") -> dict[str, str]:
    """The four training curves per episode, each with a moving average; returns the file names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = np.arange(1, len(episodes) + 1)
    series = {
        "reward": ("episode reward", [e["reward"] for e in episodes]),
        "episode_steps": ("steps per episode", [e["steps"] for e in episodes]),
        "loss": ("mean loss (MSE) per episode", [e["loss_mean"] for e in episodes]),
        "mean_q": ("mean Q(s, a) per episode", [e["mean_q"] for e in episodes]),
    }
    for key, (label, values) in series.items():
        y = np.asarray(values, np.float64)
        fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
        ax.plot(ep, y, lw=0.6, alpha=0.5, label=label)
        window = max(1, min(50, len(y) // 10))
        ok = np.isfinite(y)
        if window > 1 and ok.sum() >= window:
            yy = y[ok]
            ma = np.convolve(yy, np.ones(window) / window, mode="valid")
            ax.plot(ep[ok][window - 1:], ma, lw=1.6, label=f"moving average ({window})")
        if key == "loss" and np.nanmin(y, initial=np.inf) > 0:
            ax.set_yscale("log")
        ax.set_xlabel("episode")
        ax.set_ylabel(label)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / CURVES[key])
        plt.close(fig)
    return dict(CURVES)


__all__ = ["TrainOptions", "TrainResult", "train", "plot_curves"]
