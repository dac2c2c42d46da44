"""Throughput of the Python clients: env-steps per second of JunctionEnv and JunctionVectorEnv.

    .venv/bin/python clients/python/bench.py                  # single env, vector 16/64/256
    .venv/bin/python clients/python/bench.py --envs 256 --seconds 10 --transport tcp
    .venv/bin/python clients/python/bench.py --endpoint tcp://127.0.0.1:5555   # a running server

The policy picks a random offered action per env (vectorised with numpy, so it costs little),
so episodes end as they do in training: a go is fast-forwarded to the outcome. Every env stays in
its episode loop (next-step autoreset for the vector env; reset after each episode for the
single env, its reset counted as time but not as a step). An env-step is one agent decision of
one env. Prints a table, then the same figures as one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Any

import numpy as np

from junction_gym import JunctionEnv, JunctionVectorEnv, Server


def random_offered(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A uniformly random offered action per row of ``mask`` (wait where nothing is offered)."""
    scores = rng.random(mask.shape) * mask
    scores[:, 0] += 1e-9  # wait wins where nothing is offered
    return scores.argmax(axis=1)


def bench_single(seconds: float, rng: np.random.Generator, **env_kwargs: Any) -> dict[str, Any]:
    env = JunctionEnv(**env_kwargs)
    try:
        _, info = env.reset(seed=0)
        steps = episodes = 0
        started = time.perf_counter()
        deadline = started + seconds
        while True:
            mask = info["action_mask"][None, :]
            _, _, terminated, truncated, info = env.step(int(random_offered(mask, rng)[0]))
            steps += 1
            if terminated or truncated:
                episodes += 1
                _, info = env.reset()
                if time.perf_counter() >= deadline:
                    break
        elapsed = time.perf_counter() - started
    finally:
        env.close()
    return _result("single", 1, steps, episodes, elapsed)


def bench_vector(
    num_envs: int, seconds: float, rng: np.random.Generator, **env_kwargs: Any
) -> dict[str, Any]:
    env = JunctionVectorEnv(num_envs, autoreset_mode="next-step", **env_kwargs)
    try:
        _, info = env.reset(seed=0)
        for _ in range(3):  # warm up
            _, _, _, _, info = env.step(random_offered(info["action_mask"], rng))
        batches = episodes = 0
        started = time.perf_counter()
        deadline = started + seconds
        while time.perf_counter() < deadline:
            _, _, terminated, truncated, info = env.step(random_offered(info["action_mask"], rng))
            batches += 1
            episodes += int(np.count_nonzero(terminated | truncated))
        elapsed = time.perf_counter() - started
    finally:
        env.close()
    return _result("vector", num_envs, batches * num_envs, episodes, elapsed)


def _result(kind: str, num_envs: int, steps: int, episodes: int, elapsed: float) -> dict[str, Any]:
    return {
        "env": kind,
        "num_envs": num_envs,
        "env_steps": steps,
        "episodes": episodes,
        "seconds": round(elapsed, 3),
        "env_steps_per_second": round(steps / elapsed, 1),
        "batches_per_second": round(steps / num_envs / elapsed, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", default="16,64,256", help="vector sizes, comma-separated")
    parser.add_argument("--seconds", type=float, default=5.0, help="per measurement")
    parser.add_argument("--scenario", default="t-junction-left")
    parser.add_argument("--endpoint", help="a running server (default: launch one)")
    parser.add_argument("--transport", choices=["ipc", "tcp"], help="for the launched server")
    parser.add_argument("--threads", type=int, help="--threads of the launched server")
    parser.add_argument("--no-single", action="store_true", help="skip the single env")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.envs.split(",") if s.strip()]
    rng = np.random.default_rng(0)

    server: Server | None = None
    threads: int | None = None
    version: str | None = None
    if args.endpoint is None:
        server = Server(transport=args.transport, threads=args.threads)
        endpoint = server.endpoint
        threads = server.info.threads
        version = server.info.server
    else:
        endpoint = args.endpoint
    kwargs: dict[str, Any] = {"scenario": args.scenario, "endpoint": endpoint}
    results: list[dict[str, Any]] = []
    try:
        if not args.no_single:
            results.append(bench_single(args.seconds, rng, **kwargs))
        for n in sizes:
            results.append(bench_vector(n, args.seconds, rng, **kwargs))
    finally:
        if server is not None:
            server.close()

    print(f"junction-gym benchmark: {args.scenario}, server {version or '?'} at {endpoint}")
    print(f"{'env':<8}{'num_envs':>9}{'env-steps/s':>14}{'batches/s':>12}{'episodes':>10}")
    for r in results:
        print(
            f"{r['env']:<8}{r['num_envs']:>9}{r['env_steps_per_second']:>14,.0f}"
            f"{r['batches_per_second']:>12,.1f}{r['episodes']:>10}"
        )
    summary = {
        "scenario": args.scenario,
        "endpoint": endpoint,
        "server": version,
        "server_threads": threads,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "seconds_per_run": args.seconds,
        "results": results,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
