"""Python clients for the junction intersection simulator server (``junction serve``).

* :class:`JunctionEnv` — a single-agent :class:`gymnasium.Env`; registered as
  ``junction/TJunctionLeft-v0``, ``junction/TJunctionRight-v0`` and ``junction/Junction-v0``
  when this package is imported.
* :class:`JunctionVectorEnv` — a :class:`gymnasium.vector.VectorEnv` of many envs on one
  server handle (also ``gymnasium.make_vec``).
* :class:`JunctionParallelEnv` — a PettingZoo ``ParallelEnv`` for the multi-ego scenarios
  (needs the ``pettingzoo`` extra).
* :class:`RecordEpisode` — records an episode's actions for ``junction replay``
  (docs/recording.md).
* :mod:`junction_gym.safety` — Safety-Gymnasium's ``(obs, reward, cost, terminated,
  truncated, info)`` step over these envs (``safety.make``, ``safety.make_vec``); every env's
  step ``info`` carries the safety ``cost`` and ``cost_<term>`` too.
* :class:`Server` — launches ``junction serve``; :class:`Client` — the protocol, one request
  at a time.

Every env takes ``endpoint=`` (a running server) or ``server=``; without either, it starts a
server of its own (shared by the envs of the process) from the ``junction`` binary that
:func:`find_binary` finds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from junction_gym.binary import BinaryNotFoundError, find_binary
from junction_gym.client import Client
from junction_gym.env import NEVER_WENT, JunctionEnv
from junction_gym.errors import (
    ERROR_CODES,
    JunctionError,
    RequestTimeout,
    ServerGone,
    ServerStartError,
)
from junction_gym.protocol import PROTOCOL_VERSION, Batch, EnvSpec, HelloInfo, MakeInfo, ObsField
from junction_gym.recording import RecordEpisode, ReplayMismatch
from junction_gym.registration import GENERIC_ID, GYMNASIUM_IDS, register_envs
from junction_gym.server import Server
from junction_gym.vector import JunctionVectorEnv

if TYPE_CHECKING:
    from junction_gym.parallel import PARALLEL_IDS, JunctionParallelEnv, parallel_env

__version__ = "0.1.0"

__all__ = [
    "ERROR_CODES",
    "GENERIC_ID",
    "GYMNASIUM_IDS",
    "PARALLEL_IDS",
    "PROTOCOL_VERSION",
    "Batch",
    "BinaryNotFoundError",
    "Client",
    "EnvSpec",
    "HelloInfo",
    "JunctionEnv",
    "JunctionError",
    "JunctionParallelEnv",
    "JunctionVectorEnv",
    "NEVER_WENT",
    "MakeInfo",
    "ObsField",
    "RecordEpisode",
    "ReplayMismatch",
    "RequestTimeout",
    "Server",
    "ServerGone",
    "ServerStartError",
    "__version__",
    "find_binary",
    "parallel_env",
    "register_envs",
]

_PARALLEL = ("PARALLEL_IDS", "JunctionParallelEnv", "parallel_env")


def __getattr__(name: str) -> Any:
    # The PettingZoo env is imported on first use: pettingzoo is an optional extra.
    if name in _PARALLEL:
        from junction_gym import parallel

        return getattr(parallel, name)
    raise AttributeError(f"module 'junction_gym' has no attribute {name!r}")


register_envs()
