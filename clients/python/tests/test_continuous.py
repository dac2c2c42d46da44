"""The continuous-action variant (``action_space="continuous"``, issue 26 point 5) in every
Python env, against a real server: ``check_env``, the spaces and ``safe_accels``, step costs
that add up to the episode cost, no collision with the shield on, bad actions refused without a
change, and the discrete variant left as it was."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from pettingzoo.test import parallel_api_test

from junction_gym import JunctionEnv, JunctionError, JunctionVectorEnv, Server, safety
from junction_gym.parallel import JunctionParallelEnv

ID = "junction/TJunctionLeft-v0"
GRID = tuple(1.5 * k / 15 for k in range(1, 16))
TERMS = ("collision", "near_miss", "intervention")
BAD = [float("nan"), float("inf"), -float("inf"), 1.5, -1.01]


@pytest.fixture
def env(server: Server) -> Iterator[JunctionEnv]:
    e = JunctionEnv(server=server, action_space="continuous", density=0.2)
    yield e
    e.close()


def test_check_env_passes_for_the_continuous_env(server: Server) -> None:
    env = gym.make(ID, server=server, action_space="continuous")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=True)
        assert [str(w.message) for w in caught] == []
    finally:
        env.close()


def test_spaces_and_the_verdict_on_the_grid(env: JunctionEnv) -> None:
    spec = env.junction_spec
    assert (spec.action, spec.max_accel, spec.obs_len) == ("continuous", 1.5, 175)
    assert np.allclose(spec.safe_accels, GRID)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.shape == (175,)
    obs, info = env.reset(seed=3)
    assert np.array_equal(info["safe_accels"], obs[160:175])
    assert info["safe_accels"].any(), "the trial starts when some grid acceleration is safe"
    # Ask for the fastest safe grid acceleration: it is carried out.
    k = int(np.flatnonzero(info["safe_accels"])[-1])
    obs, _, terminated, _, info = env.step(np.array([(k + 1) / 15], dtype=np.float32))
    assert not info["replaced"] and info["action"] == pytest.approx((k + 1) / 15)
    assert terminated, "a go is fast-forwarded to its outcome"
    assert info["episode_metrics"]["outcome"] == "success"
    assert not info["safe_accels"].any(), "nothing is shown once the agent has gone"


def test_costs_add_up_and_the_shield_keeps_every_trial_safe(env: JunctionEnv) -> None:
    rng = np.random.default_rng(4)
    env.action_space.seed(4)
    trials, interventions = 0, 0.0
    env.reset(seed=10)
    total = dict.fromkeys(("cost", *(f"cost_{t}" for t in TERMS)), 0.0)
    while trials < 60:
        action = env.action_space.sample() if rng.random() < 0.5 else np.zeros(1, np.float32)
        _, _, terminated, truncated, info = env.step(action)
        for key in total:
            total[key] += info[key]
        if info["replaced"]:
            assert info["action"] == 0.0 and info["cost_intervention"] == 1.0
        if terminated or truncated:
            m = info["episode_metrics"]
            assert m["outcome"] != "collision"
            for key, value in total.items():
                assert value == pytest.approx(m[key]), key
            interventions += m["cost_intervention"]
            trials += 1
            total = dict.fromkeys(total, 0.0)
            env.reset()
    assert interventions > 0, "random requests are often unsafe and replaced"


def test_bad_continuous_actions_are_refused_and_change_nothing(server: Server) -> None:
    a = JunctionEnv(server=server, action_space="continuous", overrides={"env.fast_forward": False})
    b = JunctionEnv(server=server, action_space="continuous", overrides={"env.fast_forward": False})
    try:
        a.reset(seed=8)
        b.reset(seed=8)
        for bad in BAD:
            with pytest.raises(JunctionError) as err:
                a.step(np.array([bad], dtype=np.float32))
            assert err.value.code == "bad_action" and "action" in err.value.message
        with pytest.raises(ValueError, match="one float"):
            a.step(np.zeros(2, dtype=np.float32))
        for x in [0.0, -0.5, 1.0, 0.0]:
            oa, ra, _, _, ia = a.step(np.array([x], dtype=np.float32))
            ob, rb, _, _, ib = b.step(np.array([x], dtype=np.float32))
            assert np.array_equal(oa, ob) and ra == rb and ia["cost"] == ib["cost"]
    finally:
        a.close()
        b.close()


def test_action_space_argument_is_checked(server: Server) -> None:
    with pytest.raises(ValueError, match="action_space"):
        JunctionEnv(server=server, action_space="gaussian")
    with pytest.raises(ValueError, match="disagree"):
        JunctionEnv(server=server, action_space="continuous", overrides={"env.action": "discrete"})
    # The discrete variant is the default and unchanged.
    d = JunctionEnv(server=server)
    try:
        assert (d.junction_spec.action, d.junction_spec.obs_len) == ("discrete", 160)
        assert d.action_space == gym.spaces.Discrete(4)
        _, info = d.reset(seed=1)
        assert "safe_accels" not in info
    finally:
        d.close()


@pytest.mark.parametrize(
    "mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP], ids=lambda m: m.value
)
def test_vector_env(server: Server, mode: AutoresetMode) -> None:
    n = 4
    envs = JunctionVectorEnv(
        n, server=server, action_space="continuous", autoreset_mode=mode, density=0.2
    )
    try:
        assert envs.single_action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        obs, info = envs.reset(seed=20)
        assert info["safe_accels"].shape == (n, 15)
        assert np.array_equal(info["safe_accels"], obs[:, 160:175])
        envs.action_space.seed(2)
        running = np.zeros(n)
        finished = 0
        while finished < 40:
            obs, _, terminated, _, info = envs.step(envs.action_space.sample())
            assert np.array_equal(info["safe_accels"], obs[:, 160:175])
            stepped = info.get("_cost", np.zeros(n, dtype=bool))
            running += np.where(stepped, info.get("cost", 0.0), 0.0)
            for i in np.flatnonzero(terminated):
                where = info["final_info"] if mode == AutoresetMode.SAME_STEP else info
                if mode == AutoresetMode.SAME_STEP:
                    running[i] += where["cost"][i]
                m = where["episode_metrics"]
                assert m["outcome"][i] != "collision"
                assert running[i] == pytest.approx(m["cost"][i])
                running[i] = 0.0
                finished += 1
        # Bad actions: refused, nothing moves.
        with pytest.raises(JunctionError) as err:
            envs.step(np.full((n, 1), np.nan, dtype=np.float32))
        assert err.value.code == "bad_action"
    finally:
        envs.close()


def test_vector_env_over_two_servers_checks_actions_as_one(server: Server) -> None:
    envs = JunctionVectorEnv(4, endpoints=[server, server], action_space="continuous")
    try:
        envs.reset(seed=1)
        with pytest.raises(JunctionError) as err:
            envs.step(np.array([[0.0], [0.0], [2.0], [0.0]], dtype=np.float32))
        assert err.value.code == "bad_action" and "env 2 agent 0" in err.value.message
        envs.step(np.zeros((4, 1), dtype=np.float32))
    finally:
        envs.close()


def test_pettingzoo_env(server: Server) -> None:
    env = JunctionParallelEnv(server=server, action_space="continuous")
    try:
        parallel_api_test(env, num_cycles=200)
        assert env.action_space("stem") == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        obs, _ = env.reset(seed=5)
        rng = np.random.default_rng(0)
        sums: dict[str, float] = {a: 0.0 for a in env.possible_agents}
        while env.agents:
            actions = {a: rng.uniform(-1, 1, size=1).astype(np.float32) for a in env.agents}
            obs, _, terms, truncs, infos = env.step(actions)
            for a, info in infos.items():
                sums[a] += info["cost"]
                assert info["safe_accels"].shape == (15,)
                assert np.array_equal(info["safe_accels"], obs[a]["observation"][160:175])
                if terms[a] or truncs[a]:
                    assert sums[a] == pytest.approx(info["episode_metrics"]["cost"])
                    assert info["episode_metrics"]["outcome"] != "collision"
    finally:
        env.close()


def test_safety_gymnasium_six_tuple_envs(server: Server) -> None:
    env = safety.make(ID, server=server, action_space="continuous")
    try:
        env.reset(seed=2)
        for _ in range(50):
            _, _, cost, terminated, truncated, info = env.step(env.action_space.sample())
            assert info["cost_sum"] == cost and "safe_accels" in info
            if terminated or truncated:
                env.reset()
    finally:
        env.close()
    vec: Any = safety.make_vec(ID, 3, endpoint=server.endpoint, action_space="continuous")
    try:
        vec.reset(seed=2)
        for _ in range(20):
            _, _, cost, _, _, info = vec.step(vec.action_space.sample())
            assert cost.shape == (3,) and info["safe_accels"].shape == (3, 15)
    finally:
        vec.close()
