"""``JunctionVecEnv``: a Stable-Baselines3 ``VecEnv`` over one batched server handle.

SB3's own ``make_vec_env`` steps one env per request (``DummyVecEnv`` of ``JunctionEnv``); this
adapter steps all of them in one request, through a :class:`~junction_gym.JunctionVectorEnv`
in same-step autoreset mode, and follows SB3's conventions: a finished env's step returns the
next episode's first observation, with the finished one in ``info["terminal_observation"]``;
``info["TimeLimit.truncated"]`` is false (the env never truncates); ``info["is_success"]`` and
``info["episode_metrics"]`` come with the last step of a trial; every step's info has its safety
``cost`` and ``cost_<term>`` (a finished env's: its finishing step's).
:meth:`JunctionVecEnv.action_masks` (also through ``env_method("action_masks")``) is what
sb3-contrib's MaskablePPO reads.

Needs stable-baselines3 (the ``sb3`` extra). Wrap it in ``VecMonitor`` for SB3's episode
statistics (``ep_rew_mean``), as any ``VecEnv``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from junction_gym.env import cost_keys
from junction_gym.errors import missing_extra
from junction_gym.vector import JunctionVectorEnv

_CPU_TORCH = (
    " (it pulls in PyTorch: without a GPU, install the CPU-only build first, "
    "pip install torch --index-url https://download.pytorch.org/whl/cpu, about 200 MB instead "
    'of the CUDA build\'s 5 GB; docs/python.md, "Training a Stable-Baselines3 agent")'
)

try:
    from stable_baselines3.common.vec_env.base_vec_env import (
        VecEnv,
        VecEnvIndices,
        VecEnvObs,
        VecEnvStepReturn,
    )
except ModuleNotFoundError as err:
    raise missing_extra(
        err, "junction_gym.sb3", "sb3", ("stable_baselines3", "torch"), _CPU_TORCH
    ) from err

__all__ = ["JunctionVecEnv"]

_PER_ENV_KEYS = ("replaced", "action")


class JunctionVecEnv(VecEnv):  # type: ignore[misc]
    """``num_envs`` single-agent junction envs as one SB3 ``VecEnv`` (one request per step).

    Args:
        num_envs: how many envs (all on one server handle).
        scenario: a built-in scenario name (default ``t-junction-left``).
        **kwargs: the keyword arguments of :class:`~junction_gym.JunctionEnv` (``density``,
            ``reward``, ``z``, ``toml``, ``overrides``, ``server``, ``endpoint``, ...).

    ``seed(s)`` before ``reset()`` gives env i the seed ``s + i`` (SB3's convention, the same as
    ``JunctionVectorEnv.reset(seed=s)``); ``set_options({"overrides": {...}})`` sets scenario
    overrides for the next reset.
    """

    def __init__(self, num_envs: int = 8, scenario: str | None = None, **kwargs: Any) -> None:
        for fixed in ("autoreset_mode", "copy"):
            if fixed in kwargs:
                raise TypeError(f"JunctionVecEnv sets {fixed!r} itself (SB3's conventions)")
        self.venv = JunctionVectorEnv(
            num_envs, scenario, autoreset_mode="same-step", copy=True, **kwargs
        )
        super().__init__(
            self.venv.num_envs, self.venv.single_observation_space, self.venv.single_action_space
        )
        self.render_mode = self.venv.render_mode
        self.junction_spec = self.venv.junction_spec
        # Per env and step: what it did, and its safety cost (cost, cost_<term>) if sent.
        self._per_env_keys = (*_PER_ENV_KEYS, *cost_keys(self.junction_spec.cost_terms))

    # -- the VecEnv interface ------------------------------------------------------------------

    def reset(self) -> VecEnvObs:
        seeds: list[int | None] | None = None
        if any(s is not None for s in self._seeds):
            seeds = list(self._seeds)
        options = self._options[0] if self._options and self._options[0] else None
        obs, info = self.venv.reset(seed=seeds, options=options)
        seed_given = info.get("_seed", np.zeros(self.num_envs, dtype=bool))
        self.reset_infos = [
            {"action_mask": info["action_mask"][i].copy(), **_seed_of(info, seed_given, i)}
            for i in range(self.num_envs)
        ]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: NDArray[Any]) -> None:
        self.venv.step_async(np.asarray(actions).reshape(self.num_envs))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, terminated, truncated, info = self.venv.step_wait()
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        masks = info["action_mask"]
        for i, env_info in enumerate(infos):
            env_info["action_mask"] = masks[i].copy()
        for key in self._per_env_keys:
            if key in info:
                for i in np.flatnonzero(info[f"_{key}"]):
                    infos[i][key] = info[key][i].item()
        if dones.any():
            final = info["final_info"]
            metrics = final["episode_metrics"]
            for i in np.flatnonzero(dones):
                env_info = infos[i]
                env_info["terminal_observation"] = info["final_obs"][i]
                env_info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                for key in self._per_env_keys:
                    if key in final:
                        env_info[key] = final[key][i].item()
                env_info["episode_metrics"] = {
                    k: (v[i].item() if isinstance(v[i], np.generic) else v[i])
                    for k, v in metrics.items()
                    if not k.startswith("_")
                }
                env_info["is_success"] = bool(final["is_success"][i])
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def action_masks(self) -> NDArray[np.bool_]:
        """``[num_envs, n_actions]`` bools: what the shield offers now (MaskablePPO)."""
        return self.venv.action_masks()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the batch (the same for every env), once per index."""
        owner = self if hasattr(self, attr_name) else self.venv
        value = getattr(owner, attr_name)  # AttributeError when neither has it
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(
            f"JunctionVecEnv cannot set {attr_name!r} per env: the envs share one server handle"
        )

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Only ``action_masks`` is per env (one row each); other methods do not exist."""
        if method_name != "action_masks" or method_args or method_kwargs:
            raise AttributeError(f"JunctionVecEnv has no per-env method {method_name!r}")
        masks = self.action_masks()
        return [masks[i] for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[NDArray[np.uint8] | None]:
        frames = self.venv.render()
        return [None] * self.num_envs if frames is None else list(frames)

    def _indices(self, indices: VecEnvIndices) -> Iterable[int]:
        return list(self._get_indices(indices))


def _seed_of(info: dict[str, Any], given: NDArray[np.bool_], i: int) -> dict[str, int]:
    return {"seed": int(info["seed"][i])} if given[i] else {}
