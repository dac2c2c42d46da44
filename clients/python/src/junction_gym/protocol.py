"""The wire protocol's Python side: message framing and the typed views of the replies.

The Rust types in ``protocol/src/lib.rs`` are the definition (normative text: ``docs/protocol.md``).
Every message is one ZeroMQ frame holding a MessagePack map. Bulk arrays travel as MessagePack
``bin`` of little-endian values, one block per field for the whole batch; :class:`Batch` turns
them into numpy arrays with :func:`numpy.frombuffer` and ``reshape`` only (views on the reply's
bytes, read-only, no per-element conversion).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypedDict, cast

import msgpack
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "AUTORESET_MODES",
    "OVERRIDE_ALIASES",
    "PROTOCOL_VERSION",
    "AgentInfoDict",
    "AutoresetName",
    "Batch",
    "EnvInfoDict",
    "EnvSpec",
    "EpisodeDict",
    "HelloInfo",
    "Limits",
    "MakeInfo",
    "ObsField",
    "OverrideValue",
    "ScenarioInfo",
    "pack",
    "unpack",
]

PROTOCOL_VERSION = 1
"""The protocol version this client speaks (sent as ``v`` in every request)."""

AutoresetName = Literal["next-step", "same-step", "disabled"]
AUTORESET_MODES: tuple[AutoresetName, ...] = ("next-step", "same-step", "disabled")

OVERRIDE_ALIASES: Mapping[str, str] = {
    "density": "traffic.density",
    "reward": "reward.kind",
    "z": "reward.margin.timeout",
    "margin": "shield.extra_margin",
}
"""Short override names the server accepts beside the dotted scenario keys."""

OverrideValue = bool | int | float | str | Sequence[Any]

_F32 = np.dtype("<f4")
_U8 = np.dtype(np.uint8)
_BOOL = np.dtype(np.bool_)


def pack(message: Mapping[str, Any]) -> bytes:
    """Encodes a request as one MessagePack map (``bytes`` values as ``bin``)."""
    return cast(bytes, msgpack.packb(message, use_bin_type=True))


def unpack(frame: bytes) -> dict[str, Any]:
    """Decodes a reply frame (a MessagePack map; ``bin`` fields become ``bytes``)."""
    reply = msgpack.unpackb(frame, raw=False, strict_map_key=False)
    if not isinstance(reply, dict):
        raise ValueError(f"reply is a MessagePack {type(reply).__name__}, not a map")
    return reply


# ----------------------------------------------------------------------------------------------
# hello, scenarios, make


@dataclass(frozen=True)
class Limits:
    max_message_bytes: int
    max_envs_per_handle: int
    max_envs_total: int
    max_handles_per_client: int


@dataclass(frozen=True)
class HelloInfo:
    """The server's answer to ``hello``."""

    protocol: int
    server: str
    limits: Limits
    threads: int
    costs: bool = False
    """The server sends the cost channel (``cost``/``costs`` in batch replies, costs in
    episodes, ``cost_terms`` in the spec); ``False`` from a server older than it."""

    @classmethod
    def from_reply(cls, reply: Mapping[str, Any]) -> HelloInfo:
        limits = reply["limits"]
        return cls(
            protocol=int(reply["protocol"]),
            server=str(reply["server"]),
            limits=Limits(
                max_message_bytes=int(limits["max_message_bytes"]),
                max_envs_per_handle=int(limits["max_envs_per_handle"]),
                max_envs_total=int(limits["max_envs_total"]),
                max_handles_per_client=int(limits["max_handles_per_client"]),
            ),
            threads=int(reply["threads"]),
            costs=bool(reply.get("costs", False)),
        )


@dataclass(frozen=True)
class ScenarioInfo:
    name: str
    description: str
    agents: tuple[str, ...]


@dataclass(frozen=True)
class ObsField:
    """One named block of an agent's flat float32 observation."""

    name: str
    offset: int
    shape: tuple[int, ...]
    labels: tuple[str, ...]
    low: float
    high: float

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def slice(self) -> slice:
        """Where this field lies in the flat observation."""
        return slice(self.offset, self.offset + self.size)


@dataclass(frozen=True)
class EnvSpec:
    """What an agent sees and does, as the server declares it in the ``make`` reply."""

    scenario: str
    agents: tuple[str, ...]
    obs_len: int
    obs_fields: tuple[ObsField, ...]
    n_actions: int
    go_accels: tuple[float, ...]
    lanes: tuple[str, ...]
    bins: int
    decision_steps: int
    dt: float
    cost_terms: tuple[str, ...] = ()
    """The safety cost terms, in the order of a batch's ``costs`` axis (docs/environment.md,
    "Costs"); empty from a server older than the cost channel."""
    action: str = "discrete"
    """The action space: ``"discrete"`` (``Discrete(n_actions)``, the default) or
    ``"continuous"`` (``Box(-1, 1, (1,), float32)``, sent as float32); ``"discrete"`` from a
    server older than the continuous variant."""
    max_accel: float | None = None
    """The continuous variant's largest acceleration, m/s² (a > 0 asks for a go at
    a × max_accel); ``None`` in the discrete variant."""
    safe_accels: tuple[float, ...] = ()
    """The continuous variant's grid of accelerations, m/s², on which the observation's
    ``safe_accels`` block gives the shield's verdict (1 = a go at it is safe now)."""

    @classmethod
    def from_reply(cls, spec: Mapping[str, Any]) -> EnvSpec:
        return cls(
            scenario=str(spec["scenario"]),
            agents=tuple(str(a) for a in spec["agents"]),
            obs_len=int(spec["obs_len"]),
            obs_fields=tuple(
                ObsField(
                    name=str(f["name"]),
                    offset=int(f["offset"]),
                    shape=tuple(int(s) for s in f["shape"]),
                    labels=tuple(str(label) for label in f["labels"]),
                    low=float(f["low"]),
                    high=float(f["high"]),
                )
                for f in spec["obs_fields"]
            ),
            n_actions=int(spec["n_actions"]),
            go_accels=tuple(float(a) for a in spec["go_accels"]),
            lanes=tuple(str(lane) for lane in spec["lanes"]),
            bins=int(spec["bins"]),
            decision_steps=int(spec["decision_steps"]),
            dt=float(spec["dt"]),
            cost_terms=tuple(str(t) for t in spec.get("cost_terms", ())),
            action=str(spec.get("action", "discrete")),
            max_accel=None if spec.get("max_accel") is None else float(spec["max_accel"]),
            safe_accels=tuple(float(a) for a in spec.get("safe_accels", ())),
        )

    @property
    def continuous(self) -> bool:
        """The action space is the continuous variant's ``Box(-1, 1, (1,), float32)``."""
        return self.action == "continuous"

    def safe_accels_of(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        """The ``safe_accels`` block of observations ``obs`` (``[..., obs_len]``): the
        shield's verdict on :attr:`safe_accels` (1 = safe now; 0 once the agent has gone)."""
        field = next(f for f in self.obs_fields if f.name == "safe_accels")
        return obs[..., field.slice()]

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def obs_bounds(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Per-element ``(low, high)`` of the flat observation, from the fields' bounds."""
        low = np.zeros(self.obs_len, dtype=np.float32)
        high = np.zeros(self.obs_len, dtype=np.float32)
        covered = np.zeros(self.obs_len, dtype=bool)
        for field in self.obs_fields:
            where = field.slice()
            low[where] = field.low
            high[where] = field.high
            covered[where] = True
        if not covered.all():
            missing = np.flatnonzero(~covered)
            raise ValueError(
                f"the server's obs_fields leave elements {missing[:8].tolist()} of the "
                f"{self.obs_len}-long observation undeclared"
            )
        return low, high

    def field(self, name: str) -> ObsField:
        for f in self.obs_fields:
            if f.name == name:
                return f
        raise KeyError(
            f"no observation field {name!r} (fields: {[f.name for f in self.obs_fields]})"
        )


@dataclass(frozen=True)
class MakeInfo:
    """A handle the server made: ``num_envs`` copies of one scenario, all with ``spec``."""

    handle: int
    num_envs: int
    autoreset: AutoresetName
    spec: EnvSpec

    @classmethod
    def from_reply(cls, reply: Mapping[str, Any]) -> MakeInfo:
        autoreset = str(reply["autoreset"])
        if autoreset not in AUTORESET_MODES:
            raise ValueError(f"the server reported an unknown autoreset mode {autoreset!r}")
        return cls(
            handle=int(reply["handle"]),
            num_envs=int(reply["num_envs"]),
            autoreset=autoreset,
            spec=EnvSpec.from_reply(reply["spec"]),
        )


# ----------------------------------------------------------------------------------------------
# reset and step


class _EpisodeFields(TypedDict):
    outcome: str
    min_distance: float
    braking_steps: int
    ego_braking_steps: int
    decision_steps: int
    time_to_go: int | None
    delta_at_go: float | None
    episode_return: float
    env_steps: int


class EpisodeDict(_EpisodeFields, total=False):
    """A finished trial: ``outcome`` is ``"success"``, ``"collision"`` or ``"timeout"``.

    ``cost`` and ``costs`` (per term, in ``EnvSpec.cost_terms`` order) come from a server with
    the cost channel only."""

    cost: float
    costs: list[float]


class AgentInfoDict(TypedDict):
    replaced: bool
    episode: EpisodeDict | None


class EnvInfoDict(TypedDict):
    """Per-env information of a batch reply (only envs with something to report are listed)."""

    env: int
    agents: list[AgentInfoDict]
    reset: bool
    seed: int | None
    final_obs: bytes | None
    final_mask: bytes | None


@dataclass(frozen=True)
class Batch:
    """A ``reset`` or ``step`` reply: the whole batch as numpy views on the reply's bytes.

    Shapes: ``obs`` ``[num_envs, num_agents, obs_len]`` float32; ``mask``
    ``[num_envs, num_agents, n_actions]`` uint8 (1 = offered by the shield); ``reward``
    ``[num_envs, num_agents]`` float32; ``terminated``, ``truncated``, ``active``
    ``[num_envs, num_agents]`` bool; ``cost`` ``[num_envs, num_agents]`` and ``costs``
    ``[num_envs, num_agents, num_terms]`` float32 (the step's safety cost, in total and per
    ``EnvSpec.cost_terms`` term; zeros, with no terms, from a server older than the cost
    channel). The arrays are read-only (they share the reply's memory). ``infos`` are the
    reply's raw per-env entries (:class:`EnvInfoDict`).
    """

    handle: int
    num_envs: int
    num_agents: int
    obs: NDArray[np.float32]
    mask: NDArray[np.uint8]
    reward: NDArray[np.float32]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    active: NDArray[np.bool_]
    cost: NDArray[np.float32]
    costs: NDArray[np.float32]
    infos: list[EnvInfoDict]

    @classmethod
    def from_reply(cls, reply: Mapping[str, Any]) -> Batch:
        # The per-step path, kept lean: every array is one ``np.ndarray`` over the reply's bytes
        # (no copy), made only after every length has been checked against its shape.
        e, a = int(reply["num_envs"]), int(reply["num_agents"])
        obs_shape = tuple(map(int, reply["obs_shape"]))
        mask_shape = tuple(map(int, reply["mask_shape"]))
        obs, mask, reward = reply["obs"], reply["mask"], reply["reward"]
        terminated, truncated, active = reply["terminated"], reply["truncated"], reply["active"]
        flat = e * a
        if (
            len(obs_shape) != 3
            or len(mask_shape) != 3
            or type(obs) is not bytes
            or len(obs) != 4 * obs_shape[0] * obs_shape[1] * obs_shape[2]
            or type(mask) is not bytes
            or len(mask) != mask_shape[0] * mask_shape[1] * mask_shape[2]
            or type(reward) is not bytes
            or len(reward) != 4 * flat
            or type(terminated) is not bytes
            or len(terminated) != flat
            or type(truncated) is not bytes
            or len(truncated) != flat
            or type(active) is not bytes
            or len(active) != flat
            or min(obs_shape + mask_shape + (e, a)) < 0
        ):
            return cls._checked(reply, e, a, obs_shape, mask_shape)
        cost, costs = _cost_arrays(reply, e, a)
        batch = _new(cls)
        # A frozen dataclass: its fields are set once, here, as its generated __init__ would.
        batch.__dict__.update(
            handle=int(reply["handle"]),
            num_envs=e,
            num_agents=a,
            obs=_ndarray(obs_shape, _F32, obs),
            mask=_ndarray(mask_shape, _U8, mask),
            reward=_ndarray((e, a), _F32, reward),
            terminated=_ndarray((e, a), _BOOL, terminated),
            truncated=_ndarray((e, a), _BOOL, truncated),
            active=_ndarray((e, a), _BOOL, active),
            cost=cost,
            costs=costs,
            infos=reply["infos"],
        )
        return batch

    @classmethod
    def _checked(
        cls,
        reply: Mapping[str, Any],
        e: int,
        a: int,
        obs_shape: tuple[int, ...],
        mask_shape: tuple[int, ...],
    ) -> Batch:
        """:meth:`from_reply` for anything unusual: each field checked, the first bad one named."""
        cost, costs = _cost_arrays(reply, e, a)
        return cls(
            handle=int(reply["handle"]),
            num_envs=e,
            num_agents=a,
            obs=_view(reply["obs"], _F32, obs_shape, "obs"),
            mask=_view(reply["mask"], _U8, mask_shape, "mask"),
            reward=_view(reply["reward"], _F32, (e, a), "reward"),
            terminated=_view(reply["terminated"], _BOOL, (e, a), "terminated"),
            truncated=_view(reply["truncated"], _BOOL, (e, a), "truncated"),
            active=_view(reply["active"], _BOOL, (e, a), "active"),
            cost=cost,
            costs=costs,
            infos=reply["infos"],
        )

    def final_obs(self, info: EnvInfoDict) -> NDArray[np.float32] | None:
        """Same-step autoreset: the observation ``[num_agents, obs_len]`` it ended on."""
        raw = info.get("final_obs")
        if raw is None:
            return None
        return _view(raw, _F32, (self.num_agents, self.obs.shape[2]), "final_obs")

    def final_mask(self, info: EnvInfoDict) -> NDArray[np.uint8] | None:
        """Same-step autoreset: the mask ``[num_agents, n_actions]`` ``info``'s env ended on."""
        raw = info.get("final_mask")
        if raw is None:
            return None
        return _view(raw, _U8, (self.num_agents, self.mask.shape[2]), "final_mask")


_new = object.__new__


def _cost_arrays(
    reply: Mapping[str, Any], e: int, a: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``cost`` ``[e, a]`` and ``costs`` ``[e, a, terms]`` of a batch reply, each length checked
    (zeros and no terms when the server sends no cost channel)."""
    raw = reply.get("cost")
    if raw is None:
        return np.zeros((e, a), dtype=_F32), np.zeros((e, a, 0), dtype=_F32)
    shape = tuple(map(int, reply["costs_shape"]))
    if len(shape) != 3 or shape[:2] != (e, a):
        raise ValueError(f"reply field 'costs_shape' is {list(shape)}, not [{e}, {a}, terms]")
    return _view(raw, _F32, (e, a), "cost"), _view(reply["costs"], _F32, shape, "costs")


_ndarray = np.ndarray  # np.ndarray(shape, dtype, raw): np.frombuffer(raw, dtype).reshape(shape)


def _view(raw: bytes, dtype: np.dtype[Any], shape: tuple[int, ...], name: str) -> NDArray[Any]:
    count = math.prod(shape)
    if len(raw) != count * dtype.itemsize:
        raise ValueError(
            f"reply field {name!r} holds {len(raw)} bytes, but shape {list(shape)} of "
            f"{dtype} needs {count * dtype.itemsize}"
        )
    return np.frombuffer(raw, dtype=dtype).reshape(shape)
