"""``JunctionEnv``: one single-agent junction env as a :class:`gymnasium.Env`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, SupportsInt

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from junction_gym._connection import (
    Connection,
    CurveKeys,
    ScenarioArg,
    ScenarioSource,
    reset_overrides,
    scenario_overrides,
)
from junction_gym.client import DEFAULT_TIMEOUT, Client
from junction_gym.errors import JunctionError
from junction_gym.protocol import Batch, EnvSpec, EpisodeDict, OverrideValue
from junction_gym.server import Server

__all__ = [
    "ACTION_SPACES",
    "NEVER_WENT",
    "RENDER_MODES",
    "action_space_of",
    "action_space_overrides",
    "JunctionEnv",
    "check_render_mode",
    "cost_info",
    "cost_keys",
    "episode_info",
    "executed_actions",
    "frame_size",
    "observation_space",
    "offer_wait_when_finished",
    "random_seed",
    "carried_out_continuous",
    "render_fps",
    "sends_costs",
    "single_env_error",
]

_SEED_BOUND = 2**63


def observation_space(spec: EnvSpec) -> spaces.Box:
    """``Box(low, high, (obs_len,), float32)``, the bounds taken from ``spec.obs_fields``."""
    low, high = spec.obs_bounds()
    return spaces.Box(low=low, high=high, shape=(spec.obs_len,), dtype=np.float32)


ACTION_SPACES: tuple[str, ...] = ("discrete", "continuous")
"""The values of the envs' ``action_space=`` argument (the scenario's ``env.action``)."""


def action_space_overrides(
    action_space: str | None, overrides: dict[str, OverrideValue]
) -> dict[str, OverrideValue]:
    """``overrides`` with ``env.action`` set for ``action_space=`` (``None``: the scenario's
    own, nothing added)."""
    if action_space is None:
        return overrides
    if action_space not in ACTION_SPACES:
        raise ValueError(
            f"action_space must be 'discrete' (Discrete(n): wait or a go profile) or "
            f"'continuous' (Box(-1, 1, (1,), float32)), not {action_space!r}"
        )
    given = overrides.get("env.action")
    if given is not None and given != action_space:
        raise ValueError(
            f"action_space={action_space!r} and overrides['env.action']={given!r} disagree; "
            "give one"
        )
    return {**overrides, "env.action": action_space}


def action_space_of(spec: EnvSpec) -> spaces.Discrete | spaces.Box:
    """One agent's action space: ``Discrete(n_actions)``, or the continuous variant's
    ``Box(-1, 1, (1,), float32)`` (a ≤ 0 waits, a > 0 asks for a go at a × max_accel)."""
    if spec.continuous:
        return spaces.Box(low=-1.0, high=1.0, shape=(1,), dtype=np.float32)
    return spaces.Discrete(spec.n_actions)


def carried_out_continuous(
    sent: NDArray[np.float32], replaced: NDArray[np.bool_]
) -> NDArray[np.float32]:
    """The continuous actions the env carried out: the sent value, or 0 (wait) where the shield
    replaced it (a committed agent's action is ignored: it drives on with its go)."""
    return np.where(replaced, np.float32(0.0), np.asarray(sent, dtype=np.float32)).astype(
        np.float32
    )


def random_seed(rng: np.random.Generator) -> int:
    """A seed for the server drawn from ``rng`` (for a first reset that was given none)."""
    return int(rng.integers(0, _SEED_BOUND))


NEVER_WENT: int = -1
"""``episode_metrics["time_to_go"]`` of a trial that never went (its ``delta_at_go`` is NaN).

The wire says nil for both; the Python envs use -1 and NaN so that every env's metrics have
the same types, which Gymnasium's vector envs need to batch them."""


def cost_keys(terms: tuple[str, ...]) -> tuple[str, ...]:
    """The info keys of a step's safety cost: ``cost``, then ``cost_<term>`` per term in order
    (Safety-Gymnasium's naming; the terms are ``EnvSpec.cost_terms``)."""
    return ("cost", *(f"cost_{t}" for t in terms))


def cost_info(
    info: dict[str, Any], terms: tuple[str, ...], cost: np.floating[Any], costs: NDArray[Any]
) -> None:
    """Adds a step's cost (``cost``, one agent's) and its terms (``costs``, per term) to
    ``info`` as floats under :func:`cost_keys`."""
    info["cost"] = float(cost)
    for term, value in zip(terms, costs.tolist(), strict=True):
        info[f"cost_{term}"] = value


def episode_info(
    info: dict[str, Any], episode: EpisodeDict | None, terms: tuple[str, ...] = ()
) -> None:
    """Adds a finished trial's metrics to a step's ``info``, as ``episode_metrics``/``is_success``.

    The trial's cost totals are ``cost`` and ``cost_<term>`` (the wire's ``costs`` list, one key
    per term, so that vector infos batch them). (``info["episode"]`` is left to
    ``RecordEpisodeStatistics`` and SB3's ``Monitor``.)
    """
    if episode is None:
        return
    metrics: dict[str, Any] = dict(episode)
    if metrics["time_to_go"] is None:
        metrics["time_to_go"] = NEVER_WENT
    if metrics["delta_at_go"] is None:
        metrics["delta_at_go"] = float("nan")
    totals = metrics.pop("costs", None)
    if "cost" in metrics:
        metrics["cost"] = float(metrics["cost"])
        for term, value in zip(terms, totals or [0.0] * len(terms), strict=True):
            metrics[f"cost_{term}"] = float(value)
    info["episode_metrics"] = metrics
    info["is_success"] = episode["outcome"] == "success"


def offer_wait_when_finished(mask: NDArray[Any]) -> NDArray[np.int8]:
    """``mask`` (``[..., n_actions]``, 1 = offered) with wait offered where nothing is.

    The server's mask of a finished agent is all 0 (docs/environment.md); the Python envs
    offer wait there instead, so that a masked sampler or a masked policy always has an action
    to choose (the env ignores it). A live agent's mask is never empty: a waiting agent is
    always offered wait and a committed one its go. Returns ``mask`` itself (as int8) when no
    row is empty, else a copy.
    """
    mask = mask.view(np.int8) if mask.dtype == np.uint8 else mask.astype(np.int8, copy=False)
    empty = ~mask.any(axis=-1)
    if not np.any(empty):
        return mask
    fixed = mask.copy()
    fixed[..., 0] |= empty.astype(np.int8)
    return fixed


def executed_actions(
    actions: NDArray[np.integer[Any]], mask: NDArray[np.int8], replaced: NDArray[np.bool_]
) -> NDArray[np.int64]:
    """The actions the env carried out, given those sent, the masks they were chosen under and
    the step's ``replaced`` flags (all ``[...]`` alike; masks ``[..., n_actions]``).

    A replaced action became wait (0); a committed agent (wait not offered, only its go is)
    carries on with its go whatever it was sent; otherwise the action sent was carried out.
    """
    sent = np.asarray(actions, dtype=np.int64)
    committed = mask[..., 0] == 0
    carried = np.where(committed, np.argmax(mask, axis=-1), sent)
    return np.where(replaced, 0, carried).astype(np.int64)


def sends_costs(client: Client) -> bool:
    """Whether the server sends the cost channel (its ``hello``)."""
    return client.info is not None and client.info.costs


RENDER_MODES: tuple[str, ...] = ("rgb_array",)
"""The render modes the envs support: frames drawn by the server (``render`` command)."""


def check_render_mode(render_mode: str | None) -> None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(
            f"render_mode={render_mode!r} is not supported: use None or 'rgb_array' (a "
            "[height, width, 3] uint8 frame drawn by the server)"
        )


def render_fps(spec: EnvSpec) -> int:
    """Frames per second of real time: one frame per simulation step (1 / dt; 5 at 0.2 s)."""
    return max(1, round(1.0 / spec.dt))


def frame_size(size: tuple[int, int] | None) -> tuple[int | None, int | None]:
    """``(width, height)`` of the frames to ask for; ``None``: the server's 600 × 400."""
    if size is None:
        return None, None
    width, height = (int(v) for v in size)
    if width < 1 or height < 1:
        raise ValueError(f"render_size must be (width, height) in pixels, not {size!r}")
    return width, height


class JunctionEnv(gym.Env[NDArray[np.float32], Any]):
    """A single-agent junction scenario served by ``junction serve``.

    Observation: the agent's flat float32 vector (lane grid, then the ego features; see
    :attr:`junction_spec` ``.obs_fields``). Action: ``Discrete(n)``, 0 = wait, ``k`` = go with
    ``go_accels[k - 1]``. Every ``info`` holds ``action_mask`` (int8, 1 = offered by the safety
    shield; also :meth:`action_masks`, MaskablePPO's convention; once the trial is over it
    offers only wait, which is ignored); a step's ``info`` says whether the action was
    ``replaced`` by wait and which ``action`` was carried out, and its safety ``cost`` and
    ``cost_<term>`` (floats; docs/environment.md, "Costs"); the final step's carries
    ``episode_metrics`` (outcome, min_distance, braking_steps, decision_steps, time_to_go
    (-1: never went), delta_at_go (NaN: never went), episode_return, env_steps, cost and
    cost_<term>: the trial's totals) and ``is_success``. Episodes end in ``terminated`` (success,
    collision or timeout); ``truncated`` is always false. A go is fast-forwarded: the step that
    takes it returns the outcome (``overrides={"env.fast_forward": False}`` makes every step one
    simulation step instead, for smooth videos).

    Args:
        scenario: a built-in scenario name (default ``t-junction-left``), or the path of a
            scenario TOML file (a :class:`~pathlib.Path`, or a string ending in ``.toml`` or
            holding a ``/``), read here and sent as ``toml``.
        toml: an inline scenario in TOML instead (it may ``extends`` a built-in).
        density, reward, z, margin: the short overrides (``traffic.density``, ``reward.kind``
            ``"braking"``/``"margin"``, ``reward.margin.timeout``, ``shield.extra_margin``).
        overrides: more overrides, dotted scenario keys to values.
        endpoint: a running server's endpoint; ``server``: a :class:`Server` to use; neither:
            the process's shared launched server.
        token: the server's shared secret, if it needs one.
        curve: ``(server public key file, client secret key file)`` for a server run with
            CURVE (``junction serve --curve-secret ...``, docs/security.md); needs ``endpoint``.
        timeout: seconds a request may wait for its reply.
        render_mode: ``None`` or ``"rgb_array"``: :meth:`render` returns the server's top-down
            frame of the env, ``[height, width, 3]`` uint8 (``gymnasium.wrappers.RecordVideo``
            works with it; ``metadata["render_fps"]`` is 1 / dt).
        render_size: ``(width, height)`` of the frames (default 600 × 400).
        action_space: ``"continuous"``: the continuous variant (``env.action``,
            docs/environment.md): ``Box(-1, 1, (1,), float32)``, a ≤ 0 waits, a > 0 asks for a
            go at a × ``max_accel`` (1.5 m/s² by default), which the shield checks with that
            acceleration's own plan; an unsafe request is carried out as wait (``replaced``,
            an ``intervention`` cost) unless ``shield.mode = "off"``. The observation then ends
            with the shield's verdict on ``junction_spec.safe_accels`` (15 accelerations from
            max_accel/15 to max_accel), also ``info["safe_accels"]``; ``info["action"]`` is the
            value carried out (0.0 where replaced). ``"discrete"`` or ``None`` (default): the
            scenario's own (the built-ins are discrete).

    ``reset(options={"overrides": {...}})`` sets scenario overrides for the coming episodes
    (other option keys are ignored, as they may be meant for wrappers).
    """

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES), "render_fps": 5}
    observation_space: spaces.Box  # type: ignore[assignment]
    action_space: spaces.Discrete | spaces.Box  # type: ignore[assignment]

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
        self.render_mode = render_mode
        self._render_size = frame_size(render_size)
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
        if spec.num_agents != 1:
            self._conn.close()
            raise ValueError(
                f"scenario {spec.scenario!r} has {spec.num_agents} agents {list(spec.agents)}; "
                "JunctionEnv is single-agent: use junction_gym.JunctionParallelEnv (PettingZoo)"
            )
        self.junction_spec: EnvSpec = spec
        self.handle: int = made.handle
        self.metadata = {**type(self).metadata, "render_fps": render_fps(spec)}
        self.observation_space = observation_space(spec)
        self.action_space = action_space_of(spec)
        self._continuous = spec.continuous
        self._mask = offer_wait_when_finished(np.zeros(spec.n_actions, dtype=np.int8))
        self._seeded = False
        self._costs = sends_costs(self._conn.client)

    @property
    def client(self) -> Client:
        return self._conn.client

    @property
    def junction_source(self) -> ScenarioSource:
        """The scenario this env was made from (what a recording stores)."""
        source = self._conn.source
        assert source is not None, "made in __init__"
        return source

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            seed = random_seed(self.np_random)
        batch = self._conn.client.reset(self.handle, seed=seed, options=reset_overrides(options))
        self._seeded = True
        info: dict[str, Any] = {"action_mask": self._take_mask(batch)}
        if self._continuous:
            info["safe_accels"] = self.junction_spec.safe_accels_of(batch.obs[0, 0]).copy()
        for entry in batch.infos:
            seed_used = entry.get("seed")
            if seed_used is not None:
                # A u64 (a NumPy scalar, so that vector infos batch it as uint64).
                info["seed"] = np.uint64(seed_used)
        return batch.obs[0, 0].copy(), info

    def step(
        self, action: SupportsInt | ArrayLike
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if self._continuous:
            return self._step_continuous(action)
        sent = int(action)  # type: ignore[arg-type]
        offered = self._mask
        try:
            batch = self._conn.client.step(self.handle, [[sent]])
        except JunctionError as err:
            raise single_env_error(err, "JunctionEnv") from None
        info = self._step_info(batch)
        info["action"] = int(executed_actions(np.int64(sent), offered, np.bool_(info["replaced"])))
        return self._result(batch, info)

    def _step_continuous(
        self, action: ArrayLike
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        sent = np.asarray(action, dtype=np.float32).reshape(-1)
        if sent.size != 1:
            raise ValueError(
                f"action: the continuous variant takes one float in [-1, 1] (shape (1,)), got "
                f"shape {np.shape(action)}"
            )
        try:
            batch = self._conn.client.step(self.handle, sent.reshape(1, 1))
        except JunctionError as err:
            raise single_env_error(err, "JunctionEnv") from None
        info = self._step_info(batch)
        info["action"] = float(carried_out_continuous(sent[0], np.bool_(info["replaced"])))
        return self._result(batch, info)

    def _step_info(self, batch: Batch) -> dict[str, Any]:
        info: dict[str, Any] = {"action_mask": self._take_mask(batch), "replaced": False}
        if self._continuous:
            info["safe_accels"] = self.junction_spec.safe_accels_of(batch.obs[0, 0]).copy()
        terms = self.junction_spec.cost_terms
        if self._costs:
            cost_info(info, terms, batch.cost[0, 0], batch.costs[0, 0])
        for entry in batch.infos:
            for agent in entry["agents"][:1]:
                info["replaced"] = bool(agent["replaced"])
                episode_info(info, agent["episode"], terms)
        return info

    def _result(
        self, batch: Batch, info: dict[str, Any]
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        return (
            batch.obs[0, 0].copy(),
            float(batch.reward[0, 0]),
            bool(batch.terminated[0, 0]),
            bool(batch.truncated[0, 0]),
            info,
        )

    def _take_mask(self, batch: Batch) -> NDArray[np.int8]:
        self._mask = offer_wait_when_finished(batch.mask[0, 0].astype(np.int8))
        return self._mask.copy()

    def action_masks(self) -> NDArray[np.bool_]:
        """The actions the shield offers now (``True`` = offered), for MaskablePPO."""
        return self._mask.astype(bool)

    def render(self) -> NDArray[np.uint8] | None:
        """The env as it is now, drawn top-down by the server (``render_mode="rgb_array"``):
        ``[height, width, 3]`` uint8, a read-only view on the reply. ``None`` without a mode."""
        if self.render_mode is None:
            return None
        width, height = self._render_size
        return self._conn.client.render(self.handle, 0, width=width, height=height)

    def close(self) -> None:
        """Frees the server-side env and the socket (and the shared server, if last); idempotent."""
        conn = getattr(self, "_conn", None)
        if conn is not None:
            conn.close()
        super().close()


def single_env_error(err: JunctionError, cls: str) -> JunctionError:
    """A step's refusal in the words of a one-env class ``cls`` (the server speaks of a batch
    handle's env 0 and its autoreset mode, which such a user never chose)."""
    if err.code != "episode_over":
        return err
    if "has not been reset" in err.message:
        message = "the env has not been reset: call env.reset() before the first step"
    else:
        message = (
            "the episode is over (its last step ended it): call env.reset() to start the next "
            f"one (a {cls} does not reset itself; JunctionVectorEnv and gymnasium.make_vec "
            "autoreset)"
        )
    return JunctionError(err.code, message, err.cmd)
