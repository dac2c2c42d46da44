"""Steps per second of MetaDrive's ``SafeMetaDriveEnv``, the safe-RL env with a cost channel.

    .venv-peers/bin/python bench/peers/metadrive_safe.py [--seconds 3] [--json]

``SafeMetaDriveEnv()`` with its default configuration: headless (``use_render=False``), the
lidar-and-state observation, 100 procedurally generated maps, traffic density 0.05, accident
probability 0.8. Uniformly random actions from its action space; episodes reset as they end
(resets counted as time, not as steps, as in highway.py; they are also timed apart). One step is
``decision_repeat`` physics steps of ``physics_world_step_size`` each (both read from the env's
config, as are the cost weights); every step's ``info["cost"]`` is summed. Prints one JSON object
on the last line.

MetaDrive's wheel carries no assets (textures, 3-D models): its engine downloads them from the
project's release page when it first starts, which fails on a machine that reaches only package
registries (``urllib.error.URLError: <urlopen error [Errno -2] Name or service not known>``).
Headless with the default flat terrain nothing reads them, so when they are absent this script
skips that download (``BaseEngine.try_pull_asset``) and says so in its JSON; anything that did
need them would fail to load, and the run with it.
"""

from __future__ import annotations

import argparse
import json
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np


def skip_asset_download_if_absent() -> str:
    """Whether MetaDrive's assets are installed; when not, its engine's download is skipped."""
    from metadrive.engine.asset_loader import AssetLoader
    from metadrive.engine.base_engine import BaseEngine

    if Path(AssetLoader.asset_path, "version.txt").exists():
        return "installed"
    BaseEngine.try_pull_asset = staticmethod(lambda: None)  # type: ignore[method-assign]
    return "absent: the engine's download was skipped (headless reads none)"


def run(seconds: float) -> dict[str, Any]:
    assets = skip_asset_download_if_absent()
    from metadrive.envs.safe_metadrive_env import SafeMetaDriveEnv

    env = SafeMetaDriveEnv()
    cfg = env.config
    t = time.perf_counter()
    obs, _ = env.reset()
    first_reset = time.perf_counter() - t
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    cost = 0.0
    cost_steps = 0
    reset_time = 0.0

    def step() -> bool:
        nonlocal cost, cost_steps, reset_time
        _, _, term, trunc, info = env.step(rng.uniform(low, high))
        cost += float(info["cost"])  # a KeyError here fails the run: the channel must be there
        cost_steps += info["cost"] > 0
        if term or trunc:
            t = time.perf_counter()
            env.reset()
            reset_time += time.perf_counter() - t
        return bool(term or trunc)

    def loop(secs: float) -> tuple[int, int, float]:
        steps = episodes = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < secs:
            episodes += step()
            steps += 1
        return steps, episodes, time.perf_counter() - t0

    loop(min(1.0, seconds))
    cost = 0.0
    cost_steps = 0
    reset_time = 0.0
    steps, episodes, wall = loop(seconds)
    repeat = int(cfg["decision_repeat"])
    dt = float(cfg["physics_world_step_size"])
    out = {
        "impl": "metadrive",
        "version": version("metadrive-simulator"),
        "env": "SafeMetaDriveEnv",
        "steps": steps,
        "episodes": episodes,
        "seconds": wall,
        "steps_per_second": steps / wall,
        "steps_per_second_excluding_resets": steps / max(wall - reset_time, 1e-9),
        "reset_seconds": reset_time,
        "first_reset_seconds": first_reset,
        "simulated_seconds_per_step": repeat * dt,
        "decision_repeat": repeat,
        "physics_world_step_size": dt,
        "observation_shape": list(np.shape(obs)),
        "lidar": {k: cfg["vehicle_config"]["lidar"][k] for k in ("num_lasers", "distance")},
        "action_shape": list(env.action_space.shape or ()),
        "cost_per_step": cost / max(steps, 1),
        "steps_with_cost": int(cost_steps),
        "cost_weights": {
            k: float(cfg[k])
            for k in ("crash_vehicle_cost", "crash_object_cost", "out_of_road_cost")
        },
        "config": {
            k: cfg[k]
            for k in (
                "use_render",
                "num_scenarios",
                "traffic_density",
                "accident_prob",
                "horizon",
                "crash_vehicle_done",
                "crash_object_done",
                "out_of_road_done",
            )
        },
        "assets": assets,
    }
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = run(args.seconds)
    print(f"{out['impl']} {out['env']}: {out['steps_per_second']:.0f} steps/s")
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
