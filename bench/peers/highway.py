"""Steps per second of highway-env's ``intersection-v0`` (Python) or EnvPool's C++ port of it.

    .venv-peers/bin/python bench/peers/highway.py --impl highway-env|envpool [--seconds 3] [--json]

Default configuration of each (one policy step = 1 s of simulated time, 15 simulation sub-steps),
no rendering, uniformly random actions, episodes reset as they end (resets counted as time, not
as steps). Prints one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def timed(step: Callable[[], bool], seconds: float) -> tuple[int, int, float]:
    """Steps (`step` says whether an episode ended) for up to 1 s of warm-up, then for
    `seconds`; returns the measured steps, episodes ended and wall time."""

    def loop(secs: float) -> tuple[int, int, float]:
        steps = episodes = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < secs:
            episodes += step()
            steps += 1
        return steps, episodes, time.perf_counter() - t0

    loop(min(1.0, seconds))
    return loop(seconds)


def run_highway(seconds: float) -> dict[str, Any]:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    env = gym.make("intersection-v0")
    cfg = env.unwrapped.config
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_actions = int(env.action_space.n)

    def step() -> bool:
        _, _, term, trunc, _ = env.step(int(rng.integers(n_actions)))
        if term or trunc:
            env.reset()
        return bool(term or trunc)

    steps, episodes, wall = timed(step, seconds)
    return {
        "impl": "highway-env",
        "version": version("highway-env"),
        "env": "intersection-v0",
        "steps": steps,
        "episodes": episodes,
        "seconds": wall,
        "steps_per_second": steps / wall,
        "simulated_seconds_per_step": 1.0 / cfg["policy_frequency"],
        "simulation_frequency": cfg["simulation_frequency"],
    }


def run_envpool(seconds: float) -> dict[str, Any]:
    import envpool

    env = envpool.make("Intersection-v0", env_type="gymnasium", num_envs=1, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    n_actions = int(env.action_space.n)

    def step() -> bool:
        # EnvPool resets a finished env itself on the next step (that step is counted too).
        _, _, term, trunc, _ = env.step(rng.integers(n_actions, size=1))
        return bool(term[0] or trunc[0])

    steps, episodes, wall = timed(step, seconds)
    cfg = env.spec.config
    return {
        "impl": "envpool",
        "version": version("envpool"),
        "env": "Intersection-v0",
        "steps": steps,
        "episodes": episodes,
        "seconds": wall,
        "steps_per_second": steps / wall,
        "simulated_seconds_per_step": 1.0 / cfg.policy_frequency,
        "simulation_frequency": cfg.simulation_frequency,
    }


def version(dist: str) -> str:
    from importlib.metadata import version as v

    return v(dist)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--impl", choices=["highway-env", "envpool"], required=True)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = run_highway(args.seconds) if args.impl == "highway-env" else run_envpool(args.seconds)
    print(f"{out['impl']} {out['env']}: {out['steps_per_second']:.0f} steps/s")
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
