"""No empty masks (a finished env offers wait) and info["action"] (what the env carried out), in
the single, vector and PettingZoo envs."""

from __future__ import annotations

import numpy as np
import pytest

from junction_gym import JunctionEnv, JunctionParallelEnv, JunctionVectorEnv, Server

WAIT_ONLY = [1, 0, 0, 0]


def _masked_probabilities(mask: np.ndarray) -> np.ndarray:
    """What a masked policy does with uniform logits: NaN for a row that offers nothing."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return mask / mask.sum(axis=-1, keepdims=True)


@pytest.mark.parametrize("mode", ["next-step", "same-step"])
def test_a_masked_sampler_runs_through_many_autoresets(server: Server, mode: str) -> None:
    envs = JunctionVectorEnv(8, server=server, autoreset_mode=mode, density=0.2)
    rng = np.random.default_rng(0)
    finished = 0
    try:
        obs, info = envs.reset(seed=3)
        for _ in range(300):
            mask = info["action_mask"]
            probs = _masked_probabilities(mask.astype(np.float64))
            assert np.isfinite(probs).all(), "a row with no offered action"
            actions = np.array([rng.choice(len(p), p=p) for p in probs])
            assert mask[np.arange(8), actions].all()
            obs, _, terminated, truncated, info = envs.step(actions)
            done = terminated | truncated
            finished += int(done.sum())
            if mode == "next-step" and done.any():
                assert (info["action_mask"][done] == WAIT_ONLY).all()
                assert (envs.action_masks()[done] == np.array(WAIT_ONLY, dtype=bool)).all()
            if mode == "same-step" and done.any():
                assert (info["final_info"]["action_mask"][done] == WAIT_ONLY).all()
            stepped = info["_action"]
            replaced = info["replaced"] & info["_replaced"]
            assert (info["action"][replaced] == 0).all(), "a replaced action became wait"
            kept = stepped & ~replaced
            if mode == "next-step":
                assert (info["action"][kept] == actions[kept]).all()
        assert finished >= 50, "many autoresets"
    finally:
        envs.close()


def test_an_unoffered_go_is_replaced_and_the_info_says_wait(server: Server) -> None:
    env = JunctionEnv(server=server, density=0.3)
    try:
        seen = 0
        for seed in range(30):
            _, info = env.reset(seed=seed)
            refused = np.flatnonzero(info["action_mask"] == 0)
            if refused.size == 0:
                continue
            _, _, terminated, _, info = env.step(int(refused[-1]))
            assert info["replaced"] is True and info["action"] == 0
            seen += 1
            if not terminated:
                offered = np.flatnonzero(info["action_mask"])
                _, _, terminated, _, info = env.step(int(offered[-1]))
                assert info["replaced"] is False and info["action"] == int(offered[-1])
            if seen >= 3:
                break
        assert seen >= 3, "some seed should refuse a go"
    finally:
        env.close()


def test_pettingzoo_agents_end_with_wait_offered_and_report_their_action(server: Server) -> None:
    env = JunctionParallelEnv("t-junction-two-egos", server=server)
    try:
        observations, _ = env.reset(seed=2)
        rng = np.random.default_rng(1)
        ended = 0
        while env.agents:
            actions = {
                agent: int(rng.choice(np.flatnonzero(observations[agent]["action_mask"])))
                for agent in env.agents
            }
            observations, _, terminations, _, infos = env.step(actions)
            for agent, info in infos.items():
                assert info["action"] in (0, actions[agent])
                assert info["action"] == (0 if info["replaced"] else actions[agent])
                if terminations[agent]:
                    ended += 1
                    assert observations[agent]["action_mask"].tolist() == WAIT_ONLY
        assert ended == 2
    finally:
        env.close()
