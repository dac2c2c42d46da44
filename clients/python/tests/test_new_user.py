"""What a new user trips over (issue 31), against a real server: a named id never runs another
scenario, a scenario file can be given by path, and the errors of a first afternoon say what to
do (two-ego ids, stepping a finished single env, the optional extras)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import SyncVectorEnv

import junction_gym
from junction_gym import GENERIC_ID, JunctionEnv, JunctionError, JunctionVectorEnv, Server

TOML = 'extends = "t-junction-left"\nname = "mine"\n[traffic]\ndensity = 0.25\n'


@pytest.mark.parametrize("env_id", list(junction_gym.GYMNASIUM_IDS))
def test_a_named_id_refuses_another_scenario(env_id: str, server: Server) -> None:
    own = junction_gym.GYMNASIUM_IDS[env_id]
    other = next(s for s in junction_gym.GYMNASIUM_IDS.values() if s != own)
    for given in ({"scenario": other}, {"toml": TOML}):
        with pytest.raises(ValueError, match=GENERIC_ID):
            gym.make(env_id, server=server, **given)
        for mode in ("vector_entry_point", "sync"):
            with pytest.raises(ValueError, match=GENERIC_ID):
                gym.make_vec(env_id, num_envs=2, vectorization_mode=mode, server=server, **given)
    # Its own scenario, named or not, is what every way of making it runs.
    for made in (
        gym.make(env_id, server=server),
        gym.make(env_id, server=server, scenario=own),
        gym.make_vec(env_id, num_envs=2, server=server),
        gym.make_vec(env_id, num_envs=2, vectorization_mode="sync", server=server),
    ):
        try:
            base = made.unwrapped
            inner = base.envs[0].unwrapped if isinstance(base, SyncVectorEnv) else base
            assert inner.junction_spec.scenario == own
        finally:
            made.close()
    env = gym.make(GENERIC_ID, scenario=other, server=server)
    try:
        assert env.unwrapped.junction_spec.scenario == other
    finally:
        env.close()


def test_a_scenario_file_by_path(server: Server, tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(TOML, encoding="utf-8")
    inline = JunctionEnv(toml=TOML, server=server)
    try:
        expected = inline.reset(seed=5)[0]
        for given in (str(path), path):
            env = JunctionEnv(scenario=given, server=server)
            try:
                assert env.junction_spec == inline.junction_spec
                assert env.junction_spec.scenario == "mine"
                # A recording stores the file's text, so it replays without the file.
                assert env.junction_source.toml == TOML and env.junction_source.scenario is None
                assert np.array_equal(env.reset(seed=5)[0], expected)
            finally:
                env.close()
    finally:
        inline.close()
    made = gym.make(GENERIC_ID, scenario=str(path), server=server)
    venv = JunctionVectorEnv(2, path, server=server)
    try:
        assert made.unwrapped.junction_spec.scenario == "mine"
        assert venv.junction_spec.scenario == "mine"
    finally:
        made.close()
        venv.close()
    with pytest.raises(FileNotFoundError, match=r"missing\.toml"):
        JunctionEnv(scenario=str(tmp_path / "missing.toml"), server=server)
    with pytest.raises(ValueError, match="not both"):
        JunctionEnv(scenario=path, toml=TOML, server=server)


def test_an_unknown_scenario_name_says_how_to_give_a_file(server: Server) -> None:
    with pytest.raises(JunctionError) as err:
        JunctionEnv(scenario="mine", server=server)
    assert err.value.code == "unknown_scenario"
    assert "t-junction-left" in err.value.message, "the built-ins are still listed"
    assert ".toml" in err.value.message and "toml=" in err.value.message


@pytest.mark.parametrize("env_id", ["junction/TJunctionTwoEgos-v0", "junction/FourWayTwoEgos-v0"])
def test_a_two_ego_id_names_the_pettingzoo_env(env_id: str, server: Server) -> None:
    for make in (
        lambda: gym.make(env_id, server=server),
        lambda: gym.make_vec(env_id, num_envs=2, server=server),
    ):
        with pytest.raises(ValueError) as err:
            make()
        text = str(err.value)
        assert "PettingZoo" in text and "JunctionParallelEnv" in text
        assert f"parallel_env({env_id!r})" in text
    assert "Did you mean" not in text


def test_stepping_a_finished_single_env_speaks_of_reset_not_autoreset(server: Server) -> None:
    env = JunctionEnv(server=server, density=0.2)
    try:
        with pytest.raises(JunctionError) as before:
            env.step(0)
        assert before.value.code == "episode_over"
        assert "env.reset()" in before.value.message and "envs=" not in before.value.message
        env.reset(seed=2)
        terminated = False
        while not terminated:
            _, _, terminated, _, _ = env.step(0)
        with pytest.raises(JunctionError) as after:
            env.step(0)
        message = after.value.message
        assert after.value.code == "episode_over"
        assert "env.reset()" in message
        assert "autoreset is disabled" not in message and "envs=[0]" not in message
        env.reset(seed=3)
        env.step(0)  # and a reset is all it takes
    finally:
        env.close()


@pytest.mark.parametrize(
    ("module", "blocked", "needs"),
    [
        ("junction_gym.sb3", "stable_baselines3", ["junction-gym[sb3]", "whl/cpu"]),
        ("junction_gym.parallel", "pettingzoo", ["junction-gym[pettingzoo]"]),
    ],
)
def test_a_missing_extra_is_named(module: str, blocked: str, needs: list[str]) -> None:
    """Importing an optional part without its extra names the extra (a module set to None in
    sys.modules is what Python reports as not installed)."""
    code = (
        f"import sys\nsys.modules[{blocked!r}] = None\n"
        f"try:\n    import {module}\n"
        "except ModuleNotFoundError as err:\n    print(type(err).__name__, err.name, '|', err)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    out = done.stdout
    assert out.startswith(f"ModuleNotFoundError {blocked} |"), out + done.stderr
    for text in needs:
        assert text in out, out


@pytest.mark.parametrize("env_id", [*junction_gym.GYMNASIUM_IDS, GENERIC_ID])
def test_an_id_spec_survives_its_json(env_id: str, server: Server) -> None:
    # Gymnasium's EnvSpec.to_json/from_json (what Minari stores with a dataset, to recover the
    # env) keeps a string entry point only: the spec read back makes the same env, and a named
    # id still refuses another scenario.
    spec = gym.envs.registration.EnvSpec.from_json(gym.spec(env_id).to_json())
    assert isinstance(spec.entry_point, str) and isinstance(spec.vector_entry_point, str)
    kwargs = {} if env_id != GENERIC_ID else {"scenario": "t-junction-right"}
    env = gym.make(spec, server=server, **kwargs)
    try:
        assert env.unwrapped.junction_spec.scenario == spec.kwargs.get(
            "scenario", "t-junction-right"
        )
    finally:
        env.close()
    if env_id != GENERIC_ID:
        with pytest.raises(ValueError, match=GENERIC_ID):
            gym.make(spec, server=server, toml=TOML)


def test_the_refusal_names_the_call_and_none_is_the_ids_own(server: Server) -> None:
    # The message shows the call that runs the other scenario, as it would be typed.
    call = f"gymnasium.make({GENERIC_ID!r}, scenario='t-junction-right')"
    with pytest.raises(ValueError, match=re.escape(call)):
        gym.make("junction/TJunctionLeft-v0", scenario="t-junction-right", server=server)
    with pytest.raises(ValueError, match=re.escape(f"gymnasium.make({GENERIC_ID!r}, toml=...)")):
        gym.make("junction/TJunctionLeft-v0", toml=TOML, server=server)
    # scenario=None (a config's default, forwarded) means the id's own, as toml=None does.
    env = gym.make("junction/TJunctionRight-v0", scenario=None, toml=None, server=server)
    try:
        assert env.unwrapped.junction_spec.scenario == "t-junction-right"
    finally:
        env.close()
