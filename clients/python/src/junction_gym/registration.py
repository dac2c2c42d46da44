"""Gymnasium ids of the junction scenarios.

``import junction_gym`` registers them (Gymnasium 1.x has no plugin loading, so the package must
be imported; ``gymnasium.register_envs(junction_gym)`` says so to linters). Without an import,
Gymnasium's module prefix does it: ``gymnasium.make("junction_gym:junction/TJunctionLeft-v0")``.

Every id takes the keyword arguments of :class:`~junction_gym.JunctionEnv` (``density``,
``reward``, ``z``, ``margin``, ``overrides``, ``endpoint``, ...) and has a vector entry point,
:class:`~junction_gym.JunctionVectorEnv`, for ``gymnasium.make_vec`` (which also takes
``autoreset_mode``). A named id fixes its scenario: ``scenario=`` or ``toml=`` given to it raise
``ValueError`` (they go to :data:`GENERIC_ID`). The multi-ego ids are registered too, so that
``gymnasium.make`` of one says where it lives (PettingZoo's :func:`~junction_gym.parallel_env`)
instead of Gymnasium's "Did you mean ...?".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium

from junction_gym.env import JunctionEnv
from junction_gym.vector import JunctionVectorEnv

__all__ = ["GENERIC_ID", "GYMNASIUM_IDS", "PETTINGZOO_ONLY_IDS", "register_envs"]

GYMNASIUM_IDS: dict[str, str] = {
    "junction/TJunctionLeft-v0": "t-junction-left",
    "junction/TJunctionRight-v0": "t-junction-right",
}
"""Single-agent built-in scenarios by Gymnasium id (the multi-ego ones are PettingZoo's)."""

PETTINGZOO_ONLY_IDS: dict[str, str] = {
    "junction/TJunctionTwoEgos-v0": "t-junction-two-egos",
    "junction/FourWayTwoEgos-v0": "four-way-two-egos",
}
"""The multi-ego built-in scenarios: registered only to point ``gymnasium.make`` at PettingZoo
(``junction_gym.parallel_env(id)``, :data:`junction_gym.parallel.PARALLEL_IDS`)."""

GENERIC_ID = "junction/Junction-v0"
"""Any single-agent scenario: ``gymnasium.make(GENERIC_ID, scenario=... or toml=...)``."""


@dataclass(frozen=True)
class NamedEntryPoint:
    """The entry point of a named id: its scenario, fixed (``scenario=``/``toml=`` refused).

    Gymnasium merges the caller's keyword arguments over the registered ones, so a plain
    ``kwargs={"scenario": ...}`` would let ``scenario=`` silently run another scenario under
    the id's name.
    """

    env_id: str
    scenario: str
    vector: bool

    @property
    def metadata(self) -> dict[str, Any]:
        """The class's metadata (Gymnasium's ``make`` reads the render modes from it)."""
        return (JunctionVectorEnv if self.vector else JunctionEnv).metadata

    def __call__(self, **kwargs: Any) -> JunctionEnv | JunctionVectorEnv:
        given = kwargs.pop("scenario", None)  # None (a forwarded default): the id's own
        if kwargs.get("toml") is not None or given not in (None, self.scenario):
            what = "toml=..." if kwargs.get("toml") is not None else f"scenario={given!r}"
            raise ValueError(
                f"{self.env_id} is the {self.scenario!r} scenario and takes no {what}: give "
                f"it to {GENERIC_ID} (gymnasium.make({GENERIC_ID!r}, {what})) or to the "
                "classes; a TOML may `extends` a built-in scenario"
            )
        if self.vector:
            return JunctionVectorEnv(scenario=self.scenario, **kwargs)
        return JunctionEnv(scenario=self.scenario, **kwargs)

    def __repr__(self) -> str:
        kind = "JunctionVectorEnv" if self.vector else "JunctionEnv"
        return f"junction_gym.{kind}(scenario={self.scenario!r})"


@dataclass(frozen=True)
class PettingZooOnly:
    """The entry point of a multi-ego id: a ``ValueError`` that names the PettingZoo env."""

    env_id: str
    scenario: str

    def __call__(self, **kwargs: Any) -> Any:
        raise ValueError(
            f"{self.env_id} ({self.scenario!r}) has two egos, so it is a PettingZoo env only, "
            f"not a Gymnasium one: junction_gym.parallel_env({self.env_id!r}) or "
            f"junction_gym.JunctionParallelEnv({self.scenario!r}) (the pettingzoo extra: "
            "pip install 'junction-gym[pettingzoo]'); the single-agent ids are "
            f"{sorted(GYMNASIUM_IDS)} and {GENERIC_ID}"
        )


def _attr(env_id: str, vector: bool) -> str:
    """The module attribute holding an id's entry point: ``junction/TJunctionLeft-v0`` ->
    ``TJunctionLeft_v0`` (``..._vector`` for ``make_vec``)."""
    name = env_id.split("/")[-1].replace("-", "_")
    return f"{name}_vector" if vector else name


_ENTRY_POINTS: dict[str, NamedEntryPoint | PettingZooOnly] = {
    **{
        _attr(env_id, vector): NamedEntryPoint(env_id, scenario, vector=vector)
        for env_id, scenario in GYMNASIUM_IDS.items()
        for vector in (False, True)
    },
    **{
        _attr(env_id, False): PettingZooOnly(env_id, s) for env_id, s in PETTINGZOO_ONLY_IDS.items()
    },
}
"""The named ids' entry points by attribute name. Registered as ``"module:attribute"`` strings,
not as the objects, so that ``EnvSpec.to_json``/``from_json`` (Minari stores it with a dataset)
gives back a spec that makes the same env."""


def __getattr__(name: str) -> NamedEntryPoint | PettingZooOnly:
    # Gymnasium's load_env_creator resolves "junction_gym.registration:<name>" with getattr.
    try:
        return _ENTRY_POINTS[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def _entry(env_id: str, vector: bool) -> str:
    return f"{__name__}:{_attr(env_id, vector)}"


def register_envs() -> None:
    """Registers the ids with Gymnasium (idempotent)."""
    for env_id, scenario in GYMNASIUM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=_entry(env_id, False),
                vector_entry_point=_entry(env_id, True),
                kwargs={"scenario": scenario},
                nondeterministic=False,
            )
    for env_id in PETTINGZOO_ONLY_IDS:
        if env_id not in gymnasium.registry:
            refuse = _entry(env_id, False)
            gymnasium.register(id=env_id, entry_point=refuse, vector_entry_point=refuse)
    if GENERIC_ID not in gymnasium.registry:
        gymnasium.register(
            id=GENERIC_ID,
            entry_point="junction_gym.env:JunctionEnv",
            vector_entry_point="junction_gym.vector:JunctionVectorEnv",
            nondeterministic=False,
        )
