"""JunctionParallelEnv (PettingZoo ParallelEnv) for the multi-ego scenarios."""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import junction_gym
from junction_gym import JunctionError, Server
from junction_gym.parallel import PARALLEL_IDS, JunctionParallelEnv, parallel_env

SCENARIOS = ["t-junction-two-egos", "four-way-two-egos"]


@pytest.fixture(params=SCENARIOS)
def penv(request: pytest.FixtureRequest, server: Server) -> Iterator[JunctionParallelEnv]:
    env = JunctionParallelEnv(request.param, server=server)
    yield env
    env.close()


def test_parallel_api_test(penv: JunctionParallelEnv) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(penv, num_cycles=200)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_parallel_seed_test(scenario: str, server: Server) -> None:
    parallel_seed_test(lambda: JunctionParallelEnv(scenario, server=server), num_cycles=50)


def test_observations_and_spaces(penv: JunctionParallelEnv) -> None:
    assert len(penv.possible_agents) == 2
    obs, infos = penv.reset(seed=4)
    assert penv.agents == penv.possible_agents
    spec = penv.junction_spec
    for agent in penv.agents:
        o = obs[agent]
        assert set(o) == {"observation", "action_mask"}
        assert o["observation"].dtype == np.float32 and o["observation"].shape == (spec.obs_len,)
        assert o["action_mask"].dtype == np.int8 and o["action_mask"].shape == (spec.n_actions,)
        assert o in penv.observation_space(agent)
        assert penv.action_space(agent) == gym.spaces.Discrete(spec.n_actions)
        assert infos[agent] == {}


def test_finished_agents_are_removed(penv: JunctionParallelEnv) -> None:
    obs, _ = penv.reset(seed=9)
    rng = np.random.default_rng(0)
    finished: dict[str, dict[str, object]] = {}
    for _ in range(500):
        if not penv.agents:
            break
        live = list(penv.agents)
        actions = {
            a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"])))
            if obs[a]["action_mask"].any()
            else 0
            for a in live
        }
        obs, rewards, terminations, truncations, infos = penv.step(actions)
        assert set(obs) == set(rewards) == set(terminations) == set(infos) == set(live)
        for agent in live:
            assert truncations[agent] is False
            if terminations[agent]:
                assert agent not in penv.agents
                metrics = infos[agent]["episode_metrics"]
                assert metrics["outcome"] in {"success", "collision", "timeout"}
                finished[agent] = metrics
            else:
                assert agent in penv.agents
    assert not penv.agents and set(finished) == set(penv.possible_agents)
    with pytest.raises(JunctionError) as err:
        penv.step({})
    assert err.value.code == "episode_over"


def test_a_missing_action_is_wait_and_unknown_agents_are_refused(
    penv: JunctionParallelEnv,
) -> None:
    penv.reset(seed=1)
    _, _, terminations, _, infos = penv.step({})
    assert set(infos) == set(penv.possible_agents)
    with pytest.raises(KeyError, match="unknown agent"):
        penv.step({"nobody": 0})


def test_parallel_env_factory(server: Server) -> None:
    assert set(PARALLEL_IDS.values()) == set(SCENARIOS)
    env = parallel_env("junction/FourWayTwoEgos-v0", server=server)
    try:
        assert env.junction_spec.scenario == "four-way-two-egos"
    finally:
        env.close()
    with pytest.raises(ValueError, match="unknown PettingZoo id"):
        parallel_env("junction/NoSuch-v0", server=server)
    assert junction_gym.parallel_env is parallel_env
