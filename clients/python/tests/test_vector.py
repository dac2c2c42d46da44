"""JunctionVectorEnv (gymnasium.vector.VectorEnv): autoreset semantics step by step in each mode,
agreement with Gymnasium's own SyncVectorEnv of JunctionEnv, views, and make_vec."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from junction_gym import JunctionEnv, JunctionError, JunctionVectorEnv, Server

N = 3
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]


def _policy(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random offered action per env (ends episodes quickly: a go is fast-forwarded)."""
    return np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in mask])


@pytest.fixture(params=MODES, ids=lambda m: m.value)
def mode(request: pytest.FixtureRequest) -> AutoresetMode:
    return request.param


@pytest.fixture
def venv(server: Server, mode: AutoresetMode) -> Iterator[JunctionVectorEnv]:
    env = JunctionVectorEnv(N, server=server, autoreset_mode=mode)
    yield env
    env.close()


def test_spaces_and_metadata(venv: JunctionVectorEnv, mode: AutoresetMode) -> None:
    assert venv.metadata["autoreset_mode"] is mode
    assert venv.num_envs == N
    spec = venv.junction_spec
    assert venv.single_observation_space.shape == (spec.obs_len,)
    assert venv.observation_space.shape == (N, spec.obs_len)
    assert venv.single_action_space == gym.spaces.Discrete(spec.n_actions)
    assert venv.action_space == gym.spaces.MultiDiscrete([spec.n_actions] * N)


def test_observations_are_views_on_the_reply(venv: JunctionVectorEnv) -> None:
    obs, info = venv.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (N, venv.junction_spec.obs_len)
    assert not obs.flags.writeable and not obs.flags.owndata, "a view, not a copy"
    assert obs.base is not None
    assert info["action_mask"].dtype == np.int8 and info["action_mask"].shape == (N, 4)
    assert obs in venv.observation_space
    copying = JunctionVectorEnv(2, server=venv._transport.conn.server, copy=True)
    try:
        obs, _ = copying.reset(seed=0)
        assert obs.flags.writeable and obs.flags.owndata
    finally:
        copying.close()


def _run_to_first_finish(
    venv: JunctionVectorEnv, rng: np.random.Generator
) -> tuple[np.ndarray, tuple[Any, ...]]:
    obs, info = venv.reset(seed=21)
    for _ in range(venv.junction_spec.decision_steps + 1):
        prev = obs.copy()
        result = venv.step(_policy(info["action_mask"], rng))
        obs, _, terminated, truncated, info = result
        if (terminated | truncated).any():
            return prev, result
    raise AssertionError("no episode ended within the decision-step cap")


def test_next_step_autoreset(server: Server) -> None:
    venv = JunctionVectorEnv(N, server=server, autoreset_mode="next-step")
    rng = np.random.default_rng(1)
    try:
        _, (obs, reward, terminated, truncated, info) = _run_to_first_finish(venv, rng)
        done = terminated | truncated
        assert not truncated.any(), "truncated is for external limits only"
        assert info["_episode_metrics"].tolist() == done.tolist()
        assert set(info["episode_metrics"]["outcome"][done]) <= {"success", "collision", "timeout"}
        assert info["is_success"][done].tolist() == [
            o == "success" for o in info["episode_metrics"]["outcome"][done]
        ]
        assert (info["action_mask"][done] == [1, 0, 0, 0]).all(), "a finished env offers wait"
        final = obs.copy()
        # The next step resets the finished envs: their action is ignored, reward 0, not done.
        actions = _policy(info["action_mask"], rng)
        actions[done] = venv.junction_spec.n_actions - 1  # ignored
        obs, reward, terminated, truncated, info = venv.step(actions)
        assert (reward[done] == 0).all()
        assert not terminated[done].any() and not truncated[done].any()
        assert info["_seed"].tolist() == done.tolist(), "the reset envs report their seed"
        assert not info["_replaced"][done].any(), "a reset env did not step"
        assert "episode_metrics" not in info or not info["_episode_metrics"][done].any()
        assert not np.array_equal(obs[done], final[done])
        assert info["action_mask"][done].any(axis=1).all(), "a fresh episode offers actions"
    finally:
        venv.close()


def test_same_step_autoreset(server: Server) -> None:
    venv = JunctionVectorEnv(N, server=server, autoreset_mode="same-step")
    rng = np.random.default_rng(2)
    try:
        _, (obs, reward, terminated, truncated, info) = _run_to_first_finish(venv, rng)
        done = terminated | truncated
        # The finishing step already holds the new episode's observation and mask ...
        assert info["_seed"].tolist() == done.tolist()
        assert info["action_mask"][done].any(axis=1).all()
        # ... and the finished one's beside it.
        assert info["_final_obs"].tolist() == done.tolist()
        assert info["_final_info"].tolist() == done.tolist()
        final_info = info["final_info"]
        assert final_info["_episode_metrics"].tolist() == done.tolist()
        assert "episode_metrics" not in info
        for i in np.flatnonzero(done):
            final_obs = info["final_obs"][i]
            assert final_obs.shape == (venv.junction_spec.obs_len,)
            assert not np.array_equal(final_obs, obs[i])
            assert final_info["action_mask"][i].tolist() == [1, 0, 0, 0], "only wait"
        for i in np.flatnonzero(~done):
            assert info["final_obs"][i] is None
        # The next step is an ordinary step for every env.
        _, _, terminated, truncated, info = venv.step(_policy(info["action_mask"], rng))
        going = ~(terminated | truncated)
        if going.any():
            assert info["_replaced"].tolist() == going.tolist()
        assert "_seed" not in info or info["_seed"].tolist() == (~going).tolist()
    finally:
        venv.close()


def test_disabled_autoreset(server: Server) -> None:
    venv = JunctionVectorEnv(N, server=server, autoreset_mode=AutoresetMode.DISABLED)
    rng = np.random.default_rng(3)
    try:
        _, (obs, _, terminated, truncated, info) = _run_to_first_finish(venv, rng)
        done = terminated | truncated
        assert info["_episode_metrics"].tolist() == done.tolist()
        with pytest.raises(JunctionError) as err:
            venv.step(_policy(info["action_mask"], rng))
        assert err.value.code == "episode_over"
        before = obs.copy()
        obs, info = venv.reset(options={"reset_mask": done.copy()})
        assert info["_seed"].tolist() == done.tolist()
        assert np.array_equal(obs[~done], before[~done]), "envs outside the mask are untouched"
        assert not np.array_equal(obs[done], before[done])
        venv.step(_policy(info["action_mask"], rng))
        with pytest.raises(ValueError, match="reset_mask"):
            venv.reset(options={"reset_mask": np.zeros(N, dtype=bool)})
    finally:
        venv.close()


def _comparable(info: dict[str, Any]) -> dict[str, Any]:
    """An info dict with NaN (a trial that never went has no delta_at_go) made comparable."""
    out = {}
    for key, value in info.items():
        if key == "episode_metrics":
            value = {
                k: np.nan_to_num(v, nan=-1.0) if k == "delta_at_go" else v for k, v in value.items()
            }
        elif key == "final_info":
            value = _comparable(value)
        out[key] = value
    return out


def test_matches_gymnasiums_sync_vector_env(server: Server, mode: AutoresetMode) -> None:
    """Step for step, the same as a SyncVectorEnv of JunctionEnv (Gymnasium's reference
    implementation of the autoreset modes): observations, rewards, flags and infos."""
    ours = JunctionVectorEnv(N, server=server, autoreset_mode=mode)
    reference = SyncVectorEnv(
        [lambda: JunctionEnv(server=server) for _ in range(N)], autoreset_mode=mode
    )
    rng = np.random.default_rng(4)
    try:
        obs_a, info_a = ours.reset(seed=100)
        obs_b, info_b = reference.reset(seed=100)
        assert np.array_equal(obs_a, obs_b)
        assert np.array_equal(info_a["action_mask"], info_b["action_mask"])
        episodes = 0
        for _ in range(40):
            actions = _policy(info_a["action_mask"], rng)
            a = ours.step(actions)
            b = reference.step(actions)
            names = ("obs", "reward", "terminated", "truncated")
            for name, x, y in zip(names, a[:4], b[:4], strict=True):
                assert np.array_equal(x, y), name
            info_a, info_b = a[4], b[4]
            assert sorted(info_a) == sorted(info_b)
            assert data_equivalence(_comparable(info_a), _comparable(info_b)), (info_a, info_b)
            done = a[2] | a[3]
            episodes += int(done.sum())
            if mode == AutoresetMode.DISABLED and done.any():
                obs_a, info_a = ours.reset(options={"reset_mask": done.copy()})
                obs_b, info_b = reference.reset(options={"reset_mask": done.copy()})
                assert np.array_equal(obs_a, obs_b)
        assert episodes >= 3, "the comparison should cover some autoresets"
    finally:
        ours.close()
        reference.close()


def test_same_seed_same_observations_single_and_vector(server: Server) -> None:
    """Env i of a vector env reset with seed s sees what a single env reset with s + i sees."""
    venv = JunctionVectorEnv(N, server=server)
    singles = [JunctionEnv(server=server) for _ in range(N)]
    try:
        obs_v, _ = venv.reset(seed=40)
        for i, env in enumerate(singles):
            obs_s, _ = env.reset(seed=40 + i)
            assert np.array_equal(obs_v[i], obs_s)
        obs_v, _ = venv.reset(seed=[7, 8, 9])
        first, _ = singles[0].reset(seed=7)
        assert np.array_equal(obs_v[0], first)
        step_v = venv.step(np.zeros(N, dtype=np.int64))
        step_s = singles[0].step(0)
        assert np.array_equal(step_v[0][0], step_s[0])
        assert step_v[1][0] == pytest.approx(step_s[1])
    finally:
        venv.close()
        for env in singles:
            env.close()


def test_two_vector_envs_in_flight_step_as_one_at_a_time(server: Server) -> None:
    """Double buffering: each of two vector envs has its step in flight while the other's
    results are used; both see exactly what the same env stepped synchronously sees."""
    pipelined = [JunctionVectorEnv(N, server=server) for _ in range(2)]
    plain = JunctionVectorEnv(N, server=server)
    seeds, steps = (11, 12), 60
    try:
        rngs = [np.random.default_rng(s) for s in seeds]
        firsts = [env.reset(seed=s) for env, s in zip(pipelined, seeds, strict=True)]
        for env, (_, info), rng in zip(pipelined, firsts, rngs, strict=True):
            env.step_async(_policy(info["action_mask"], rng))
        got: list[list[tuple[np.ndarray, ...]]] = [[], []]
        for k in range(steps):
            i = k % 2  # env i's results are used while env 1 - i's step is in flight
            o, r, term, trunc, info = pipelined[i].step_wait()
            got[i].append((o.copy(), r, term, trunc))
            if k < steps - 2:
                pipelined[i].step_async(_policy(info["action_mask"], rngs[i]))
        for i, s in enumerate(seeds):
            rng = np.random.default_rng(s)
            obs, info = plain.reset(seed=s)
            assert np.array_equal(obs, firsts[i][0])
            for expected in got[i]:
                o, r, term, trunc, info = plain.step(_policy(info["action_mask"], rng))
                for x, y in zip((o, r, term, trunc), expected, strict=True):
                    assert np.array_equal(x, y)
        assert sum(int((s[2] | s[3]).sum()) for s in got[0]) >= 2, "episodes ended"
    finally:
        for env in (*pipelined, plain):
            env.close()


def test_async_calls_out_of_order_are_refused(server: Server) -> None:
    from gymnasium.error import AlreadyPendingCallError, NoAsyncCallError

    venv = JunctionVectorEnv(N, server=server)
    try:
        venv.reset(seed=1)
        with pytest.raises(NoAsyncCallError):
            venv.step_wait()
        venv.step_async(np.zeros(N, dtype=np.int64))
        with pytest.raises(AlreadyPendingCallError):
            venv.step_async(np.zeros(N, dtype=np.int64))
        with pytest.raises(AlreadyPendingCallError):
            venv.reset(seed=1)
        obs, *_ = venv.step_wait()
        assert obs.shape == (N, venv.single_observation_space.shape[0])
        venv.step(np.zeros(N, dtype=np.int64))  # and the env goes on normally
    finally:
        venv.close()


def test_make_vec(server: Server) -> None:
    for vectorization_mode in (None, "vector_entry_point"):
        env = gym.make_vec(
            "junction/TJunctionLeft-v0",
            num_envs=2,
            vectorization_mode=vectorization_mode,
            autoreset_mode="same-step",
            density=0.2,
            server=server,
        )
        try:
            assert isinstance(env, JunctionVectorEnv)
            assert env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
            assert env.spec is not None and env.spec.id == "junction/TJunctionLeft-v0"
            obs, _ = env.reset(seed=1)
            assert obs.shape == (2, env.junction_spec.obs_len)
        finally:
            env.close()


def test_bad_arguments(server: Server) -> None:
    with pytest.raises(ValueError, match="autoreset_mode"):
        JunctionVectorEnv(2, server=server, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="num_envs"):
        JunctionVectorEnv(0, server=server)
    with pytest.raises(ValueError, match="JunctionParallelEnv"):
        JunctionVectorEnv(2, "four-way-two-egos", server=server)
    venv = JunctionVectorEnv(2, server=server)
    try:
        with pytest.raises(ValueError, match="num_envs=2"):
            venv.reset(seed=[1, 2, 3])
    finally:
        venv.close()


def test_an_action_buffer_refilled_while_a_step_is_in_flight(server: Server) -> None:
    # A trainer that works while the server steps (step_async) may refill its action array
    # before step_wait: info["action"] is what was sent, not what the buffer holds now.
    envs = JunctionVectorEnv(N, server=server, overrides={"shield.mode": "off"})
    try:
        envs.reset(seed=0)
        actions = np.zeros(N, dtype=np.int64)  # wait, offered and carried out
        envs.step_async(actions)
        actions[:] = 3
        _, _, _, _, info = envs.step_wait()
        assert np.array_equal(info["action"], np.zeros(N)), info["action"]
    finally:
        envs.close()
