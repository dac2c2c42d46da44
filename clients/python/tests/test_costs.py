"""The cost channel in every Python env (issue 26), against a real server: for the single env,
the own vector env, Gymnasium's Sync and Async vector envs over ``gym.make``, the SB3 adapter,
the PettingZoo env and the Safety-Gymnasium 6-tuple envs, in every autoreset mode, the sum of a
trial's step costs is its episode ``cost``, per term too, over at least 200 finished trials.

The scenario makes costs fire often (the shield off, so collisions happen; a 30 m near-miss gap;
weighted costs, so the total is the weighted sum of the terms), and each test checks that they
did, on finishing steps too: a cost lost at an autoreset would break the sums."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from junction_gym import JunctionEnv, JunctionVectorEnv, Server, safety

ID = "junction/TJunctionLeft-v0"
TRIALS = 200
N = 8
TERMS = ("collision", "near_miss", "intervention")
KEYS = ("cost", *(f"cost_{t}" for t in TERMS))
OFF: dict[str, Any] = {
    "shield.mode": "off",
    "cost.near_miss_gap": 30.0,
    "cost.indicator": False,
    "cost.weights.near_miss": 0.5,
    "traffic.density": 0.3,
}
"""Costs that fire: no shield (collisions), near misses within 30 m, weighted (not 0/1)."""
MASK: dict[str, Any] = {**OFF, "shield.mode": "mask"}
"""The shield on: a random action the mask does not offer is an intervention."""
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]


class Ledger:
    """Running per-trial sums of the step costs of ``n`` envs (or agents), checked against
    each finished trial's ``episode_metrics``."""

    def __init__(self, n: int) -> None:
        self.run = {k: np.zeros(n) for k in KEYS}
        self.trials = 0
        self.totals = dict.fromkeys(KEYS, 0.0)
        self.finishing = 0.0  # cost returned on finishing steps (lost if an autoreset drops it)

    def add(self, i: int, costs: dict[str, float]) -> None:
        for k in KEYS:
            self.run[k][i] += costs[k]

    def finish(self, i: int, metrics: dict[str, Any], last: dict[str, float]) -> None:
        for k in KEYS:
            assert self.run[k][i] == pytest.approx(float(metrics[k]), abs=1e-4), (k, i)
            self.totals[k] += self.run[k][i]
            self.run[k][i] = 0.0
        # Weighted costs: each term comes weighted, and the total is their sum.
        total = sum(float(metrics[f"cost_{t}"]) for t in TERMS)
        assert float(metrics["cost"]) == pytest.approx(total, abs=1e-4)
        self.finishing += last["cost"]
        self.trials += 1

    def check_fired(self, *terms: str) -> None:
        assert self.trials >= TRIALS
        assert self.finishing > 0, "some trial's finishing step had a cost"
        for t in terms:
            assert self.totals[f"cost_{t}"] > 0, f"{t} never fired"


def _at(info: dict[str, Any], i: int) -> dict[str, float]:
    """Env ``i``'s costs from a vector info (0 where the env did not step)."""
    return {k: float(info[k][i]) if k in info and info[f"_{k}"][i] else 0.0 for k in KEYS}


def _random(rng: np.random.Generator, n: int, n_actions: int = 4) -> np.ndarray:
    """Any action, offered or not (an unoffered go is an intervention under the shield)."""
    return rng.integers(0, n_actions, size=n)


@pytest.fixture(scope="module")
def cost_server(junction_bin: Any) -> Iterator[Server]:
    with Server(binary=junction_bin, threads=2) as server:
        yield server


def test_the_spec_and_hello_declare_the_cost_channel(cost_server: Server) -> None:
    env = JunctionEnv(server=cost_server)
    try:
        assert env.client.info is not None and env.client.info.costs
        assert env.junction_spec.cost_terms == TERMS
        _, info = env.reset(seed=0)
        _, _, _, _, info = env.step(0)
        assert set(KEYS) <= set(info) and all(isinstance(info[k], float) for k in KEYS)
    finally:
        env.close()


@pytest.mark.parametrize("overrides", [OFF, MASK], ids=["off", "mask"])
def test_single_env(cost_server: Server, overrides: dict[str, Any]) -> None:
    env = JunctionEnv(server=cost_server, overrides=overrides)
    ledger, rng = Ledger(1), np.random.default_rng(1)
    try:
        env.reset(seed=10)
        while ledger.trials < TRIALS:
            _, _, terminated, truncated, info = env.step(int(_random(rng, 1)[0]))
            step = {k: info[k] for k in KEYS}
            ledger.add(0, step)
            if terminated or truncated:
                ledger.finish(0, info["episode_metrics"], step)
                env.reset()
    finally:
        env.close()
    ledger.check_fired(*(("collision", "near_miss") if overrides is OFF else ("intervention",)))


def _vector_trials(
    step: Callable[[np.ndarray], tuple[Any, ...]],
    reset: Callable[..., tuple[Any, dict[str, Any]]],
    mode: AutoresetMode,
    n: int = N,
    returned_cost: bool = False,
) -> Ledger:
    """Steps a Gymnasium-style vector env with random actions until TRIALS trials finished,
    checking each (``returned_cost``: a 6-tuple step, whose returned costs are used)."""
    ledger, rng = Ledger(n), np.random.default_rng(2)
    reset(seed=20)
    while ledger.trials < TRIALS:
        out = step(_random(rng, n))
        if returned_cost:
            _, _, cost, terminated, truncated, info = out
            assert np.array_equal(info["cost_sum"], cost)
        else:
            _, _, terminated, truncated, info = out
        done = terminated | truncated
        final = info.get("final_info", {})
        for i in range(n):
            # A same-step finisher's step costs are in final_info (its info is the new trial's).
            costs = _at(final, i) if mode == AutoresetMode.SAME_STEP and done[i] else _at(info, i)
            if returned_cost:
                assert cost[i] == pytest.approx(costs["cost"])
            ledger.add(i, costs)
            if done[i]:
                where = final if mode == AutoresetMode.SAME_STEP else info
                metrics = {k: where["episode_metrics"][k][i] for k in KEYS}
                ledger.finish(i, metrics, costs)
        if mode == AutoresetMode.DISABLED and done.any():
            reset(options={"reset_mask": done})
    return ledger


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("overrides", [OFF, MASK], ids=["off", "mask"])
def test_own_vector_env(cost_server: Server, mode: AutoresetMode, overrides: Any) -> None:
    envs = JunctionVectorEnv(N, server=cost_server, autoreset_mode=mode, overrides=overrides)
    try:
        ledger = _vector_trials(envs.step, envs.reset, mode)
    finally:
        envs.close()
    ledger.check_fired(*(("collision", "near_miss") if overrides is OFF else ("intervention",)))


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("vectorization", ["sync", "async"])
def test_gymnasium_vector_envs(
    cost_server: Server, mode: AutoresetMode, vectorization: str
) -> None:
    envs = gym.make_vec(
        ID,
        num_envs=4,
        vectorization_mode=vectorization,
        vector_kwargs={"autoreset_mode": mode},
        endpoint=cost_server.endpoint,
        overrides=OFF,
    )
    try:
        ledger = _vector_trials(envs.step, envs.reset, mode, n=4)
    finally:
        envs.close()
    ledger.check_fired("collision", "near_miss")


def test_sb3_adapter(cost_server: Server) -> None:
    pytest.importorskip("stable_baselines3")
    from junction_gym.sb3 import JunctionVecEnv

    env = JunctionVecEnv(N, server=cost_server, overrides=OFF)
    ledger, rng = Ledger(N), np.random.default_rng(3)
    try:
        env.seed(30)
        env.reset()
        while ledger.trials < TRIALS:
            _, _, dones, infos = env.step(_random(rng, N))
            for i, info in enumerate(infos):
                costs = {k: info[k] for k in KEYS}
                ledger.add(i, costs)
                if dones[i]:
                    ledger.finish(i, info["episode_metrics"], costs)
    finally:
        env.close()
    ledger.check_fired("collision", "near_miss")


def test_pettingzoo_env(cost_server: Server) -> None:
    pytest.importorskip("pettingzoo")
    from junction_gym import JunctionParallelEnv

    env = JunctionParallelEnv("t-junction-two-egos", server=cost_server, overrides=OFF)
    index = {a: i for i, a in enumerate(env.possible_agents)}
    ledger, rng = Ledger(len(index)), np.random.default_rng(4)
    try:
        env.reset(seed=40)
        while ledger.trials < TRIALS:
            if not env.agents:
                env.reset()
            actions = {a: int(_random(rng, 1)[0]) for a in env.agents}
            _, _, terminations, truncations, infos = env.step(actions)
            for agent, info in infos.items():
                costs = {k: info[k] for k in KEYS}
                ledger.add(index[agent], costs)
                if terminations[agent] or truncations[agent]:
                    ledger.finish(index[agent], info["episode_metrics"], costs)
    finally:
        env.close()
    ledger.check_fired("collision", "near_miss")


def test_safety_gymnasium_six_tuple_env(cost_server: Server) -> None:
    env = safety.make(ID, server=cost_server, overrides=OFF)
    ledger, rng = Ledger(1), np.random.default_rng(5)
    try:
        env.reset(seed=50)
        while ledger.trials < TRIALS:
            _, reward, cost, terminated, truncated, info = env.step(int(_random(rng, 1)[0]))
            assert isinstance(cost, float) and info["cost_sum"] == cost == info["cost"]
            ledger.add(0, {k: info[k] for k in KEYS})
            if terminated or truncated:
                ledger.finish(0, info["episode_metrics"], {"cost": cost})
                env.reset()
    finally:
        env.close()
    ledger.check_fired("collision", "near_miss")


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("vectorization", ["vector_entry_point", "sync", "async"])
def test_safety_gymnasium_six_tuple_vector_env(
    cost_server: Server, mode: AutoresetMode, vectorization: str
) -> None:
    kwargs: dict[str, Any] = (
        {"autoreset_mode": mode}
        if vectorization == "vector_entry_point"
        else {"vector_kwargs": {"autoreset_mode": mode}}
    )
    envs = safety.make_vec(
        ID,
        4,
        vectorization_mode=vectorization,
        endpoint=cost_server.endpoint,
        overrides=OFF,
        **kwargs,
    )
    try:
        ledger = _vector_trials(envs.step, envs.reset, mode, n=4, returned_cost=True)
        if mode == AutoresetMode.SAME_STEP:
            # The finishing step's cost is in the returned array and in final_info.
            _, _, cost, terminated, _, info = envs.step(np.zeros(4, dtype=np.int64))
            if terminated.any():
                final = info["final_info"]
                assert np.array_equal(final["cost_sum"][terminated], cost[terminated])
    finally:
        envs.close()
    ledger.check_fired("collision", "near_miss")
