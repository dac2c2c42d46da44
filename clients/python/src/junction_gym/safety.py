"""Safety-Gymnasium's step convention over the junction envs, without depending on it.

Safety-Gymnasium's ``step`` returns ``(obs, reward, cost, terminated, truncated, info)``, with
``info["cost_sum"]`` equal to the returned cost and one ``info["cost_<source>"]`` per source;
OmniSafe and the constrained-RL code written for it expect exactly that. (Safety-Gymnasium
itself pins gymnasium 0.28, so it cannot be installed beside this package's gymnasium 1.x;
nothing here imports it.)

* :func:`make` ``(env_id, **kwargs)``: ``gymnasium.make`` of a junction id (any keyword of
  :class:`~junction_gym.JunctionEnv`), wrapped in :class:`SafetyEnv`.
* :func:`make_vec` ``(env_id, num_envs, **kwargs)``: ``gymnasium.make_vec`` of it (the
  :class:`~junction_gym.JunctionVectorEnv` by default; ``vectorization_mode="sync"`` or
  ``"async"`` for Gymnasium's own), wrapped in :class:`SafetyVectorEnv`.

The cost is the server's per-step safety cost (docs/environment.md, "Costs"): ``info["cost"]``
of the underlying env. It is never lost at an autoreset: a step that finishes a trial returns
that step's cost in every autoreset mode (under same-step autoreset also in
``info["final_info"]["cost_sum"]``, beside the trial's ``episode_metrics``); the step that
next-step autoreset spends on resetting an env returns cost 0, as it returns reward 0.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper
from numpy.typing import NDArray

__all__ = ["SafetyEnv", "SafetyVectorEnv", "make", "make_vec", "step_costs"]

SafetyStep = tuple[Any, SupportsFloat, float, bool, bool, dict[str, Any]]
"""``(obs, reward, cost, terminated, truncated, info)``."""

SafetyVectorStep = tuple[
    Any, NDArray[Any], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]
]
"""``(obs, rewards, costs, terminated, truncated, infos)``, arrays of ``num_envs``."""


def _require_costs(cost_terms: tuple[str, ...], what: str) -> None:
    if not cost_terms:
        raise ValueError(
            f"{what}: the server sends no cost channel (a junction server older than it); "
            "update the server"
        )


class SafetyEnv(gym.Wrapper[Any, Any, Any, Any]):
    """A junction env whose ``step`` returns ``(obs, reward, cost, terminated, truncated,
    info)``, with ``info["cost_sum"] == cost`` and ``info["cost_<term>"]`` per term."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        _require_costs(env.unwrapped.junction_spec.cost_terms, "junction_gym.safety")  # type: ignore[attr-defined]

    def step(self, action: Any) -> SafetyStep:  # type: ignore[override]
        obs, reward, terminated, truncated, info = self.env.step(action)
        cost = float(info["cost"])
        info["cost_sum"] = cost
        return obs, reward, cost, terminated, truncated, info


def step_costs(info: dict[str, Any], num_envs: int) -> NDArray[np.float64]:
    """Each env's cost of a vector step, from a Gymnasium vector info: ``info["cost"]`` where
    the env stepped, its ``final_info["cost"]`` where it finished under same-step autoreset, 0
    where it was only reset (next-step autoreset)."""
    cost = np.zeros(num_envs, dtype=np.float64)
    if "cost" in info:
        cost = np.where(info["_cost"], info["cost"], cost)
    final = info.get("final_info")
    if isinstance(final, dict) and "cost" in final:
        cost = np.where(final["_cost"], final["cost"], cost)
    return cost


class SafetyVectorEnv(VectorWrapper):
    """A vector env of junction envs whose ``step`` returns ``(obs, rewards, costs, terminated,
    truncated, infos)``: ``costs`` ``[num_envs]`` float64, ``infos["cost_sum"]`` equal to it
    (every env marked in ``infos["_cost_sum"]``), and under same-step autoreset
    ``infos["final_info"]["cost_sum"]`` for the envs that finished."""

    def __init__(self, env: VectorEnv[Any, Any, Any]) -> None:
        super().__init__(env)
        spec = getattr(env.unwrapped, "junction_spec", None)
        if spec is None:  # Gymnasium's Sync/Async vector envs of JunctionEnv
            spec = env.unwrapped.get_attr("junction_spec")[0]  # type: ignore[attr-defined]
        _require_costs(spec.cost_terms, "junction_gym.safety")

    def step(self, actions: Any) -> SafetyVectorStep:  # type: ignore[override]
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        n = self.num_envs
        cost = step_costs(info, n)
        info["cost_sum"], info["_cost_sum"] = cost, np.ones(n, dtype=bool)
        final = info.get("final_info")
        if isinstance(final, dict) and "cost" in final:
            final["cost_sum"], final["_cost_sum"] = final["cost"], final["_cost"]
        return obs, rewards, cost, terminated, truncated, info


def make(env_id: str, **kwargs: Any) -> SafetyEnv:
    """``gymnasium.make(env_id, **kwargs)`` with Safety-Gymnasium's 6-tuple ``step`` (the ids
    are registered: importing this module imports the package)."""
    return SafetyEnv(gym.make(env_id, **kwargs))


def make_vec(env_id: str, num_envs: int = 1, **kwargs: Any) -> SafetyVectorEnv:
    """``gymnasium.make_vec(env_id, num_envs, **kwargs)`` with the 6-tuple ``step``."""
    return SafetyVectorEnv(gym.make_vec(env_id, num_envs=num_envs, **kwargs))
