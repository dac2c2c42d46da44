"""Episode recordings: the actions of a :class:`~junction_gym.JunctionEnv` episode, saved in the
file format of ``docs/recording.md`` so that ``junction replay FILE`` re-runs the episode and
checks that it is bit-identical.

A recording holds the scenario the env was made from (built-in name or TOML, and the
overrides), the episode seed, the reset options, and per step the action taken and a 64-bit
FNV-1a hash of what came back (observation, mask, reward, terminated, as the protocol sent
them). :class:`RecordEpisode` is a wrapper that does this as you play.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, SupportsFloat, SupportsInt

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from junction_gym._connection import reset_overrides
from junction_gym.client import plain_overrides

__all__ = [
    "FORMAT",
    "VERSION",
    "RecordEpisode",
    "ReplayMismatch",
    "fnv1a64",
    "load",
    "replay",
    "state_hash",
]

FORMAT = "junction-recording"
VERSION = 1

_FNV_OFFSET = 0xCBF29CE484222325
_FNV_PRIME = 0x100000001B3
_U64 = (1 << 64) - 1


def fnv1a64(data: bytes, h: int = _FNV_OFFSET) -> int:
    """FNV-1a, 64-bit, over ``data`` (continuing from ``h``)."""
    for byte in data:
        h = ((h ^ byte) * _FNV_PRIME) & _U64
    return h


def _wire_mask(info: dict[str, Any], terminated: bool) -> NDArray[np.int8]:
    """The mask as the server sent it: all 0 once the trial is over (the env's info offers
    wait there, docs/python.md)."""
    mask: NDArray[np.int8] = info["action_mask"]
    return np.zeros_like(mask) if terminated else mask


def state_hash(obs: ArrayLike, mask: ArrayLike, reward: ArrayLike, terminated: ArrayLike) -> str:
    """The hash of one step's outputs for every agent, as 16 hex digits.

    FNV-1a 64 over: observations (float32 LE, agent-major), masks (uint8), rewards (float32
    LE), terminated flags (uint8) — the bytes of a batch reply for one env (docs/recording.md).
    """
    h = fnv1a64(np.ascontiguousarray(obs, dtype="<f4").tobytes())
    h = fnv1a64(np.ascontiguousarray(mask, dtype=np.uint8).tobytes(), h)
    h = fnv1a64(np.ascontiguousarray(reward, dtype="<f4").tobytes(), h)
    h = fnv1a64(np.ascontiguousarray(terminated, dtype=np.uint8).tobytes(), h)
    return f"{h:016x}"


class RecordEpisode(gym.Wrapper[NDArray[np.float32], np.int64, NDArray[np.float32], np.int64]):
    """Records each episode of a :class:`~junction_gym.JunctionEnv` for ``junction replay``.

    ``recording`` is the current (or last) episode as a dict in the file format; :meth:`save`
    writes it. With ``folder``, every episode that ends is saved there as
    ``episode-SEED.json``. Actions are recorded as given (the server replaces an action the
    shield does not offer by wait, and does so again on replay).

    A recording starts at a reset and replays from its seed alone, which holds for every
    episode with ``env.traffic = "fresh"`` (every built-in scenario); with ``"continue"`` an
    episode that followed another without a new seed depends on that one and will not replay.
    """

    def __init__(self, env: gym.Env[Any, Any], folder: str | os.PathLike[str] | None = None):
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "junction_source"):
            raise TypeError("RecordEpisode wraps a junction_gym.JunctionEnv")
        if base.junction_spec.continuous:
            raise TypeError(
                "RecordEpisode records discrete actions: the continuous variant "
                "(action_space='continuous') is not recorded"
            )
        self._base = base
        self.folder = None if folder is None else Path(folder)
        self.recording: dict[str, Any] | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        source = self._base.junction_source
        spec = self._base.junction_spec
        episode_options = reset_overrides(options)
        self.recording = {
            "format": FORMAT,
            "version": VERSION,
            "producer": "junction-gym",
            "scenario": source.scenario,
            "toml": source.toml,
            "overrides": dict(source.overrides),
            "options": plain_overrides(episode_options) if episode_options else None,
            "seed": int(info["seed"]),
            "agents": list(spec.agents),
            "reset_hash": state_hash(obs, info["action_mask"], [0.0], [False]),
            "steps": [],
            "outcomes": [None],
        }
        return obs, info

    def step(
        self, action: SupportsInt
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        if self.recording is None:
            raise RuntimeError("call reset before step")
        obs, reward, terminated, truncated, info = self.env.step(action)
        steps: list[dict[str, Any]] = self.recording["steps"]
        steps.append(
            {
                "actions": [int(action)],
                "hash": state_hash(obs, _wire_mask(info, terminated), [reward], [terminated]),
            }
        )
        metrics = info.get("episode_metrics")
        if metrics is not None:
            self.recording["outcomes"] = [metrics["outcome"]]
        if (terminated or truncated) and self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
            self.save(self.folder / f"episode-{self.recording['seed']}.json")
        return obs, reward, terminated, truncated, info

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Writes the current (or last) episode to ``path`` (JSON); returns the path."""
        if self.recording is None:
            raise RuntimeError("nothing recorded yet: call reset first")
        out = Path(path)
        out.write_text(json.dumps(self.recording, indent=2) + "\n")
        return out


def load(path: str | os.PathLike[str]) -> Mapping[str, Any]:
    """A recording file as a dict (checks its format and version)."""
    data = json.loads(Path(path).read_text())
    if data.get("format") != FORMAT or data.get("version") != VERSION:
        raise ValueError(f"{path}: not a {FORMAT} version {VERSION} file")
    return data


class ReplayMismatch(AssertionError):
    """A replayed step's outputs differ from the recorded ones (``step`` 0 is the reset)."""

    def __init__(self, step: int, recorded: str, replayed: str) -> None:
        self.step = step
        where = "the reset" if step == 0 else f"step {step}"
        super().__init__(f"{where} differs: recorded {recorded}, replayed {replayed}")


def replay(recording: Mapping[str, Any] | str | os.PathLike[str], env: gym.Env[Any, Any]) -> int:
    """Plays a recording's actions in ``env`` (a :class:`~junction_gym.JunctionEnv` made from
    the same scenario) and checks every step's hash; returns the number of steps.

    Raises:
        ReplayMismatch: at the first step whose outputs differ.
    """
    rec = load(recording) if isinstance(recording, (str, os.PathLike)) else recording
    options = {"overrides": rec["options"]} if rec.get("options") else None
    obs, info = env.reset(seed=int(rec["seed"]), options=options)
    got = state_hash(obs, info["action_mask"], [0.0], [False])
    if got != rec["reset_hash"]:
        raise ReplayMismatch(0, rec["reset_hash"], got)
    for k, step in enumerate(rec["steps"], start=1):
        obs, reward, terminated, _, info = env.step(step["actions"][0])
        got = state_hash(obs, _wire_mask(info, terminated), [reward], [terminated])
        if got != step["hash"]:
            raise ReplayMismatch(k, step["hash"], got)
    return len(rec["steps"])
