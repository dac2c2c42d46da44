#!/usr/bin/env python3
"""Stable-Baselines3 env-steps/s: junction_gym.sb3.JunctionVecEnv (one batched handle, one
request per step) beside SB3's make_vec_env of single JunctionEnvs (DummyVecEnv, one request per
env per step), both on one `junction serve --threads 2` of this machine.

Two figures per path: stepping through the VecEnv interface with a random offered action
(MaskablePPO's mask query included: what SB3's rollout costs beyond the policy), and
MaskablePPO.learn (n_steps 64, torch.set_num_threads(1)). Prints one JSON object; bench/suite.py
runs it as its "sb3" section and renders `markdown()` into docs/benchmarks.md.

    .venv/bin/python bench/sb3.py --seconds 3 --envs 8
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np

Json = dict[str, Any]


def _step_rate(venv: Any, seconds: float, rng: np.random.Generator) -> float:
    from sb3_contrib.common.maskable.utils import get_action_masks

    venv.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        masks = get_action_masks(venv)
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        venv.step(actions)
        steps += venv.num_envs
    return steps / (time.perf_counter() - start)


def _learn_rate(venv: Any, timesteps: int) -> float:
    from sb3_contrib import MaskablePPO

    model = MaskablePPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=0)
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    return model.num_timesteps / (time.perf_counter() - start)


def measure(seconds: float = 3.0, envs: int = 8, timesteps: int = 4096) -> Json:
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    import junction_gym  # noqa: F401  (registers the ids)
    from junction_gym import Server
    from junction_gym.sb3 import JunctionVecEnv

    torch.set_num_threads(1)
    res: Json = {"envs": envs, "seconds": seconds, "timesteps": timesteps, "server_threads": 2}
    load_start = os.getloadavg()[0]
    with Server(threads=2) as server:
        makers = {
            "JunctionVecEnv": lambda: JunctionVecEnv(envs, server=server, density=0.1),
            "make_vec_env": lambda: make_vec_env(
                "junction/TJunctionLeft-v0",
                n_envs=envs,
                env_kwargs={"server": server, "density": 0.1},
            ),
        }
        for name, make in makers.items():
            venv = make()
            try:
                res[name] = {
                    "step": _step_rate(venv, seconds, np.random.default_rng(0)),
                    "learn": _learn_rate(venv, timesteps),
                }
            finally:
                venv.close()
    res["load"] = [load_start, os.getloadavg()[0]]
    return res


def markdown(res: Json | None) -> str:
    """The docs/benchmarks.md section's body."""
    if not res:
        return "_Not measured in this run (needs PyTorch and stable-baselines3: `make setup`)._"
    n = res["envs"]
    rows = [
        "| SB3 VecEnv | requests per step | env-steps/s, stepping "
        "| env-steps/s, MaskablePPO.learn |",
        "| --- | ---: | ---: | ---: |",
    ]
    for name, requests in (("JunctionVecEnv", "1"), ("make_vec_env", str(n))):
        r = res[name]
        rows.append(f"| `{name}` ({n} envs) | {requests} | {r['step']:,.0f} | {r['learn']:,.0f} |")
    fast, slow = res["JunctionVecEnv"], res["make_vec_env"]
    return (
        "\n".join(rows)
        + f"\n\nStepping: a random offered action per env through the VecEnv interface, mask query "
        f"included, {res['seconds']:g} s. Learning: MaskablePPO (n_steps 64, 2 epochs, "
        f"`torch.set_num_threads(1)`) for {res['timesteps']:,} timesteps (the policy's own "
        f"time is the same on both paths). The batched handle steps "
        f"{fast['step'] / slow['step']:.1f}× as fast and learns "
        f"{fast['learn'] / slow['learn']:.1f}× as fast. Server "
        f"`--threads {res['server_threads']}` over `ipc://` on the same machine "
        f"(load average {res['load'][0]:.1f} at the start, {res['load'][1]:.1f} at the end). "
        "Command: `.venv/bin/python bench/sb3.py`."
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--timesteps", type=int, default=4096)
    ap.add_argument("--markdown", action="store_true", help="print the docs section, not JSON")
    args = ap.parse_args()
    res = measure(args.seconds, args.envs, args.timesteps)
    print(markdown(res) if args.markdown else json.dumps(res))


if __name__ == "__main__":
    main()
