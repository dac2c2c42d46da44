"""Gymnasium ids of the junction scenarios.

``import junction_gym`` registers them (Gymnasium 1.x has no plugin loading, so the package must
be imported; ``gymnasium.register_envs(junction_gym)`` says so to linters). Without an import,
Gymnasium's module prefix does it: ``gymnasium.make("junction_gym:junction/TJunctionLeft-v0")``.

Every id takes the keyword arguments of :class:`~junction_gym.JunctionEnv` (``density``,
``reward``, ``z``, ``margin``, ``overrides``, ``endpoint``, ...) and has a vector entry point,
:class:`~junction_gym.JunctionVectorEnv`, for ``gymnasium.make_vec`` (which also takes
``autoreset_mode``).
"""

from __future__ import annotations

import gymnasium

__all__ = ["GENERIC_ID", "GYMNASIUM_IDS", "register_envs"]

GYMNASIUM_IDS: dict[str, str] = {
    "junction/TJunctionLeft-v0": "t-junction-left",
    "junction/TJunctionRight-v0": "t-junction-right",
}
"""Single-agent built-in scenarios by Gymnasium id (the multi-ego ones are PettingZoo's)."""

GENERIC_ID = "junction/Junction-v0"
"""Any single-agent scenario: ``gymnasium.make(GENERIC_ID, scenario=... or toml=...)``."""

_ENTRY_POINT = "junction_gym.env:JunctionEnv"
_VECTOR_ENTRY_POINT = "junction_gym.vector:JunctionVectorEnv"


def register_envs() -> None:
    """Registers the ids with Gymnasium (idempotent)."""
    for env_id, scenario in GYMNASIUM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=_ENTRY_POINT,
                vector_entry_point=_VECTOR_ENTRY_POINT,
                kwargs={"scenario": scenario},
                nondeterministic=False,
            )
    if GENERIC_ID not in gymnasium.registry:
        gymnasium.register(
            id=GENERIC_ID,
            entry_point=_ENTRY_POINT,
            vector_entry_point=_VECTOR_ENTRY_POINT,
            nondeterministic=False,
        )
