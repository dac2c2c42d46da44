"""Gymnasium's own vector envs over JunctionEnv (SyncVectorEnv, AsyncVectorEnv, make_vec in every
vectorization mode) in every autoreset mode, step for step against JunctionVectorEnv, on batches
where trials that went and trials that timed out without going end in the same step."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorEnv

from junction_gym import NEVER_WENT, JunctionEnv, JunctionVectorEnv, Server

N = 4
DECISIONS = 4
"""``time.decision_steps``: every trial lasts at most this many steps, so that the always-waiting
env times out in the step in which the others take their last-moment go."""
KWARGS: dict[str, Any] = {"density": 0.1, "overrides": {"time.decision_steps": DECISIONS}}
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]
MAKERS = ["SyncVectorEnv", "AsyncVectorEnv", "make_vec-sync", "make_vec-async", "make_vec-vep"]


def _gymnasium_vector(maker: str, mode: AutoresetMode, server: Server) -> VectorEnv:
    # Worker processes (async) cannot share the Server object: they connect to its endpoint.
    def single(**extra: Any) -> Callable[[], gym.Env[Any, Any]]:
        return lambda: JunctionEnv(**KWARGS, **extra)

    if maker == "SyncVectorEnv":
        return SyncVectorEnv([single(server=server) for _ in range(N)], autoreset_mode=mode)
    if maker == "AsyncVectorEnv":
        fns = [single(endpoint=server.endpoint) for _ in range(N)]
        return AsyncVectorEnv(fns, autoreset_mode=mode)
    vectorization = maker.removeprefix("make_vec-")
    if vectorization == "vep":
        return gym.make_vec(
            "junction/TJunctionLeft-v0",
            num_envs=N,
            vectorization_mode="vector_entry_point",
            autoreset_mode=mode,
            server=server,
            **KWARGS,
        )
    return gym.make_vec(
        "junction/TJunctionLeft-v0",
        num_envs=N,
        vectorization_mode=vectorization,
        vector_kwargs={"autoreset_mode": mode},
        endpoint=server.endpoint,
        **KWARGS,
    )


def _differences(a: Any, b: Any, path: str = "info") -> list[str]:
    """Where two (vector) info dicts differ: keys, dtypes, values (NaN equal to NaN)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if sorted(a) != sorted(b):
            return [f"{path}: keys {sorted(a)} != {sorted(b)}"]
        return [d for k in a for d in _differences(a[k], b[k], f"{path}[{k!r}]")]
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape:
            return [f"{path}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"]
        if a.dtype == object:
            return [
                d
                for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in _differences(x, y, f"{path}[{i}]")
            ]
        same = np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        return [] if same else [f"{path}: {a!r} != {b!r}"]
    if type(a) is not type(b) or not data_equivalence(a, b):
        return [f"{path}: {a!r} != {b!r}"]
    return []


class LastMomentPolicy:
    """Env 0 always waits (a timeout that never went); env 1 picks a random offered action; the
    others wait and take the fastest offered go at their last decision step. Masked sampling
    needs a non-empty mask in every row, finished envs included."""

    def __init__(self, mode: AutoresetMode, seed: int) -> None:
        self.mode = mode
        self.rng = np.random.default_rng(seed)
        self.taken = np.zeros(N, dtype=np.int64)  # decision steps taken in the current trial
        self.resetting = np.zeros(N, dtype=bool)  # next-step: this step resets these envs

    def act(self, mask: np.ndarray) -> np.ndarray:
        actions = np.zeros(N, dtype=np.int64)
        for i in range(N):
            offered = np.flatnonzero(mask[i])  # IndexError on an empty mask
            if i == 1:
                actions[i] = self.rng.choice(offered)
            elif i >= 2 and self.taken[i] == DECISIONS - 1:
                actions[i] = offered[-1]
        return actions

    def stepped(self, done: np.ndarray) -> None:
        if self.mode == AutoresetMode.NEXT_STEP:
            self.taken[~self.resetting] += 1
            self.taken[self.resetting] = 0
            self.resetting = done.copy()
        else:
            self.taken += 1
            self.taken[done] = 0


@pytest.mark.parametrize("maker", MAKERS)
@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_gymnasium_vector_envs_match_the_batched_one(
    server: Server, mode: AutoresetMode, maker: str
) -> None:
    ours = JunctionVectorEnv(N, server=server, autoreset_mode=mode, **KWARGS)
    theirs = _gymnasium_vector(maker, mode, server)
    policy = LastMomentPolicy(mode, seed=5)
    together = 0  # steps in which a trial that went and one that never went both ended
    try:
        assert theirs.metadata["autoreset_mode"] == mode
        obs_a, info_a = ours.reset(seed=300)
        obs_b, info_b = theirs.reset(seed=300)
        assert np.array_equal(obs_a, obs_b)
        assert not _differences(info_a, info_b), _differences(info_a, info_b)
        for _ in range(4 * (DECISIONS + 1)):
            actions = policy.act(info_a["action_mask"])
            a, b = ours.step(actions), theirs.step(actions)
            for name, x, y in zip(("obs", "reward", "terminated", "truncated"), a, b, strict=False):
                assert np.array_equal(x, y), name
            info_a, info_b = a[4], b[4]
            assert sorted(info_a) == sorted(info_b)
            assert not _differences(info_a, info_b), _differences(info_a, info_b)
            done = a[2] | a[3]
            policy.stepped(done)
            if done.any():
                final = info_a["final_info"] if mode == AutoresetMode.SAME_STEP else info_a
                metrics = final["episode_metrics"]
                went = metrics["time_to_go"][done] != NEVER_WENT
                together += int(went.any() and (~went).any())
                assert np.isnan(metrics["delta_at_go"][done][~went]).all()
                assert (final["action"][done][~went] == 0).all(), "a timeout only waited"
            if mode == AutoresetMode.DISABLED and done.any():
                obs_a, info_a = ours.reset(options={"reset_mask": done.copy()})
                obs_b, info_b = theirs.reset(options={"reset_mask": done.copy()})
                assert np.array_equal(obs_a, obs_b)
                # Gymnasium's infos hold the reset envs' masks only; ours every env's current
                # one (no empty mask for a masked sampler), the same where both have one.
                batched = isinstance(theirs.unwrapped, JunctionVectorEnv)  # make_vec's default
                assert info_a["_action_mask"].all()
                assert (info_b["_action_mask"] == (True if batched else done)).all()
                assert np.array_equal(info_a["action_mask"][done], info_b["action_mask"][done])
                assert np.array_equal(info_a["action_mask"], ours.action_masks())
                rest = {k: v for k, v in info_a.items() if not k.endswith("action_mask")}
                rest_b = {k: v for k, v in info_b.items() if not k.endswith("action_mask")}
                assert not _differences(rest, rest_b), _differences(rest, rest_b)
        assert together >= 2, "the batches should end went and never-went trials together"
    finally:
        ours.close()
        theirs.close()
