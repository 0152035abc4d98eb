"""DQN and DDQN decision makers (seed ch. 4, algorithms 4.1 and 4.2) and their numpy policy for the ECU.

The Q-network is an MLP ``obs -> Q(obs, .)`` over the discrete actions: ``len(hidden)`` fully
connected layers with ReLU, then a linear output layer. Observations of any shape are flattened.

Learning from a minibatch of transitions ``(s, a, r, s', d)`` (``d`` = 1 when the episode ended
in a terminal state; a time-limit truncation still bootstraps):

- DQN target:         ``y = r + gamma (1 - d) max_a' Q_target(s', a')``
- DDQN (double Q):    ``y = r + gamma (1 - d) Q_target(s', argmax_a' Q_online(s', a'))`` -- the
  online net picks the action and the target net values it, which removes the max-operator's
  overestimation bias
- loss:               ``L = mean_batch (y - Q_online(s, a))^2`` (MSE), minimised with Adam
- soft target update: ``theta_target <- tau theta_online + (1 - tau) theta_target`` per learning step
- hard target update: ``theta_target <- theta_online`` every ``target_sync_every`` learning steps
- exploration:        epsilon-greedy, ``eps(t) = max(eps_end, eps_start - (eps_start - eps_end) t / T)``
  over environment steps ``t`` (linear over ``T = eps_decay_steps``)

No learning happens before ``warmup_steps`` environment steps (the buffer fills first).

The trained net is exported as a small ``.npz`` (:meth:`DQNAgent.export`) that
:class:`NumpyPolicy` runs without torch: ``NumpyPolicy.load(path).act(obs) -> int`` is what the
ECU's decision slot calls at 5 Hz.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
import torch
from torch import nn

from ecu.policy import NPZ_FORMAT, NumpyPolicy



# --- settings ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AgentConfig:
    """Settings of one agent. Steps are environment steps unless the name says learning steps."""

    name: str = "ddqn"
    hidden: tuple[int, ...] = (128, 128)
    learning_rate: float = 1e-3
    gamma: float = 0.99
    buffer_size: int = 100_000
    batch_size: int = 64
    warmup_steps: int = 1000
    double_q: bool = True
    target_update: str = "hard"          # "hard" (copy every target_sync_every) or "soft" (target_tau)
    target_sync_every: int = 100         # learning steps between hard copies
    target_tau: float = 0.01             # soft update rate per learning step
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 200_000
    train_every: int = 1                 # environment steps per learning step

    def __post_init__(self) -> None:
        hidden = tuple(self.hidden)
        if not hidden or not all(isinstance(h, (int, np.integer)) and not isinstance(h, bool) and h > 0
                                 for h in hidden):
            raise ValueError(f"AgentConfig.hidden must be one or more positive layer widths, got {self.hidden!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in hidden))
        for name in ("buffer_size", "batch_size", "target_sync_every", "eps_decay_steps", "train_every"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"AgentConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.warmup_steps < 0:
            raise ValueError(f"AgentConfig.warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"AgentConfig.batch_size ({self.batch_size}) exceeds buffer_size ({self.buffer_size})")
        if self.target_update not in ("hard", "soft"):
            raise ValueError(f"AgentConfig.target_update must be 'hard' or 'soft', got {self.target_update!r}")
        if not 0.0 < self.target_tau <= 1.0:
            raise ValueError(f"AgentConfig.target_tau must be in (0, 1], got {self.target_tau}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"AgentConfig.gamma must be in [0, 1], got {self.gamma}")
        if not self.learning_rate > 0.0:
            raise ValueError(f"AgentConfig.learning_rate must be > 0, got {self.learning_rate}")
        if not 0.0 <= self.eps_end <= self.eps_start <= 1.0:
            raise ValueError(f"AgentConfig: need 0 <= eps_end <= eps_start <= 1, got {self.eps_end}, {self.eps_start}")

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d


# The seed's settings. Where the seed gives a value for only one of the two agents (buffer, batch,
# epsilon schedule and gamma for DQN; warm-up for DDQN) the other agent's value is used.
PRESETS: dict[str, AgentConfig] = {
    "dqn": AgentConfig(name="dqn", hidden=(32, 32), double_q=False, target_update="soft", target_tau=0.01),
    "ddqn": AgentConfig(name="ddqn", hidden=(128, 128), double_q=True, target_update="hard", target_sync_every=100),
}


def agent_config(preset: str, overrides: Mapping[str, Any] | None = None) -> AgentConfig:
    """The preset ``preset`` with ``overrides`` (field name -> value) applied; unknown names raise ValueError."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known presets: {sorted(PRESETS)}")
    overrides = dict(overrides or {})
    known = [f.name for f in dataclasses.fields(AgentConfig)]
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise ValueError(f"unknown agent setting(s) {unknown}; known: {known}")
    return dataclasses.replace(PRESETS[preset], **overrides)


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["eps_decay_steps=5000", "hidden=64,64"]`` -> typed values (by the field's default's type)."""
    defaults = PRESETS["ddqn"]
    fields = {f.name for f in dataclasses.fields(AgentConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in fields:
            raise ValueError(f"--set takes KEY=VALUE with KEY one of {sorted(fields)}, got {item!r}")
        default = getattr(defaults, key)
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out[key] = text.lower() in ("true", "1")
            elif isinstance(default, tuple):
                out[key] = tuple(int(v) for v in text.split(","))
            elif isinstance(default, int):
                out[key] = int(float(text)) if float(text).is_integer() else int(text)
            elif isinstance(default, float):
                out[key] = float(text)
            else:
                out[key] = text
        except ValueError:
            raise ValueError(f"--set {key}: cannot read {text!r} as {type(default).__name__}") from None
    return out


def epsilon_at(config: AgentConfig, step: int) -> float:
    """Exploration rate after ``step`` environment steps (linear from eps_start to eps_end, then flat)."""
    frac = min(1.0, max(0, step) / config.eps_decay_steps)
    return config.eps_start + frac * (config.eps_end - config.eps_start)


def seed_everything(seed: int) -> None:
    """Make a training run repeatable: torch's global RNG, one CPU thread, deterministic kernels."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)


# --- replay buffer -----------------------------------------------------------------------------------
class Batch(NamedTuple):
    obs: np.ndarray          # (B, obs_dim) float32
    actions: np.ndarray      # (B,) int64
    rewards: np.ndarray      # (B,) float32
    next_obs: np.ndarray     # (B, obs_dim) float32
    terminated: np.ndarray   # (B,) float32, 1.0 where s' is terminal


class ReplayBuffer:
    """A ring buffer of transitions in preallocated numpy arrays; the oldest is overwritten when full."""

    def __init__(self, capacity: int, obs_dim: int) -> None:
        if capacity <= 0 or obs_dim <= 0:
            raise ValueError(f"ReplayBuffer needs capacity > 0 and obs_dim > 0, got {capacity}, {obs_dim}")
        self.capacity, self.obs_dim = int(capacity), int(obs_dim)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.pos = 0     # where the next transition goes
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool) -> None:
        i = self.pos
        self.obs[i] = np.reshape(obs, -1)
        self.next_obs[i] = np.reshape(next_obs, -1)
        self.actions[i] = action
        self.rewards[i] = reward
        self.terminated[i] = float(terminated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, batch_size)
        return Batch(self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.terminated[idx])


# --- the agent ---------------------------------------------------------------------------------------
def build_mlp(obs_dim: int, hidden: Sequence[int], n_actions: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = obs_dim
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, n_actions))
    return nn.Sequential(*layers)


def td_targets(online: nn.Module, target: nn.Module, rewards: torch.Tensor, next_obs: torch.Tensor,
               terminated: torch.Tensor, gamma: float, double_q: bool) -> torch.Tensor:
    """The regression targets ``y`` (shape (B,)) of the module docstring, without gradient."""
    with torch.no_grad():
        q_next_target = target(next_obs)
        if double_q:
            best = online(next_obs).argmax(dim=1, keepdim=True)
            q_next = q_next_target.gather(1, best).squeeze(1)
        else:
            q_next = q_next_target.max(dim=1).values
        return rewards + gamma * (1.0 - terminated) * q_next


class DQNAgent:
    """Online and target Q-networks with Adam; :meth:`learn` takes one gradient step on a batch."""

    def __init__(self, obs_shape: Sequence[int] | int, n_actions: int, config: AgentConfig, seed: int) -> None:
        self.obs_shape = (int(obs_shape),) if np.isscalar(obs_shape) else tuple(int(s) for s in obs_shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.n_actions = int(n_actions)
        self.config = config
        torch.manual_seed(seed)
        self.online = build_mlp(self.obs_dim, config.hidden, self.n_actions)
        self.target = build_mlp(self.obs_dim, config.hidden, self.n_actions)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=config.learning_rate)
        self.learn_steps = 0

    def q_values(self, obs) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(np.reshape(obs, (1, self.obs_dim)), dtype=torch.float32)
            return self.online(x)[0].numpy()

    def act(self, obs, epsilon: float, rng: np.random.Generator) -> int:
        """Epsilon-greedy: a uniform random action with probability ``epsilon``, else argmax Q."""
        if rng.random() < epsilon:
            return int(rng.integers(self.n_actions))
        return int(np.argmax(self.q_values(obs)))

    def learn(self, batch: Batch) -> tuple[float, float]:
        """One Adam step on the MSE TD loss; then the target update. Returns (loss, mean Q(s, a))."""
        cfg = self.config
        obs = torch.from_numpy(batch.obs)
        actions = torch.from_numpy(batch.actions)
        y = td_targets(self.online, self.target, torch.from_numpy(batch.rewards), torch.from_numpy(batch.next_obs),
                       torch.from_numpy(batch.terminated), cfg.gamma, cfg.double_q)
        q_sa = self.online(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
        loss = nn.functional.mse_loss(q_sa, y)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.learn_steps += 1
        if cfg.target_update == "soft":
            with torch.no_grad():
                for p_t, p in zip(self.target.parameters(), self.online.parameters()):
                    p_t.mul_(1.0 - cfg.target_tau).add_(p, alpha=cfg.target_tau)
        elif self.learn_steps % cfg.target_sync_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        return float(loss.item()), float(q_sa.detach().mean().item())

    def state_dict(self) -> dict[str, Any]:
        return {"online": self.online.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.optimizer.state_dict(), "learn_steps": self.learn_steps,
                "config": self.config.as_dict(), "obs_shape": list(self.obs_shape), "n_actions": self.n_actions}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.learn_steps = int(state["learn_steps"])

    def export(self, path: Path | str, meta: Mapping[str, Any] | None = None) -> Path:
        """Write the online net as ``.npz`` (see :class:`NumpyPolicy` for the layout)."""
        return export_mlp(self.online, self.obs_shape, path, meta)


def export_mlp(net: nn.Sequential, obs_shape: Sequence[int], path: Path | str,
               meta: Mapping[str, Any] | None = None) -> Path:
    linears = [m for m in net if isinstance(m, nn.Linear)]
    arrays: dict[str, np.ndarray] = {
        "format": np.array(NPZ_FORMAT), "activation": np.array("relu"),
        "obs_shape": np.array(obs_shape, np.int64), "n_layers": np.array(len(linears), np.int64),
        "meta_json": np.array(json.dumps(dict(meta or {}), sort_keys=True)),
    }
    for i, lin in enumerate(linears):
        arrays[f"w{i}"] = lin.weight.detach().numpy().T.astype(np.float32)   # (in, out)
        arrays[f"b{i}"] = lin.bias.detach().numpy().astype(np.float32)        # (out,)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:   # a file object: np.savez would append ".npz" to a name without it
        np.savez(f, **arrays)
    return path


def policy_to_torch(policy: NumpyPolicy) -> nn.Sequential:
    """The same network as ``policy`` in torch (float32), e.g. to time it against the numpy one."""
    net = build_mlp(policy.obs_dim, [w.shape[1] for w, _ in policy.layers[:-1]], policy.n_actions)
    with torch.no_grad():
        for lin, (w, b) in zip([m for m in net if isinstance(m, nn.Linear)], policy.layers):
            lin.weight.copy_(torch.from_numpy(w.T.astype(np.float32)))
            lin.bias.copy_(torch.from_numpy(b.astype(np.float32)))
    return net.eval()


def inference_times(policy: NumpyPolicy, observations: np.ndarray, net: nn.Module | None = None,
                    repeats: int = 3) -> dict[str, Any]:
    """Per-decision time of one greedy action, numpy and torch (single thread), in microseconds.

    Each of ``observations`` (N, *obs_shape) is decided ``repeats`` times; returns median and p99 of
    the individual decisions for each, and the ratio of the medians (torch / numpy).
    """
    net = policy_to_torch(policy) if net is None else net
    obs = np.asarray(observations, np.float32).reshape(-1, policy.obs_dim)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        clock = time.perf_counter_ns
        t_np: list[int] = []
        t_torch: list[int] = []
        for rep in range(repeats + 1):   # the first pass warms caches and torch's dispatcher; not counted
            for o in obs:   # numpy and torch in separate passes so neither evicts the other's caches
                t0 = clock()
                policy.greedy_action(o)
                if rep:
                    t_np.append(clock() - t0)
            for o in obs:
                t0 = clock()
                with torch.inference_mode():
                    int(net(torch.from_numpy(o).unsqueeze(0)).argmax().item())
                if rep:
                    t_torch.append(clock() - t0)
    finally:
        torch.set_num_threads(threads)

    def stats(ns: list[int]) -> dict[str, float]:
        a = np.asarray(ns, np.float64) / 1e3
        return {"median_us": round(float(np.median(a)), 2), "p99_us": round(float(np.percentile(a, 99)), 2)}

    out = {"decisions": len(t_np), "numpy": stats(t_np), "torch": stats(t_torch)}
    out["torch_over_numpy_median"] = round(out["torch"]["median_us"] / max(out["numpy"]["median_us"], 1e-9), 2)
    return out


__all__ = ["AgentConfig", "PRESETS", "agent_config", "parse_overrides", "epsilon_at", "seed_everything",
           "Batch", "ReplayBuffer", "build_mlp", "td_targets", "DQNAgent", "export_mlp", "NumpyPolicy", "policy_to_torch",
           "inference_times", "NPZ_FORMAT"]
