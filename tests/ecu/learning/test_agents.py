"""DQN/DDQN agents, their training and evaluation commands, and the numpy policy the ECU runs.

Developed against gymnasium's CartPole-v1 and a tiny deterministic corridor registered here (the
rig's own environments live in ecu.learning and have their own tests).
"""
from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from ecu.learning.agents import (PRESETS, AgentConfig, DQNAgent, NumpyPolicy, ReplayBuffer, agent_config,
                                 epsilon_at, inference_times, parse_overrides, policy_to_torch, td_targets)
from ecu.learning.evaluate import EvalOptions, evaluate
from ecu.learning.tasks import TASKS, make_env
from ecu.learning.train import TrainOptions, train
from rig.cli import build_parser, main

CORRIDOR = "rig-test/Corridor-v0"


class CorridorEnv(gym.Env):
    """Cells 0..7, start in cell 2 or 3 (by the reset seed); cell 0 is a pit (collision), 7 the goal.

    Actions: 0 idle, 1 left, 2 right. Reward +1 at the goal, -1 in the pit, -0.01 per step; 30 steps
    at most. With ``safety=True`` (the default) a "safety layer" turns a step into the pit into idle.
    The observation is the one-hot cell, shaped (2, 4) like the rig's matrix observations.
    """

    metadata = {"render_modes": []}
    N, MAX_STEPS = 8, 30

    def __init__(self, safety: bool = True) -> None:
        self.cbf = safety
        self.observation_space = spaces.Box(0.0, 1.0, (2, 4), np.float32)
        self.action_space = spaces.Discrete(3)
        self.pos, self.t = 2, 0

    def _obs(self) -> np.ndarray:
        o = np.zeros(self.N, np.float32)
        o[self.pos] = 1.0
        return o.reshape(2, 4)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.t = int(self.np_random.integers(2, 4)), 0
        return self._obs(), {}

    def step(self, action):
        move = (0, -1, 1)[int(action)]
        if self.cbf and self.pos + move == 0:
            move = 0
        self.pos += move
        self.t += 1
        collision, success = self.pos == 0, self.pos == self.N - 1
        terminated = collision or success
        truncated = not terminated and self.t >= self.MAX_STEPS
        reward = 1.0 if success else (-1.0 if collision else -0.01)
        info = {"success": success, "collision": collision} if terminated or truncated else {}
        return self._obs(), reward, terminated, truncated, info


if CORRIDOR not in gym.registry:
    gym.register(id=CORRIDOR, entry_point=CorridorEnv)


# --- settings and schedule ---------------------------------------------------------------------------
def test_presets_are_the_seeds_settings():
    dqn, ddqn = PRESETS["dqn"], PRESETS["ddqn"]
    assert (dqn.hidden, dqn.learning_rate, dqn.warmup_steps, dqn.target_update, dqn.target_tau, dqn.double_q) \
        == ((32, 32), 1e-3, 1000, "soft", 0.01, False)
    assert (ddqn.hidden, ddqn.buffer_size, ddqn.batch_size, ddqn.learning_rate, ddqn.target_update,
            ddqn.target_sync_every, ddqn.eps_start, ddqn.eps_end, ddqn.eps_decay_steps, ddqn.gamma, ddqn.double_q) \
        == ((128, 128), 100_000, 64, 1e-3, "hard", 100, 1.0, 0.05, 200_000, 0.99, True)


def test_overrides_are_typed_and_checked():
    assert parse_overrides(["eps_decay_steps=5e3", "hidden=64,64", "double_q=false", "gamma=0.9"]) == \
        {"eps_decay_steps": 5000, "hidden": (64, 64), "double_q": False, "gamma": 0.9}
    assert agent_config("dqn", {"eps_decay_steps": 10}).eps_decay_steps == 10
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_overrides(["no_such_key=1"])
    with pytest.raises(ValueError, match="unknown preset"):
        agent_config("ppo")
    with pytest.raises(ValueError, match="target_update"):
        AgentConfig(target_update="sometimes")
    with pytest.raises(ValueError, match="batch_size"):
        agent_config("ddqn", {"buffer_size": 10})


def test_epsilon_falls_linearly_from_1_to_005_over_200k_steps_then_stays():
    cfg = PRESETS["ddqn"]
    assert epsilon_at(cfg, 0) == 1.0
    assert epsilon_at(cfg, 50_000) == pytest.approx(1.0 - 0.95 / 4)
    assert epsilon_at(cfg, 100_000) == pytest.approx(0.525)
    assert epsilon_at(cfg, 200_000) == pytest.approx(0.05)
    assert epsilon_at(cfg, 1_000_000) == pytest.approx(0.05)
    eps = [epsilon_at(cfg, t) for t in range(0, 250_000, 1000)]
    assert all(a >= b for a, b in zip(eps, eps[1:]))


# --- replay buffer -----------------------------------------------------------------------------------
def test_replay_buffer_wraps_around_and_overwrites_the_oldest():
    buf = ReplayBuffer(5, 2)
    for i in range(7):
        buf.add(np.full(2, i), i % 3, float(i), np.full(2, i + 1), i == 6)
    assert len(buf) == 5 and buf.pos == 2
    assert buf.obs[:, 0].tolist() == [5, 6, 2, 3, 4]
    assert buf.next_obs[:, 0].tolist() == [6, 7, 3, 4, 5]
    assert buf.rewards.tolist() == [5, 6, 2, 3, 4]
    assert buf.terminated.tolist() == [0, 1, 0, 0, 0]
    b = buf.sample(2000, np.random.default_rng(0))
    assert set(b.obs[:, 0].tolist()) == {2, 3, 4, 5, 6}
    np.testing.assert_array_equal(b.next_obs[:, 0], b.obs[:, 0] + 1)   # rows stay together
    np.testing.assert_array_equal(b.rewards, b.obs[:, 0])
    assert b.obs.dtype == np.float32 and b.actions.dtype == np.int64


def test_replay_buffer_is_preallocated():
    buf = ReplayBuffer(100_000, 25)
    assert buf.obs.shape == (100_000, 25) and buf.obs.dtype == np.float32
    before = buf.obs.ctypes.data
    for _ in range(10):
        buf.add(np.ones((5, 5)), 1, 0.0, np.ones((5, 5)), False)
    assert buf.obs.ctypes.data == before


# --- targets and learning ----------------------------------------------------------------------------
def _linear(weight: list[list[float]]) -> torch.nn.Linear:
    lin = torch.nn.Linear(2, 3, bias=False)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor(weight).T)   # rows: inputs, columns: actions
    return lin


def test_double_q_target_on_a_hand_made_batch():
    # next_obs are the unit vectors, so Q(s'_k) is row k of each net's table.
    online = _linear([[1.0, 3.0, 2.0],     # s'_1: online picks action 1
                      [5.0, 0.0, 1.0]])    # s'_2: online picks action 0
    target = _linear([[10.0, 4.0, 7.0],    # s'_1: target values action 1 at 4 (its own max is 10)
                      [2.0, 9.0, 3.0]])    # s'_2: terminal, not bootstrapped
    next_obs = torch.eye(2)
    rewards, terminated = torch.tensor([1.0, -1.0]), torch.tensor([0.0, 1.0])
    y_ddqn = td_targets(online, target, rewards, next_obs, terminated, gamma=0.9, double_q=True)
    y_dqn = td_targets(online, target, rewards, next_obs, terminated, gamma=0.9, double_q=False)
    torch.testing.assert_close(y_ddqn, torch.tensor([1.0 + 0.9 * 4.0, -1.0]))
    torch.testing.assert_close(y_dqn, torch.tensor([1.0 + 0.9 * 10.0, -1.0]))


def test_learn_minimises_the_mse_to_the_double_q_target_and_syncs_the_target_every_100_steps():
    agent = DQNAgent((3,), 2, PRESETS["ddqn"], seed=0)
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(100, 3)
    for _ in range(100):
        buf.add(rng.normal(size=3), int(rng.integers(2)), float(rng.normal()), rng.normal(size=3), rng.random() < 0.1)
    batch = buf.sample(64, rng)
    with torch.no_grad():
        obs = torch.from_numpy(batch.obs)
        q_sa = agent.online(obs).gather(1, torch.from_numpy(batch.actions)[:, None])[:, 0]
        nxt = torch.from_numpy(batch.next_obs)
        best = agent.online(nxt).argmax(1, keepdim=True)
        y = torch.from_numpy(batch.rewards) + 0.99 * (1 - torch.from_numpy(batch.terminated)) \
            * agent.target(nxt).gather(1, best)[:, 0]
        expected = float(((q_sa - y) ** 2).mean())
    loss, mean_q = agent.learn(batch)
    assert loss == pytest.approx(expected, rel=1e-6)
    assert mean_q == pytest.approx(float(q_sa.mean()), rel=1e-6)

    def same() -> bool:
        return all(torch.equal(a, b) for a, b in zip(agent.online.parameters(), agent.target.parameters()))

    assert not same()
    for _ in range(98):
        agent.learn(batch)
    assert agent.learn_steps == 99 and not same()
    agent.learn(batch)
    assert same()


def test_soft_target_update_moves_the_target_by_tau():
    agent = DQNAgent((3,), 2, PRESETS["dqn"], seed=0)
    rng = np.random.default_rng(2)
    buf = ReplayBuffer(64, 3)
    for _ in range(64):
        buf.add(rng.normal(size=3), int(rng.integers(2)), 1.0, rng.normal(size=3), False)
    before = [p.detach().clone() for p in agent.target.parameters()]
    agent.learn(buf.sample(64, rng))
    for p_t, p_old, p in zip(agent.target.parameters(), before, agent.online.parameters()):
        torch.testing.assert_close(p_t, 0.99 * p_old + 0.01 * p)


# --- reproducibility and learning --------------------------------------------------------------------
def test_the_same_seed_reproduces_the_first_1000_losses_exactly(tmp_path):
    def run(seed: int, name: str):
        return train(TrainOptions(task="CartPole-v1", seed=seed, steps=2000, preset="ddqn", out=tmp_path / name,
                                  plots=False, progress=False))

    a, b, c = run(7, "a"), run(7, "b"), run(8, "c")
    assert len(a.losses) >= 1000
    np.testing.assert_array_equal(a.losses[:1000], b.losses[:1000])
    assert (tmp_path / "a" / "episodes.csv").read_text() == (tmp_path / "b" / "episodes.csv").read_text()
    assert not np.array_equal(a.losses[:1000], c.losses[:1000])


def test_the_same_seed_reproduces_the_first_1000_losses_on_the_lane_change_task(tmp_path):
    """The rig's own task (vehicle model, ECU low level, CBF filter): 2000 steps, losses from
    learning step 1 (after the 1000 warm-up steps) on, bit for bit."""
    import ecu.learning  # noqa: F401 - registers the tasks

    def run(name: str):
        return train(TrainOptions(task="lane3", seed=3, steps=2000, preset="ddqn", out=tmp_path / name,
                                  plots=False, progress=False))

    a, b = run("a"), run("b")
    assert len(a.losses) >= 1000
    np.testing.assert_array_equal(a.losses[:1000], b.losses[:1000])


def test_dqn_learns_cartpole_within_5000_steps(tmp_path):
    r = train(TrainOptions(task="CartPole-v1", seed=0, steps=5000, preset="dqn", out=tmp_path,
                           overrides={"eps_decay_steps": 2500}, plots=False, progress=False))
    first = np.mean([e["reward"] for e in r.episodes[:20]])   # nearly random actions: about 22
    res = evaluate(EvalOptions(task="CartPole-v1", weights=tmp_path / "policy.npz", episodes=10,
                               out=tmp_path / "eval" / "eval_cbf.json", progress=False, timing=False))
    assert first < 40
    assert res["summary"]["mean_reward"] > 100, res["summary"]
    assert res["summary"]["success_rate"] is None and res["summary"]["collisions"] is None


# --- the numpy policy --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    agent = DQNAgent((5, 5), 3, PRESETS["ddqn"], seed=3)
    path = agent.export(tmp_path_factory.mktemp("policy") / "lane.npz", {"task": "lane3"})
    return agent, path


def test_numpy_policy_agrees_with_the_torch_network(exported):
    agent, path = exported
    policy = NumpyPolicy.load(path)
    assert policy.obs_shape == (5, 5) and policy.n_actions == 3 and policy.meta == {"task": "lane3"}
    obs = np.random.default_rng(0).normal(scale=3.0, size=(500, 5, 5)).astype(np.float32)
    with torch.no_grad():
        q_torch = agent.online(torch.from_numpy(obs.reshape(500, 25))).numpy()
    q_np = policy.q_values(obs)
    np.testing.assert_allclose(q_np, q_torch, rtol=1e-5, atol=1e-5)
    assert [policy.greedy_action(o) for o in obs] == q_torch.argmax(1).tolist()
    assert [policy.act(o) for o in obs[:50]] == q_torch[:50].argmax(1).tolist()
    np.testing.assert_allclose(policy.q_values(obs[0]), q_torch[0], rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        np.testing.assert_allclose(policy_to_torch(policy)(torch.from_numpy(obs.reshape(500, 25))).numpy(), q_torch,
                                   rtol=1e-6, atol=1e-6)
    with np.load(path) as z:
        assert all(z[k].dtype == np.float32 for k in z.files if k[0] in "wb" and k[1:].isdigit())
    assert path.stat().st_size < 100_000


def test_numpy_policy_refuses_bad_input(exported, tmp_path):
    _, path = exported
    policy = NumpyPolicy.load(path)
    bad = np.zeros((5, 5))
    bad[2, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        policy.act(bad)
    with pytest.raises(ValueError, match="25 finite"):
        policy.act(np.zeros(24))
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a"):
        NumpyPolicy.load(tmp_path / "other.npz")
    with pytest.raises(ValueError, match="cannot read"):
        NumpyPolicy.load(tmp_path / "missing.npz")


def test_numpy_inference_is_faster_than_torch_per_decision(exported):
    _, path = exported
    policy = NumpyPolicy.load(path)
    obs = np.random.default_rng(1).normal(size=(300, 5, 5))
    t = inference_times(policy, obs, repeats=3)
    assert t["decisions"] == 900
    assert 0 < t["numpy"]["median_us"] <= t["numpy"]["p99_us"]
    assert t["torch_over_numpy_median"] > 1.5, t   # about 4x on an idle core


# --- the command line, end to end on the corridor ------------------------------------------------------
def test_rig_train_and_eval_on_the_corridor(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", CORRIDOR, "--seed", "0", "--steps", "3000", "--preset", "dqn", "--out", str(out),
               "--set", "eps_decay_steps=1500", "--checkpoint-every", "1000", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    assert "steps/s" in capsys.readouterr().out
    for name in ("episodes.csv", "learning.csv", "reward.png", "episode_steps.png", "loss.png", "mean_q.png",
                 "policy.npz", "model_card.json", "model_card.md"):
        assert (out / name).stat().st_size > 0, name
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == \
        ["step_00001000.pt", "step_00002000.pt", "step_00003000.pt"]
    ckpt = torch.load(out / "checkpoints" / "step_00003000.pt", weights_only=True)
    assert set(ckpt) >= {"online", "target", "optimizer", "step", "config", "seed"} and ckpt["step"] == 3000

    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["episode", "end_step", "reward", "steps", "loss_mean", "mean_q", "epsilon", "success",
                             "collision", "terminated", "truncated"]
    assert all(r["success"] in ("0", "1") and r["collision"] in ("0", "1") for r in rows)
    assert sum(int(r["steps"]) for r in rows) <= 3000
    with open(out / "learning.csv") as f:
        learn_rows = list(csv.DictReader(f))
    assert len(learn_rows) == 20 and learn_rows[-1]["learn_step"] == "2000"   # 2000 learning steps after warm-up

    card = json.loads((out / "model_card.json").read_text())
    assert card["seed"] == 0 and card["preset"] == "dqn" and card["settings"]["hidden"] == [32, 32]
    assert card["settings"]["eps_decay_steps"] == 1500 and card["training"]["cpu_time_s"] > 0
    assert card["curves"] == {"reward": "reward.png", "episode_steps": "episode_steps.png", "loss": "loss.png",
                              "mean_q": "mean_q.png"}
    assert card["weights"] == "policy.npz" and card["inference"]["numpy"]["median_us"] > 0
    assert "--set eps_decay_steps=1500" in card["command"]

    weights = str(out / "policy.npz")
    assert main(["eval", CORRIDOR, "--weights", weights, "--episodes", "30", "--update-card", "--quiet",
                 "--out", str(out / "eval_cbf.json")]) == 0
    text = capsys.readouterr().out
    assert "CBF on" in text and "per decision: numpy median" in text
    res = json.loads((out / "eval_cbf.json").read_text())
    assert res["seeds"] == [10_000, 10_029] and len(res["episodes"]) == 30
    assert [e["seed"] for e in res["episodes"]] == list(range(10_000, 10_030))
    assert res["summary"]["success_rate"] == 1.0 and res["summary"]["collisions"] == 0   # it learned the task

    assert main(["eval", CORRIDOR, "--weights", weights, "--episodes", "30", "--no-cbf", "--seed0", "500",
                 "--update-card", "--quiet", "--out", str(tmp_path / "nocbf.json")]) == 0
    res = json.loads((tmp_path / "nocbf.json").read_text())
    assert res["layer"] == "no_cbf" and res["env_kwargs"] == {"safety": False} and res["seeds"] == [500, 529]
    card = json.loads((out / "model_card.json").read_text())
    assert set(card["evaluation"]) == {"cbf", "no_cbf"}
    md = (out / "model_card.md").read_text()
    assert "CBF on" in md and "CBF off" in md and "![reward](reward.png)" in md


def test_corridor_without_the_layer_lets_a_bad_policy_collide(tmp_path):
    """The --no-cbf path really reaches the environment: an always-left policy falls into the pit."""
    lin = torch.nn.Sequential(torch.nn.Linear(8, 3))
    with torch.no_grad():
        lin[0].weight.zero_()
        lin[0].bias.copy_(torch.tensor([0.0, 1.0, 0.0]))
    from ecu.learning.agents import export_mlp
    path = export_mlp(lin, (2, 4), tmp_path / "left.npz")
    on = evaluate(EvalOptions(task=CORRIDOR, weights=path, episodes=10, out=tmp_path / "on.json",
                              progress=False, timing=False))
    off = evaluate(EvalOptions(task=CORRIDOR, weights=path, episodes=10, cbf=False, out=tmp_path / "off.json",
                               progress=False, timing=False))
    assert on["summary"]["collisions"] == 0 and on["summary"]["truncated"] == 10
    assert off["summary"]["collisions"] == 10 and off["summary"]["success_rate"] == 0.0


def test_unknown_tasks_and_keywords_fail_with_a_clear_message(tmp_path, capsys):
    assert main(["train", "vve-rig/NoSuchTask-v0", "--seed", "0", "--steps", "10", "--out", str(tmp_path / "x"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "vve-rig/NoSuchTask-v0" in err and "lane3 = vve-rig/LaneChange3-v0" in err
    with pytest.raises(ValueError, match=r"does not take \['cbf'\]"):
        make_env("cartpole", cbf=False)
    assert main(["train", "cartpole", "--seed", "0", "--set", "gamma=lots", "--quiet"]) == 2
    assert "gamma" in capsys.readouterr().err


def test_cli_help_names_every_task_alias():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    help_text = sub.choices["train"].format_help() + sub.choices["eval"].format_help()
    assert all(alias in help_text for alias in TASKS)


def test_training_environment_settings_are_parsed_and_checked_by_the_environment():
    from ecu.learning.tasks import make_env
    from ecu.learning.train import parse_env_kwargs
    kw = parse_env_kwargs(["time_limit_s=40", "safety=false", "safety_controller=hocbf_qp", "n_lanes=3"])
    assert kw == {"time_limit_s": 40, "safety": False, "safety_controller": "hocbf_qp", "n_lanes": 3}
    env = make_env("lane3", **{k: v for k, v in kw.items() if k != "n_lanes"})
    assert env.unwrapped.config.time_limit_s == 40.0 and env.unwrapped.max_steps == 200
    env.close()
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_env_kwargs(["time_limit_s"])
    with pytest.raises(ValueError, match="unknown parameter"):
        make_env("lane3", bogus=1.0)


def test_rig_eval_env_makes_the_task_as_the_agent_was_trained(tmp_path, capsys):
    """``rig eval --env KEY=VALUE``: the crosswalk_profile agent was trained with the report's braking
    profile under it (``--env stop_profile=constant_decel``); it is evaluated the same way."""
    from pathlib import Path
    weights = Path(__file__).resolve().parents[3] / "ecu" / "policies" / "crosswalk_profile" / "policy.npz"
    out = tmp_path / "eval_cbf.json"
    assert main(["eval", "crosswalk", "--weights", str(weights), "--episodes", "3", "--quiet", "--out", str(out),
                 "--env", "stop_profile=constant_decel"]) == 0
    res = json.loads(out.read_text())
    assert res["env_kwargs"] == {"stop_profile": "constant_decel"}   # over the task's defaults (its layer on)
    assert main(["eval", "crosswalk", "--weights", str(weights), "--episodes", "1", "--quiet",
                 "--out", str(tmp_path / "bad.json"), "--env", "stop_profile=smooth"]) == 2
    assert "stop_profile" in capsys.readouterr().err
