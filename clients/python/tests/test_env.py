"""JunctionEnv (gymnasium.Env) and its registration, against a real server."""

from __future__ import annotations

import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import junction_gym
from junction_gym import JunctionEnv, JunctionError, Server


@pytest.fixture
def env(server: Server) -> Iterator[JunctionEnv]:
    e = JunctionEnv(server=server)
    yield e
    e.close()


def _go_when_offered(mask: np.ndarray) -> int:
    """The first go profile the shield offers, else wait."""
    offered = np.flatnonzero(mask[1:])
    return int(offered[0]) + 1 if offered.size else 0


def test_check_env_passes_without_warnings(server: Server) -> None:
    env = gym.make("junction/TJunctionLeft-v0", server=server)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=False)
        assert [str(w.message) for w in caught] == []
    finally:
        env.close()


def test_registered_ids() -> None:
    from gymnasium.envs.registration import load_env_creator

    from junction_gym.registration import NamedEntryPoint, PettingZooOnly

    generic = gym.spec("junction/Junction-v0")
    assert generic.entry_point == "junction_gym.env:JunctionEnv"
    assert generic.vector_entry_point == "junction_gym.vector:JunctionVectorEnv"
    for env_id, scenario in junction_gym.GYMNASIUM_IDS.items():
        spec = gym.spec(env_id)
        # A named id's entry points fix its scenario (test_new_user.py: scenario= is refused).
        # Strings ("module:attribute", so the spec survives to_json), naming NamedEntryPoints.
        assert isinstance(spec.entry_point, str) and isinstance(spec.vector_entry_point, str)
        assert load_env_creator(spec.entry_point) == NamedEntryPoint(env_id, scenario, False)
        assert load_env_creator(spec.vector_entry_point) == NamedEntryPoint(
            env_id, scenario, vector=True
        )
        assert spec.kwargs == {"scenario": scenario}
    # The multi-ego scenarios are PettingZoo's only: registered to say so when made.
    for env_id in ("junction/TJunctionTwoEgos-v0", "junction/FourWayTwoEgos-v0"):
        entry = gym.spec(env_id).entry_point
        assert isinstance(entry, str) and isinstance(load_env_creator(entry), PettingZooOnly)


def test_make_with_short_overrides(server: Server) -> None:
    env = gym.make(
        "junction/TJunctionLeft-v0",
        density=0.3,
        reward="margin",
        z=-5,
        margin=0.5,
        server=server,
    )
    try:
        assert isinstance(env.unwrapped, JunctionEnv)
        assert env.unwrapped.junction_spec.scenario == "t-junction-left"
        obs, info = env.reset(seed=3)
        assert obs in env.observation_space
    finally:
        env.close()
    with pytest.raises(JunctionError) as err:
        gym.make("junction/TJunctionLeft-v0", reward="no-such-reward", server=server)
    assert err.value.code == "bad_override"
    with pytest.raises(ValueError, match="both set traffic.density"):
        JunctionEnv(density=0.1, overrides={"traffic.density": 0.2}, server=server)


def test_spaces_follow_the_servers_spec(env: JunctionEnv) -> None:
    spec = env.junction_spec
    assert env.observation_space.shape == (spec.obs_len,)
    assert env.observation_space.dtype == np.float32
    grid, ego = spec.field("grid"), spec.field("ego")
    assert np.all(env.observation_space.low[grid.slice()] == grid.low)
    assert np.all(env.observation_space.high[ego.slice()] == ego.high)
    assert env.action_space == gym.spaces.Discrete(spec.n_actions)


def test_an_episode(env: JunctionEnv) -> None:
    obs, info = env.reset(seed=11)
    assert obs.dtype == np.float32 and obs.flags.writeable
    assert info["action_mask"].dtype == np.int8 and info["seed"] == 11
    assert np.array_equal(env.action_masks(), info["action_mask"].astype(bool))
    total = 0.0
    for _ in range(env.junction_spec.decision_steps + 1):
        obs, reward, terminated, truncated, info = env.step(_go_when_offered(info["action_mask"]))
        total += reward
        assert truncated is False and isinstance(reward, float)
        assert info["action_mask"].dtype == np.int8 and "replaced" in info
        if terminated:
            break
    assert terminated
    metrics = info["episode_metrics"]
    assert metrics["outcome"] in {"success", "collision", "timeout"}
    assert info["is_success"] == (metrics["outcome"] == "success")
    assert metrics["episode_return"] == pytest.approx(total, abs=1e-5)
    assert set(metrics) == {
        "outcome",
        "min_distance",
        "braking_steps",
        "ego_braking_steps",
        "decision_steps",
        "time_to_go",
        "delta_at_go",
        "episode_return",
        "env_steps",
        "cost",
        "cost_collision",
        "cost_near_miss",
        "cost_intervention",
    }
    assert env.action_masks().tolist() == [True] + [False] * (env.action_space.n - 1), (
        "once the trial is over only wait is offered (and ignored)"
    )
    assert info["action_mask"].tolist() == [1] + [0] * (env.action_space.n - 1)
    if metrics["time_to_go"] == -1:
        assert np.isnan(metrics["delta_at_go"]), "never went: -1 and NaN"
    else:
        assert metrics["time_to_go"] >= 0 and np.isfinite(metrics["delta_at_go"])
    with pytest.raises(JunctionError) as err:
        env.step(0)
    assert err.value.code == "episode_over"
    env.reset()  # and the env goes on


def test_a_go_that_is_not_offered_is_replaced(env: JunctionEnv) -> None:
    for seed in range(20):
        _, info = env.reset(seed=seed)
        refused = np.flatnonzero(info["action_mask"] == 0)
        if refused.size:
            _, _, _, _, info = env.step(int(refused[0]))
            assert info["replaced"] is True
            return
    pytest.skip("the shield offered every action in 20 episodes")


def test_bad_actions_raise(env: JunctionEnv) -> None:
    env.reset(seed=0)
    with pytest.raises(JunctionError) as err:
        env.step(env.junction_spec.n_actions)
    assert err.value.code == "bad_action"


def test_seeding(env: JunctionEnv, server: Server) -> None:
    a, _ = env.reset(seed=5)
    a_next, _ = env.reset()
    b, _ = env.reset(seed=5)
    b_next, _ = env.reset()
    assert np.array_equal(a, b) and np.array_equal(a_next, b_next)
    other = JunctionEnv(server=server)
    try:
        c, _ = other.reset(seed=5)
        assert np.array_equal(a, c)
        # An unseeded first reset is random, as in Gymnasium.
        firsts = set()
        for _ in range(3):
            fresh = JunctionEnv(server=server)
            _, info = fresh.reset()
            firsts.add(int(info["seed"]))
            fresh.close()
        assert len(firsts) == 3
    finally:
        other.close()


def test_reset_options_override_the_coming_episodes(env: JunctionEnv) -> None:
    empty, _ = env.reset(seed=2, options={"overrides": {"density": 0.0}})
    grid = env.junction_spec.field("grid")
    occupied = empty[grid.slice()].reshape(grid.shape)[..., 2]
    assert not occupied.any(), "no traffic at density 0"
    busy, _ = env.reset(seed=2, options={"overrides": {"density": 0.5}})
    assert busy[grid.slice()].reshape(grid.shape)[..., 2].any()
    # Other option keys are left alone (they may be a wrapper's).
    env.reset(seed=2, options={"something": "else"})
    with pytest.raises(JunctionError) as err:
        env.reset(options={"overrides": {"traffic.no_such_key": 1}})
    assert err.value.code == "bad_override"


def test_unknown_render_modes_are_refused(server: Server) -> None:
    with pytest.raises(ValueError, match="rgb_array"):
        JunctionEnv(render_mode="human", server=server)
    env = JunctionEnv(server=server)
    try:
        assert env.render() is None, "no render_mode: nothing to render"
    finally:
        env.close()


def test_multi_agent_scenarios_point_to_pettingzoo(server: Server) -> None:
    with pytest.raises(ValueError, match="JunctionParallelEnv"):
        JunctionEnv("t-junction-two-egos", server=server)


def test_inline_toml_scenario(server: Server) -> None:
    toml = 'extends = "t-junction-left"\nname = "quiet"\n[traffic]\ndensity = 0.0\n'
    env = gym.make("junction/Junction-v0", toml=toml, server=server)
    try:
        assert isinstance(env.unwrapped, JunctionEnv)
        assert env.unwrapped.junction_spec.scenario == "quiet"
        env.reset(seed=0)
    finally:
        env.close()


def test_close_is_idempotent_and_frees_the_handle(server: Server) -> None:
    env = JunctionEnv(server=server)
    handle, client = env.handle, env.client
    env.close()
    env.close()
    assert client.closed
    with server.client() as other, pytest.raises(JunctionError) as err:
        other.reset(handle)
    assert err.value.code == "unknown_handle"


def test_module_prefix_makes_without_an_import(junction_bin: Path) -> None:
    """`gymnasium.make("junction_gym:junction/...")` needs no `import junction_gym`."""
    code = (
        "import gymnasium, sys\n"
        "env = gymnasium.make('junction_gym:junction/TJunctionLeft-v0', density=0.2)\n"
        "obs, info = env.reset(seed=1)\n"
        "env.close()\n"
        "print(obs.shape[0], 'junction_gym' in sys.modules)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env={"JUNCTION_BIN": str(junction_bin), "PATH": "/usr/bin:/bin"},
    )
    assert done.returncode == 0, done.stderr
    length, imported = done.stdout.split()
    assert int(length) > 0 and imported == "True"


def test_package_exports() -> None:
    assert junction_gym.JunctionEnv is JunctionEnv
    from junction_gym.parallel import JunctionParallelEnv

    assert junction_gym.JunctionParallelEnv is JunctionParallelEnv
    with pytest.raises(AttributeError):
        _ = junction_gym.NoSuchThing  # type: ignore[attr-defined]
