"""The Stable-Baselines3 adapter: SB3's VecEnv conventions over one batched handle, and short
MaskablePPO and DQN runs through it (skipped where PyTorch is not set up: scripts/torch-py.sh)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip(
    "torch", reason="PyTorch is not set up (make setup: scripts/torch-py.sh)"
)
pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

from sb3_contrib import MaskablePPO  # noqa: E402
from sb3_contrib.common.maskable.utils import get_action_masks, is_masking_supported  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecMonitor  # noqa: E402

from junction_gym import JunctionVectorEnv, Server  # noqa: E402
from junction_gym.sb3 import JunctionVecEnv  # noqa: E402

N = 4


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    # Beside the server on two cores, PyTorch's default threads cost ~10x (docs/python.md).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def venv(server: Server) -> Iterator[JunctionVecEnv]:
    env = JunctionVecEnv(N, server=server, density=0.2)
    yield env
    env.close()


def test_the_sb3_conventions_step_for_step(venv: JunctionVecEnv, server: Server) -> None:
    assert isinstance(venv, VecEnv) and venv.num_envs == N
    assert is_masking_supported(venv)
    reference = JunctionVectorEnv(N, server=server, density=0.2, autoreset_mode="same-step")
    rng = np.random.default_rng(0)
    try:
        venv.seed(50)
        obs = venv.reset()
        expected, info = reference.reset(seed=50)
        assert np.array_equal(obs, expected) and obs.flags.writeable
        assert [i["seed"] for i in venv.reset_infos] == [50 + i for i in range(N)]
        finished = 0
        for _ in range(60):
            masks = get_action_masks(venv)
            assert masks.shape == (N, 4) and masks.dtype == bool and masks.any(axis=1).all()
            assert np.array_equal(masks, info["action_mask"].astype(bool))
            actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
            obs, rewards, dones, infos = venv.step(actions)
            expected, reward, terminated, truncated, info = reference.step(actions)
            assert np.array_equal(obs, expected) and np.array_equal(rewards, reward)
            assert np.array_equal(dones, terminated | truncated) and rewards.dtype == np.float32
            assert len(infos) == N
            for i in range(N):
                assert infos[i]["action"] in (0, actions[i])
                if dones[i]:
                    finished += 1
                    assert np.array_equal(infos[i]["terminal_observation"], info["final_obs"][i])
                    assert infos[i]["TimeLimit.truncated"] is False
                    assert infos[i]["is_success"] == (
                        infos[i]["episode_metrics"]["outcome"] == "success"
                    )
                else:
                    assert "terminal_observation" not in infos[i]
        assert finished >= 10
    finally:
        reference.close()


class _MasksRespected(BaseCallback):  # type: ignore[misc]
    """Checks every action MaskablePPO took against the mask it was given."""

    def __init__(self) -> None:
        super().__init__()
        self.steps = 0

    def _on_step(self) -> bool:
        masks = self.locals["action_masks"]
        actions = self.locals["actions"]
        assert masks[np.arange(len(actions)), actions].all(), "an action outside the mask"
        self.steps += 1
        return True


def _finite(model: Any) -> bool:
    return all(torch.isfinite(p).all() for p in model.policy.parameters())


def test_maskable_ppo_learns_a_few_hundred_steps(venv: JunctionVecEnv) -> None:
    model = MaskablePPO(
        "MlpPolicy", VecMonitor(venv), n_steps=64, batch_size=64, n_epochs=2, seed=0
    )
    check = _MasksRespected()
    model.learn(total_timesteps=512, callback=check)
    assert check.steps * N >= 512
    assert _finite(model)
    obs = venv.reset()
    action, _ = model.predict(obs, action_masks=venv.action_masks(), deterministic=True)
    assert venv.action_masks()[np.arange(N), action].all()
    assert len(model.ep_info_buffer) > 0, "VecMonitor saw episodes end"


def test_dqn_learns_a_few_hundred_steps(venv: JunctionVecEnv) -> None:
    model = DQN("MlpPolicy", venv, learning_starts=64, buffer_size=2_000, train_freq=4, seed=0)
    model.learn(total_timesteps=400)
    assert _finite(model)
    assert model.replay_buffer.size() > 0
    assert np.isfinite(model.replay_buffer.rewards[: model.replay_buffer.size()]).all()


def test_unsupported_per_env_calls_say_so(venv: JunctionVecEnv) -> None:
    assert venv.get_attr("render_mode") == [None] * N
    with pytest.raises(AttributeError):
        venv.get_attr("no_such_attribute")
    with pytest.raises(AttributeError, match="per env"):
        venv.set_attr("render_mode", "rgb_array")
    with pytest.raises(AttributeError):
        venv.env_method("reset")
    assert len(venv.env_method("action_masks", indices=[1, 2])) == 2
    assert venv.env_is_wrapped(VecMonitor) == [False] * N
    with pytest.raises(TypeError, match="autoreset_mode"):
        JunctionVecEnv(2, autoreset_mode="next-step")
