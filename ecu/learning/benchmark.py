"""Environment steps per second under a uniformly random policy.

    python -m ecu.learning.benchmark [--steps 2000] [--seed 0] [ENV_ID[:key=value,...] ...]

Without ids every registered environment is measured with its defaults, and the vehicle tasks
also with ``safety=False``. A step is one decision (5 Hz, 20 low-level frames for the vehicle
tasks); resets are counted in the time. The random policy is a pessimistic load for the vehicle
tasks: it lingers near other road users, where the safety filter runs (and solves its QP) on
most frames.
"""
from __future__ import annotations

import argparse
import sys
import time

import gymnasium as gym
import numpy as np

import ecu.learning


def steps_per_second(env_id: str, n_steps: int = 2000, seed: int = 0, **kwargs) -> dict:
    """Run ``n_steps`` random decisions; returns steps/s, episodes and the share of filter frames."""
    env = gym.make(env_id, **kwargs)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    episodes = filter_calls = ticks = 0
    t0 = time.perf_counter()
    for _ in range(n_steps):
        _, _, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
        if term or trunc:
            episodes += 1
            filter_calls += info.get("cbf_filter_calls", 0)
            ticks += int(round(info.get("time_s", 0.0) * 100))
            env.reset()
    elapsed = time.perf_counter() - t0
    env.close()
    return {"env_id": env_id, "kwargs": kwargs, "steps": n_steps, "seconds": elapsed,
            "steps_per_s": n_steps / elapsed, "episodes": episodes,
            "filter_frame_share": filter_calls / ticks if ticks else 0.0}


def _parse(spec: str) -> tuple[str, dict]:
    env_id, _, rest = spec.partition(":")
    kwargs = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        kwargs[key] = {"true": True, "false": False}.get(value.lower(), value)
        try:
            kwargs[key] = float(value) if "." in value else int(value)
        except ValueError:
            pass
    return env_id, kwargs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ecu.learning.benchmark", description=__doc__.splitlines()[0])
    parser.add_argument("envs", nargs="*", help="ENV_ID or ENV_ID:key=value,... (default: all)")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    specs = [_parse(s) for s in args.envs] or \
        [(i, {}) for i in ecu.learning.ENV_IDS] + [(i, {"safety": False}) for i in ecu.learning.ENV_IDS
                                                  if "Grid" not in i]
    for env_id, kwargs in specs:
        r = steps_per_second(env_id, args.steps, args.seed, **kwargs)
        extra = ",".join(f"{k}={v}" for k, v in kwargs.items())
        print(f"{env_id}{'[' + extra + ']' if extra else ''}: {r['steps_per_s']:.0f} steps/s "
              f"({r['steps']} steps, {r['episodes']} episodes, {r['seconds']:.1f} s, "
              f"filter on {100 * r['filter_frame_share']:.0f} % of frames)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
