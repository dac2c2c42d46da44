"""``JunctionVectorEnv``: a batch of single-agent junction envs on one server handle, or spread
over several servers (``endpoints=[...]``, :mod:`junction_gym.transport`).

One ``step`` is one round trip, whatever the number of envs; the observations are numpy views on
the reply's bytes (read-only; ``copy=True`` gives writable copies). The info dict follows
Gymnasium's vector convention (every key ``k`` has a boolean ``_k`` saying which envs have it)
and holds what a :class:`gymnasium.vector.SyncVectorEnv` of :class:`~junction_gym.JunctionEnv`
would: ``action_mask`` always (a finished env's offers only wait, which is ignored);
``replaced`` and ``action`` (the action carried out) for envs that stepped; ``seed`` for envs
that were reset; ``episode_metrics`` and ``is_success`` for envs whose trial ended (in
``final_info``, beside ``final_obs``, under same-step autoreset). In ``episode_metrics``,
``time_to_go`` is -1 and ``delta_at_go`` NaN for a trial that never went (as in the single
env's).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.error import AlreadyPendingCallError, NoAsyncCallError
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import ArrayLike, NDArray

from junction_gym._connection import (
    Connection,
    CurveKeys,
    ScenarioArg,
    reset_overrides,
    scenario_overrides,
)
from junction_gym.client import DEFAULT, DEFAULT_TIMEOUT, Client, Timeout
from junction_gym.env import (
    NEVER_WENT,
    RENDER_MODES,
    action_space_of,
    action_space_overrides,
    carried_out_continuous,
    check_render_mode,
    executed_actions,
    frame_size,
    observation_space,
    offer_wait_when_finished,
    random_seed,
    render_fps,
    sends_costs,
)
from junction_gym.protocol import (
    AutoresetName,
    Batch,
    EnvInfoDict,
    EnvSpec,
    EpisodeDict,
    OverrideValue,
)
from junction_gym.server import Server
from junction_gym.transport import OneServer, ServerSpan, Transport

__all__ = ["JunctionVectorEnv", "autoreset_mode"]

_MODES: dict[str, AutoresetMode] = {
    "next-step": AutoresetMode.NEXT_STEP,
    "same-step": AutoresetMode.SAME_STEP,
    "disabled": AutoresetMode.DISABLED,
}
_WIRE: dict[AutoresetMode, AutoresetName] = {
    AutoresetMode.NEXT_STEP: "next-step",
    AutoresetMode.SAME_STEP: "same-step",
    AutoresetMode.DISABLED: "disabled",
}

_METRIC_DTYPES: tuple[tuple[str, type[np.generic]], ...] = (
    ("min_distance", np.float64),
    ("episode_return", np.float64),
    ("braking_steps", np.int64),
    ("ego_braking_steps", np.int64),
    ("decision_steps", np.int64),
    ("env_steps", np.int64),
)


def autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    """An :class:`AutoresetMode` from itself, its value (``"NextStep"``) or the wire name."""
    if isinstance(mode, AutoresetMode):
        return mode
    if mode in _MODES:
        return _MODES[mode]
    try:
        return AutoresetMode(mode)
    except ValueError:
        names = [*_MODES, *(m.value for m in AutoresetMode)]
        raise ValueError(f"autoreset_mode must be one of {names}, not {mode!r}") from None


StepResult = tuple[
    NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]
]
"""What ``step`` (and ``step_wait``) return: observations, rewards, terminated, truncated, infos."""


class JunctionVectorEnv(VectorEnv[NDArray[np.float32], NDArray[Any], NDArray[Any]]):
    """``num_envs`` copies of a single-agent junction scenario, stepped in one request.

    Args:
        num_envs: how many envs (one server handle holds them all).
        scenario, toml, density, reward, z, margin, overrides, endpoint, server, token, curve,
            timeout, render_mode, render_size: as for :class:`~junction_gym.JunctionEnv`
            (:meth:`render` returns a tuple of frames, one per env, as ``SyncVectorEnv``).
        endpoints: several servers (endpoint strings or :class:`Server` objects) instead of
            ``endpoint``/``server``: the envs are spread over them in contiguous blocks and
            stepped on all at once, with one server's trajectories
            (:class:`~junction_gym.transport.ServerSpan`); ``token`` and ``curve`` apply to
            each.
        autoreset_mode: Gymnasium's :class:`~gymnasium.vector.AutoresetMode` (or
            ``"next-step"``, ``"same-step"``, ``"disabled"``); it is the handle's mode on the
            server and ``metadata["autoreset_mode"]``.
        copy: return writable copies of the observations instead of read-only views.
        action_space: ``"continuous"``: the continuous variant, as for
            :class:`~junction_gym.JunctionEnv` (``single_action_space`` is ``Box(-1, 1, (1,),
            float32)``; actions ``[num_envs, 1]`` or ``[num_envs]``, sent as float32; every
            info holds ``safe_accels`` ``[num_envs, 15]``, the observations' verdict block).

    ``reset(seed=s)`` gives env i the seed ``s + i`` (a list gives one seed per env);
    ``options={"reset_mask": mask}`` resets only the masked envs (what disabled autoreset
    needs); ``options={"overrides": {...}}`` sets scenario overrides for the coming episodes.
    """

    metadata: dict[str, Any] = {
        "render_modes": list(RENDER_MODES),
        "render_fps": 5,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        scenario: ScenarioArg | None = None,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        toml: str | None = None,
        density: float | None = None,
        reward: str | None = None,
        z: float | None = None,
        margin: float | None = None,
        overrides: Mapping[str, OverrideValue] | None = None,
        endpoint: str | None = None,
        server: Server | None = None,
        endpoints: Sequence[str | Server] | None = None,
        token: str | None = None,
        curve: CurveKeys | None = None,
        timeout: float | None = DEFAULT_TIMEOUT,
        render_mode: str | None = None,
        render_size: tuple[int, int] | None = None,
        copy: bool = False,
        action_space: str | None = None,
    ) -> None:
        check_render_mode(render_mode)
        self._render_size = frame_size(render_size)
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, not {num_envs}")
        mode = _mode_of(autoreset_mode)
        made_overrides = action_space_overrides(
            action_space,
            scenario_overrides(
                density=density, reward=reward, z=z, margin=margin, overrides=overrides
            ),
        )
        self._transport: Transport
        if endpoints is not None:
            if endpoint is not None or server is not None:
                raise TypeError(
                    "give endpoints= (several servers) or endpoint=/server= (one), not both"
                )
            self._transport = ServerSpan(
                endpoints,
                scenario,
                toml=toml,
                overrides=made_overrides,
                num_envs=int(num_envs),
                autoreset=_WIRE[mode],
                token=token,
                curve=curve,
                timeout=timeout,
            )
        else:
            conn = Connection(
                endpoint=endpoint, server=server, token=token, timeout=timeout, curve=curve
            )
            self._transport = OneServer(
                conn,
                scenario,
                toml=toml,
                overrides=made_overrides,
                num_envs=int(num_envs),
                autoreset=_WIRE[mode],
            )
        spec = self._transport.spec
        if spec.num_agents != 1:
            self._transport.close()
            raise ValueError(
                f"scenario {spec.scenario!r} has {spec.num_agents} agents {list(spec.agents)}; "
                "JunctionVectorEnv is single-agent: use junction_gym.JunctionParallelEnv"
            )
        self.junction_spec: EnvSpec = spec
        self.num_envs = self._transport.num_envs
        self.render_mode = render_mode
        self.metadata = {
            **type(self).metadata,
            "autoreset_mode": mode,
            "render_fps": render_fps(spec),
        }
        self.autoreset_mode = mode
        self.copy = copy
        self.single_observation_space = observation_space(spec)
        self.single_action_space = action_space_of(spec)
        self._continuous = spec.continuous
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._n_actions = spec.n_actions
        self._obs_len = spec.obs_len
        self._mask = offer_wait_when_finished(
            np.zeros((self.num_envs, spec.n_actions), dtype=np.int8)
        )
        self._seeded = False
        self._stepping = False  # a step_async awaits its step_wait
        # The actions of the step in flight and the masks they were chosen under (for
        # info["action"]).
        self._sent: NDArray[Any] = np.zeros(
            self.num_envs, dtype=np.float32 if self._continuous else np.int64
        )
        self._sent_mask = self._mask
        self._costs = all(sends_costs(c) for c in self._transport.clients)

    @property
    def client(self) -> Client:
        """The client of the one server (an env spread over several has :attr:`clients`)."""
        transport = self._transport
        if not isinstance(transport, OneServer):
            raise AttributeError(
                "a vector env over several servers has one client per server: see .clients"
            )
        return transport.client

    @property
    def clients(self) -> list[Client]:
        """One client per server, in block order (one for one server)."""
        return self._transport.clients

    @property
    def handle(self) -> int:
        """The one server's handle of every env (a span has one handle per server)."""
        transport = self._transport
        if not isinstance(transport, OneServer):
            raise AttributeError("a vector env over several servers has one handle per server")
        return transport.handle

    # ------------------------------------------------------------------------------------------

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        if self._stepping:
            raise AlreadyPendingCallError(
                "reset was called while a step is pending: call step_wait first", "step"
            )
        n = self.num_envs
        envs: list[int] | None = None
        if options is not None and "reset_mask" in options:
            envs = _reset_envs(options["reset_mask"], n)
        base: int | None = None
        seeds: list[int] | None = None
        if isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
            base = int(seed)
        elif seed is not None:
            given = list(seed)
            if len(given) != n:
                raise ValueError(f"a list of seeds needs num_envs={n} of them, got {len(given)}")
            seeds = [random_seed(self.np_random) if s is None else int(s) for s in given]
        elif not self._seeded:
            base = random_seed(self.np_random)
        if envs is not None:
            # Seeds of the reset envs only, as env i's seed (base + i, or the i-th of the list).
            if base is not None:
                seeds, base = [base + i for i in envs], None
            elif seeds is not None:
                seeds = [seeds[i] for i in envs]
        batch = self._transport.reset(
            seed=base, seeds=seeds, options=reset_overrides(options), envs=envs
        )
        if envs is None:
            self._seeded = True
        mask = self._masks(batch)
        info: dict[str, Any] = {"action_mask": mask, "_action_mask": np.ones(n, dtype=bool)}
        self._add_safe_accels(info, batch)
        reset = np.zeros(n, dtype=bool)
        seed_arr = np.zeros(n, dtype=np.uint64)
        for entry in batch.infos:
            if entry.get("reset"):
                i = entry["env"]
                reset[i] = True
                seed_arr[i] = entry.get("seed") or 0
        info["seed"], info["_seed"] = seed_arr, reset
        return self._observations(batch), info

    def step(self, actions: ArrayLike) -> StepResult:
        self.step_async(actions)
        return self.step_wait()

    def step_async(self, actions: ArrayLike) -> None:
        """Sends the step and returns at once; :meth:`step_wait` returns what :meth:`step` does.

        As ``gymnasium.vector.AsyncVectorEnv``'s: a trainer with two vector envs (on one server)
        works on one's batch while the server steps the other's.
        """
        if self._stepping:
            raise AlreadyPendingCallError(
                "step_async was called while a step is pending: call step_wait first", "step"
            )
        # A copy: the caller may refill its array before step_wait (info["action"] reads it).
        acts = np.array(actions, dtype=np.float32 if self._continuous else np.int64).reshape(-1)
        self._transport.step_async(acts)  # a wrong count is refused (bad_action) by the server
        self._stepping = True
        self._sent = acts
        self._sent_mask = self._mask

    def step_wait(self, timeout: Timeout = DEFAULT) -> StepResult:
        """The results of the step :meth:`step_async` sent (``timeout``: seconds; by default the
        client's)."""
        if not self._stepping:
            raise NoAsyncCallError("step_wait was called without a step_async", "step")
        self._stepping = False
        batch = self._transport.step_wait(timeout=timeout)
        n = self.num_envs
        obs = self._observations(batch)
        rewards = batch.reward.reshape(n).astype(np.float64)
        terminated = batch.terminated.reshape(n).copy()
        truncated = batch.truncated.reshape(n).copy()
        return obs, rewards, terminated, truncated, self._step_info(batch)

    def _observations(self, batch: Batch) -> NDArray[np.float32]:
        obs = batch.obs.reshape(self.num_envs, self._obs_len)
        return obs.copy() if self.copy else obs

    def _masks(self, batch: Batch) -> NDArray[np.int8]:
        raw = batch.mask.reshape(self.num_envs, self._n_actions).view(np.int8)
        self._mask = offer_wait_when_finished(raw)
        return self._mask

    def _step_info(self, batch: Batch) -> dict[str, Any]:
        n = self.num_envs
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        reset = np.zeros(n, dtype=bool)
        seeds = np.zeros(n, dtype=np.uint64)
        replaced = np.zeros(n, dtype=bool)
        finished: list[EnvInfoDict] = []
        for entry in batch.infos:
            i = entry["env"]
            if entry["reset"]:
                reset[i] = True
                seeds[i] = entry["seed"] or 0
            if not entry["agents"]:
                continue
            agent = entry["agents"][0]
            if agent["replaced"]:
                replaced[i] = True
            if agent["episode"] is not None:
                finished.append(entry)
        info: dict[str, Any] = {
            "action_mask": self._masks(batch),
            "_action_mask": np.ones(n, dtype=bool),
        }
        self._add_safe_accels(info, batch)
        done = np.zeros(n, dtype=bool)
        done[[e["env"] for e in finished]] = True
        # Keys only where some env has them (as SyncVectorEnv): an env that was reset did not
        # step, and under same-step autoreset a finished env's step info is its final_info.
        stepped = ~(reset | done) if same_step else ~reset
        executed: NDArray[Any] = (
            carried_out_continuous(self._sent, replaced)
            if self._continuous
            else executed_actions(self._sent, self._sent_mask, replaced)
        )
        costs = self._cost_columns(batch) if self._costs else {}
        if stepped.any():
            info["replaced"], info["_replaced"] = replaced & stepped, stepped
            info["action"], info["_action"] = np.where(stepped, executed, 0), stepped.copy()
            for key, column in costs.items():
                info[key], info[f"_{key}"] = np.where(stepped, column, 0.0), stepped.copy()
        if reset.any():
            info["seed"], info["_seed"] = seeds, reset
        if not finished:
            return info
        metrics, success = _episode_arrays(finished, n, done, self.junction_spec.cost_terms)
        if not same_step:
            info["episode_metrics"], info["_episode_metrics"] = metrics, done
            info["is_success"], info["_is_success"] = success, done.copy()
            return info
        final_obs = np.full(n, None, dtype=object)
        final_mask = np.zeros((n, self._n_actions), dtype=np.int8)
        for entry in finished:
            i = entry["env"]
            obs_i, mask_i = batch.final_obs(entry), batch.final_mask(entry)
            if obs_i is not None:
                final_obs[i] = obs_i[0].copy() if self.copy else obs_i[0]
            if mask_i is not None:
                final_mask[i] = mask_i[0]
        info["final_obs"], info["_final_obs"] = final_obs, done
        final: dict[str, Any] = {
            "action_mask": np.where(done[:, None], offer_wait_when_finished(final_mask), 0),
            "_action_mask": done.copy(),
            "replaced": replaced & done,
            "_replaced": done.copy(),
            "action": np.where(done, executed, 0),
            "_action": done.copy(),
        }
        # The finishing step's costs stay with the finished trial (never moved to the next).
        for key, column in costs.items():
            final[key], final[f"_{key}"] = np.where(done, column, 0.0), done.copy()
        final["episode_metrics"], final["_episode_metrics"] = metrics, done.copy()
        final["is_success"], final["_is_success"] = success, done.copy()
        info["final_info"] = final
        info["_final_info"] = done.copy()
        return info

    def _add_safe_accels(self, info: dict[str, Any], batch: Batch) -> None:
        """The continuous variant's ``safe_accels`` ``[num_envs, 15]`` (every env has it)."""
        if self._continuous:
            obs = batch.obs.reshape(self.num_envs, self._obs_len)
            info["safe_accels"] = self.junction_spec.safe_accels_of(obs).copy()
            info["_safe_accels"] = np.ones(self.num_envs, dtype=bool)

    def _cost_columns(self, batch: Batch) -> dict[str, NDArray[np.float64]]:
        """The step's ``cost`` and ``cost_<term>`` per env (float64, as a ``SyncVectorEnv``
        batches the single env's floats), by :func:`~junction_gym.env.cost_keys`."""
        n = self.num_envs
        out = {"cost": batch.cost.reshape(n).astype(np.float64)}
        per_term = batch.costs.reshape(n, -1)
        for k, term in enumerate(self.junction_spec.cost_terms):
            out[f"cost_{term}"] = per_term[:, k].astype(np.float64)
        return out

    def action_masks(self) -> NDArray[np.bool_]:
        """``[num_envs, n_actions]``: the actions the shield offers now (``True`` = offered)."""
        return self._mask.astype(bool)

    def render(self) -> tuple[NDArray[np.uint8], ...] | None:
        """Every env drawn by the server (``render_mode="rgb_array"``): one ``[height, width,
        3]`` uint8 frame per env, as :class:`gymnasium.vector.SyncVectorEnv` returns them."""
        if self.render_mode is None:
            return None
        width, height = self._render_size
        return tuple(
            self._transport.render(i, width=width, height=height) for i in range(self.num_envs)
        )

    def close_extras(self, **kwargs: Any) -> None:
        transport = getattr(self, "_transport", None)
        if transport is not None:
            transport.close()


def _mode_of(mode: AutoresetMode | str) -> AutoresetMode:
    return autoreset_mode(mode)


def _reset_envs(reset_mask: Any, n: int) -> list[int]:
    mask = np.asarray(reset_mask)
    if mask.dtype != np.bool_ or mask.shape != (n,):
        raise ValueError(
            f"options['reset_mask'] must be a bool array of shape ({n},), got "
            f"{mask.dtype} {mask.shape}"
        )
    if not mask.any():
        raise ValueError("options['reset_mask'] must have at least one True value")
    return np.flatnonzero(mask).tolist()


def _episode_arrays(
    finished: list[EnvInfoDict], n: int, done: NDArray[np.bool_], terms: tuple[str, ...]
) -> tuple[dict[str, Any], NDArray[np.bool_]]:
    """The finished trials' metrics as Gymnasium vector info (arrays with ``_key`` masks)."""
    where: list[int] = []
    episodes: list[EpisodeDict] = []
    for entry in finished:
        episode = entry["agents"][0]["episode"]
        if episode is not None:
            where.append(entry["env"])
            episodes.append(episode)
    outcomes = [ep["outcome"] for ep in episodes]
    metrics: dict[str, Any] = {}
    outcome = np.full(n, None, dtype=object)
    outcome[where] = outcomes
    metrics["outcome"], metrics["_outcome"] = outcome, done.copy()
    for key, dtype in _METRIC_DTYPES:
        arr = np.zeros(n, dtype=dtype)
        arr[where] = [ep[key] for ep in episodes]  # type: ignore[literal-required]
        metrics[key], metrics[f"_{key}"] = arr, done.copy()
    # Never went: -1 and NaN, as in the single env (the wire says nil).
    # (Zero for the envs without metrics, as Gymnasium's vector infos.)
    time_to_go = np.zeros(n, dtype=np.int64)
    delta_at_go = np.zeros(n, dtype=np.float64)
    time_to_go[where] = [
        NEVER_WENT if ep["time_to_go"] is None else ep["time_to_go"] for ep in episodes
    ]
    delta_at_go[where] = [
        np.nan if ep["delta_at_go"] is None else ep["delta_at_go"] for ep in episodes
    ]
    metrics["time_to_go"], metrics["_time_to_go"] = time_to_go, done.copy()
    metrics["delta_at_go"], metrics["_delta_at_go"] = delta_at_go, done.copy()
    if episodes and "cost" in episodes[0]:
        # The trial's cost totals, one key per term (as the single env's episode_metrics).
        total = np.zeros(n, dtype=np.float64)
        total[where] = [ep.get("cost", 0.0) for ep in episodes]
        metrics["cost"], metrics["_cost"] = total, done.copy()
        for k, term in enumerate(terms):
            per = np.zeros(n, dtype=np.float64)
            per[where] = [ep.get("costs", [0.0] * len(terms))[k] for ep in episodes]
            metrics[f"cost_{term}"], metrics[f"_cost_{term}"] = per, done.copy()
    success = np.zeros(n, dtype=bool)
    success[where] = [o == "success" for o in outcomes]
    return metrics, success
