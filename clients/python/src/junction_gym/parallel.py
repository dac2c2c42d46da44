"""``JunctionParallelEnv``: a (multi-ego) junction scenario as a PettingZoo ``ParallelEnv``.

Needs the ``pettingzoo`` extra (``pip install 'junction-gym[pettingzoo]'``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from junction_gym._connection import (
    Connection,
    CurveKeys,
    ScenarioArg,
    reset_overrides,
    scenario_overrides,
)
from junction_gym.client import DEFAULT_TIMEOUT, Client
from junction_gym.env import (
    RENDER_MODES,
    action_space_of,
    action_space_overrides,
    carried_out_continuous,
    check_render_mode,
    cost_info,
    episode_info,
    executed_actions,
    frame_size,
    observation_space,
    offer_wait_when_finished,
    random_seed,
    render_fps,
    sends_costs,
    single_env_error,
)
from junction_gym.errors import JunctionError, missing_extra
from junction_gym.protocol import Batch, EnvSpec, OverrideValue
from junction_gym.registration import PETTINGZOO_ONLY_IDS
from junction_gym.server import Server

try:
    from pettingzoo import ParallelEnv
except ModuleNotFoundError as err:
    raise missing_extra(err, "junction_gym.parallel", "pettingzoo", ("pettingzoo",)) from err

__all__ = ["PARALLEL_IDS", "AgentObs", "JunctionParallelEnv", "parallel_env"]

PARALLEL_IDS: dict[str, str] = dict(PETTINGZOO_ONLY_IDS)
"""PettingZoo ids of the multi-ego built-in scenarios (for :func:`parallel_env`)."""

AgentObs = dict[str, NDArray[Any]]


class JunctionParallelEnv(ParallelEnv[str, AgentObs, int]):  # type: ignore[misc]
    """Every ego of a junction scenario acting at once (PettingZoo's parallel API).

    Each agent observes ``{"observation": float32 vector, "action_mask": int8 vector}`` (the
    PettingZoo convention; 1 = offered by the safety shield) and acts in ``Discrete(n)``. Rewards
    and terminations are per agent; an agent whose trial ended (success, collision or timeout:
    ``terminated``) is removed from :attr:`agents`, and the episode is over when none is left.
    Its last step's info holds ``episode_metrics`` and ``is_success`` (and its last observation's
    ``action_mask`` offers only wait); every step's info says whether its action was
    ``replaced`` by wait and which ``action`` was carried out. A missing action counts as wait.
    Each agent's 100-step clock starts at the first go the shield offers *it*; until then its
    mask offers wait alone and its steps earn nothing and are not counted as decision steps.

    Arguments as for :class:`~junction_gym.JunctionEnv` (default scenario
    ``t-junction-two-egos``); single-agent scenarios work too. ``action_space="continuous"``
    gives each agent ``Box(-1, 1, (1,), float32)`` (the continuous variant; its observation
    ends with the shield's verdict on ``junction_spec.safe_accels``, also each step's
    ``info["safe_accels"]``; ``info["action"]`` is the float carried out, 0.0 where replaced;
    a Box has no mask, so its observation is ``{"observation": ...}`` alone).
    """

    metadata: dict[str, Any] = {
        "name": "junction_v0",
        "render_modes": list(RENDER_MODES),
        "render_fps": 5,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: ScenarioArg | None = None,
        *,
        toml: str | None = None,
        density: float | None = None,
        reward: str | None = None,
        z: float | None = None,
        margin: float | None = None,
        overrides: Mapping[str, OverrideValue] | None = None,
        endpoint: str | None = None,
        server: Server | None = None,
        token: str | None = None,
        curve: CurveKeys | None = None,
        timeout: float | None = DEFAULT_TIMEOUT,
        render_mode: str | None = None,
        render_size: tuple[int, int] | None = None,
        action_space: str | None = None,
    ) -> None:
        check_render_mode(render_mode)
        self._render_size = frame_size(render_size)
        if scenario is None and toml is None:
            scenario = "t-junction-two-egos"
        made_overrides = action_space_overrides(
            action_space,
            scenario_overrides(
                density=density, reward=reward, z=z, margin=margin, overrides=overrides
            ),
        )
        self._conn = Connection(
            endpoint=endpoint, server=server, token=token, timeout=timeout, curve=curve
        )
        made = self._conn.make(
            scenario, toml=toml, overrides=made_overrides, num_envs=1, autoreset="disabled"
        )
        spec = made.spec
        self.junction_spec: EnvSpec = spec
        self.handle: int = made.handle
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": render_fps(spec)}
        self.possible_agents: list[str] = list(spec.agents)
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        box = observation_space(spec)
        mask_box = spaces.Box(low=0, high=1, shape=(spec.n_actions,), dtype=np.int8)
        # A Box action has no mask: the continuous variant's agents observe the vector alone
        # (its safe_accels block is the shield's verdict).
        parts: dict[str, spaces.Space[Any]] = {"observation": box}
        if not spec.continuous:
            parts["action_mask"] = mask_box
        self.observation_spaces = {
            agent: spaces.Dict(dict(parts)) for agent in self.possible_agents
        }
        self.action_spaces = {agent: action_space_of(spec) for agent in self.possible_agents}
        self._continuous = spec.continuous
        self._actions = np.zeros(
            (1, len(self.possible_agents)), dtype="<f4" if self._continuous else "<i4"
        )
        self._masks = offer_wait_when_finished(
            np.zeros((len(self.possible_agents), spec.n_actions), dtype=np.int8)
        )
        self._seeded = False
        self._costs = sends_costs(self._conn.client)

    @property
    def client(self) -> Client:
        return self._conn.client

    def observation_space(self, agent: str) -> spaces.Space[Any]:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space[Any]:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, AgentObs], dict[str, dict[str, Any]]]:
        if seed is None and not self._seeded:
            seed = random_seed(np.random.default_rng())
        batch = self._conn.client.reset(self.handle, seed=seed, options=reset_overrides(options))
        self._seeded = True
        self.agents = list(self.possible_agents)
        self._masks = offer_wait_when_finished(batch.mask[0].view(np.int8))
        observations = {agent: self._observe(batch, i) for agent, i in self._index.items()}
        infos: dict[str, dict[str, Any]] = {agent: {} for agent in self.agents}
        return observations, infos

    def step(
        self, actions: Mapping[str, Any]
    ) -> tuple[
        dict[str, AgentObs],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        live = self.agents
        acts = self._actions
        acts.fill(0)
        for agent, action in actions.items():
            i = self._index.get(agent)
            if i is None:
                raise KeyError(f"unknown agent {agent!r} (agents: {self.possible_agents})")
            if self._continuous:
                value = np.asarray(action, dtype=np.float32).reshape(-1)
                if value.size != 1:
                    raise ValueError(
                        f"action of {agent!r}: the continuous variant takes one float in [-1, 1] "
                        f"(shape (1,)), got shape {np.shape(action)}"
                    )
                acts[0, i] = value[0]
            else:
                acts[0, i] = int(action)
        offered = self._masks
        try:
            batch = self._conn.client.step(self.handle, acts)
        except JunctionError as err:
            raise single_env_error(err, "JunctionParallelEnv") from None
        self._masks = offer_wait_when_finished(batch.mask[0].view(np.int8))
        agent_infos = {entry["env"]: entry["agents"] for entry in batch.infos}.get(0)
        observations: dict[str, AgentObs] = {}
        rewards: dict[str, float] = {}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        infos: dict[str, dict[str, Any]] = {}
        terms = self.junction_spec.cost_terms
        for agent in live:
            i = self._index[agent]
            observations[agent] = self._observe(batch, i)
            rewards[agent] = float(batch.reward[0, i])
            terminations[agent] = bool(batch.terminated[0, i])
            truncations[agent] = bool(batch.truncated[0, i])
            info: dict[str, Any] = {"replaced": False}
            if self._costs:
                cost_info(info, terms, batch.cost[0, i], batch.costs[0, i])
            if agent_infos and i < len(agent_infos):
                info["replaced"] = bool(agent_infos[i]["replaced"])
                episode_info(info, agent_infos[i]["episode"], terms)
            if self._continuous:
                info["safe_accels"] = self.junction_spec.safe_accels_of(batch.obs[0, i]).copy()
                info["action"] = float(
                    carried_out_continuous(acts[0, i], np.bool_(info["replaced"]))
                )
            else:
                info["action"] = int(
                    executed_actions(acts[0, i], offered[i], np.bool_(info["replaced"]))
                )
            infos[agent] = info
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def _observe(self, batch: Batch, i: int) -> AgentObs:
        if self._continuous:
            return {"observation": batch.obs[0, i].copy()}
        return {"observation": batch.obs[0, i].copy(), "action_mask": self._masks[i].copy()}

    def render(self) -> NDArray[np.uint8] | None:
        """The env drawn by the server (``render_mode="rgb_array"``): ``[height, width, 3]``."""
        if self.render_mode is None:
            return None
        width, height = self._render_size
        return self._conn.client.render(self.handle, 0, width=width, height=height)

    def close(self) -> None:
        conn = getattr(self, "_conn", None)
        if conn is not None:
            conn.close()


def parallel_env(
    id_or_scenario: str = "junction/TJunctionTwoEgos-v0", **kwargs: Any
) -> JunctionParallelEnv:
    """A :class:`JunctionParallelEnv` by PettingZoo id (:data:`PARALLEL_IDS`) or scenario name."""
    scenario = PARALLEL_IDS.get(id_or_scenario, id_or_scenario)
    if "/" in scenario:
        raise ValueError(
            f"unknown PettingZoo id {id_or_scenario!r}; known: {sorted(PARALLEL_IDS)} "
            "(or pass a built-in scenario name)"
        )
    return JunctionParallelEnv(scenario, **kwargs)
