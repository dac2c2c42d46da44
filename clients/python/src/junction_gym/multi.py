"""One vector env over several servers: ``JunctionVectorEnv(num_envs, endpoints=[...])``.

The envs are split into contiguous blocks, one per server (env ``i`` is on the server whose
block holds it; the first ``num_envs % len(endpoints)`` blocks are one env larger). A step sends
every block's actions before waiting for any reply, so all servers step at once and the step
takes as long as the slowest server. Seeds, observations, rewards, infos and autoreset are
those of one server holding all ``num_envs`` envs: env ``i`` gets the same seed (``seed + i``,
or its own sequence) and so the same trajectory, whichever server steps it.

What differs from one server: observations are a new (writable) array joined from the blocks,
not a view on one reply; resets go to the servers one after another (steps, with their
autoresets, are the concurrent part). A step is checked here as a server checks it (shape,
range, envs not yet reset, a finished env under disabled autoreset) before anything is sent,
so such a step fails on every server or none; a refusal only a server can make (an action the
shield does not offer, with ``env.invalid_action = "error"``) leaves the other blocks stepped.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.error import AlreadyPendingCallError, NoAsyncCallError
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from numpy.typing import ArrayLike, NDArray

from junction_gym.client import DEFAULT, DEFAULT_TIMEOUT, Client, Timeout
from junction_gym.env import random_seed
from junction_gym.errors import JunctionError
from junction_gym.protocol import OverrideValue
from junction_gym.server import Server
from junction_gym.vector import JunctionVectorEnv, StepResult

__all__ = ["MultiServerVectorEnv", "blocks"]


def blocks(num_envs: int, servers: int) -> list[tuple[int, int]]:
    """(first env, number of envs) of each server's contiguous block."""
    if servers < 1:
        raise ValueError("endpoints must name at least one server")
    if num_envs < servers:
        raise ValueError(f"num_envs={num_envs} is fewer than the {servers} servers")
    base, extra = divmod(num_envs, servers)
    out, first = [], 0
    for b in range(servers):
        n = base + (b < extra)
        out.append((first, n))
        first += n
    return out


class MultiServerVectorEnv(JunctionVectorEnv):
    """A :class:`JunctionVectorEnv` whose envs live on several servers (see the module doc).

    Made by ``JunctionVectorEnv(num_envs, endpoints=[...])``; every other argument is as for
    one server and applies to every block. ``endpoints`` holds endpoint strings or
    :class:`Server` objects.
    """

    def __init__(  # noqa: PLR0913 (the arguments of JunctionVectorEnv, plus endpoints)
        self,
        num_envs: int = 1,
        scenario: str | None = None,
        *,
        endpoints: Sequence[str | Server] | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        toml: str | None = None,
        density: float | None = None,
        reward: str | None = None,
        z: float | None = None,
        margin: float | None = None,
        overrides: Mapping[str, OverrideValue] | None = None,
        token: str | None = None,
        timeout: float | None = DEFAULT_TIMEOUT,
        render_mode: str | None = None,
        render_size: tuple[int, int] | None = None,
        copy: bool = False,
        **single: Any,
    ) -> None:
        if single:
            raise TypeError(
                f"with endpoints=, give no {sorted(single)}: every block gets its endpoint"
            )
        if not endpoints:
            raise ValueError("endpoints must name at least one server")
        self._blocks_at = blocks(int(num_envs), len(endpoints))
        self._parts: list[JunctionVectorEnv] = []
        try:
            for (_, n), where in zip(self._blocks_at, endpoints, strict=True):
                self._parts.append(
                    JunctionVectorEnv(
                        n,
                        scenario,
                        autoreset_mode=autoreset_mode,
                        toml=toml,
                        density=density,
                        reward=reward,
                        z=z,
                        margin=margin,
                        overrides=overrides,
                        endpoint=where if isinstance(where, str) else None,
                        server=where if isinstance(where, Server) else None,
                        token=token,
                        timeout=timeout,
                        render_mode=render_mode,
                        render_size=render_size,
                        copy=copy,
                    )
                )
            first = self._parts[0]
            for part, where in zip(self._parts, endpoints, strict=True):
                if part.junction_spec != first.junction_spec:
                    raise ValueError(
                        f"server {where!r} declares another spec than {endpoints[0]!r}: "
                        "every server must run the same scenario and version"
                    )
        except BaseException:
            self._close_parts()
            raise
        self.junction_spec = first.junction_spec
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.metadata = dict(first.metadata)
        self.autoreset_mode = first.autoreset_mode
        self.copy = copy
        self.single_observation_space = first.single_observation_space
        self.single_action_space = first.single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._n_actions = first.junction_spec.n_actions
        self._obs_len = first.junction_spec.obs_len
        self._seeded = False
        self._pending_actions: NDArray[np.int64] | None = None
        # What a server's check of a step needs: which envs were reset, and which have ended.
        self._started = np.zeros(self.num_envs, dtype=bool)
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._last_obs: list[NDArray[np.float32]] = [
            np.zeros((m, self._obs_len), dtype=np.float32) for _, m in self._blocks_at
        ]

    @property
    def client(self) -> Client:
        raise AttributeError("a multi-server vector env has one client per server: see .clients")

    @property
    def clients(self) -> list[Client]:
        """One client per server, in block order."""
        return [p.client for p in self._parts]

    @property
    def parts(self) -> list[JunctionVectorEnv]:
        """The one-server vector env of each block, in order (env ``first + j`` is its env j)."""
        return list(self._parts)

    # ------------------------------------------------------------------------------------------

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        if self._pending_actions is not None:
            raise AlreadyPendingCallError(
                "reset was called while a step is pending: call step_wait first", "step"
            )
        n = self.num_envs
        mask: NDArray[np.bool_] | None = None
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.dtype != np.bool_ or mask.shape != (n,):
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({n},), got "
                    f"{mask.dtype} {mask.shape}"
                )
            if not mask.any():
                raise ValueError("options['reset_mask'] must have at least one True value")
        # One seed per env, decided here exactly as one server's vector env decides them.
        seeds: list[int | None]
        if isinstance(seed, (int, np.integer)):
            super(JunctionVectorEnv, self).reset(seed=int(seed))
            seeds = [int(seed) + i for i in range(n)]
        elif seed is not None:
            given = list(seed)
            if len(given) != n:
                raise ValueError(f"a list of seeds needs num_envs={n} of them, got {len(given)}")
            seeds = [random_seed(self.np_random) if s is None else int(s) for s in given]
        elif not self._seeded:
            base = random_seed(self.np_random)
            seeds = [base + i for i in range(n)]
        else:
            seeds = [None] * n
        obs, infos, sizes = [], [], []
        for part, (first, m) in zip(self._parts, self._blocks_at, strict=True):
            part_options = dict(options) if options is not None else None
            if mask is not None:
                if not mask[first : first + m].any():
                    # A block with nothing to reset reports its envs unchanged, as a server does.
                    obs.append(self._last_obs[len(obs)])
                    infos.append(
                        {
                            "action_mask": part.action_masks().astype(np.int8),
                            "_action_mask": np.ones(m, dtype=bool),
                            "seed": np.zeros(m, dtype=np.uint64),
                            "_seed": np.zeros(m, dtype=bool),
                        }
                    )
                    sizes.append(m)
                    continue
                assert part_options is not None
                part_options["reset_mask"] = mask[first : first + m]
            block = seeds[first : first + m]
            part_seed: list[int | None] | None = None if block[0] is None else block
            o, i = part.reset(seed=part_seed, options=part_options)
            obs.append(o)
            infos.append(i)
            sizes.append(m)
        self._last_obs = obs
        if mask is None:
            self._seeded = True
            self._started[:] = True
            self._ended[:] = False
        else:
            self._started |= mask
            self._ended &= ~mask
        return np.concatenate(obs), _merge(infos, sizes)

    def step_async(self, actions: ArrayLike) -> None:
        if self._pending_actions is not None:
            raise AlreadyPendingCallError(
                "step_async was called while a step is pending: call step_wait first", "step"
            )
        acts = np.asarray(actions)
        if acts.size != self.num_envs:
            raise JunctionError(
                "bad_action",
                f"expected {self.num_envs} actions ({self.num_envs} envs × 1 agents), got "
                f"{acts.size}",
                "step",
            )
        acts = acts.reshape(self.num_envs).astype(np.int64)
        self._check(acts)
        sent: list[JunctionVectorEnv] = []
        try:
            for part, (first, m) in zip(self._parts, self._blocks_at, strict=True):
                part.step_async(acts[first : first + m])
                sent.append(part)
        except BaseException:
            for part in sent:
                _drain(part)
            raise
        self._pending_actions = acts

    def step_wait(self, timeout: Timeout = DEFAULT) -> StepResult:
        if self._pending_actions is None:
            raise NoAsyncCallError("step_wait was called without a step_async", "step")
        self._pending_actions = None
        results: list[StepResult] = []
        error: BaseException | None = None
        for part, (first, _) in zip(self._parts, self._blocks_at, strict=True):
            try:
                results.append(part.step_wait(timeout=timeout))
            except JunctionError as err:
                error = error or _renumbered(err, first)
            except BaseException as err:
                error = error or err
        if error is not None:
            raise error
        self._last_obs = [r[0] for r in results]
        obs = np.concatenate(self._last_obs)
        rewards = np.concatenate([r[1] for r in results])
        terminated = np.concatenate([r[2] for r in results])
        truncated = np.concatenate([r[3] for r in results])
        info = _merge([r[4] for r in results], [m for _, m in self._blocks_at])
        # Envs a server will find finished at the next step (same-step autoreset resets them now).
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            self._ended[:] = False
        else:
            self._ended = terminated | truncated
        return obs, rewards, terminated, truncated, info

    def _check(self, acts: NDArray[np.int64]) -> None:
        """The checks a server makes of a whole step before any env moves (as one server)."""
        for e in range(self.num_envs):
            if not self._started[e]:
                raise JunctionError(
                    "episode_over", f"env {e} has not been reset: call reset first", "step"
                )
            if self._ended[e]:
                if self.autoreset_mode == AutoresetMode.DISABLED:
                    raise JunctionError(
                        "episode_over",
                        f"env {e}'s episode is over and autoreset is disabled: reset it "
                        f"(envs=[{e}])",
                        "step",
                    )
                continue
            v = int(acts[e])
            if v < 0 or v >= self._n_actions:
                raise JunctionError(
                    "bad_action",
                    f"env {e} agent 0: action {v} is outside Discrete({self._n_actions})",
                    "step",
                )

    def action_masks(self) -> NDArray[np.bool_]:
        return np.concatenate([p.action_masks() for p in self._parts])

    def render(self) -> tuple[NDArray[np.uint8], ...] | None:
        if self.render_mode is None:
            return None
        frames: list[NDArray[np.uint8]] = []
        for part in self._parts:
            got = part.render()
            assert got is not None
            frames.extend(got)
        return tuple(frames)

    def close_extras(self, **kwargs: Any) -> None:
        self._close_parts()

    def _close_parts(self) -> None:
        for part in getattr(self, "_parts", []):
            part.close()


def _drain(part: JunctionVectorEnv) -> None:
    """Collects a sent step's reply so the part's socket can be used again."""
    with contextlib.suppress(Exception):  # the first error is the one raised
        part.step_wait()


_ENV_INDEX = re.compile(r"\benv (\d+)")


def _renumbered(err: JunctionError, first: int) -> JunctionError:
    """A server's refusal with its block's env numbers turned into the vector env's."""
    message = _ENV_INDEX.sub(lambda m: f"env {int(m.group(1)) + first}", err.message)
    message = re.sub(r"envs=\[(\d+)\]", lambda m: f"envs=[{int(m.group(1)) + first}]", message)
    return JunctionError(err.code, message, err.cmd)


def _blank(key: str, like: Any, n: int) -> Any:
    """What one server's info holds for envs that lack ``key`` (as ``vector.py`` fills it)."""
    if isinstance(like, dict):
        return {}
    arr = np.asarray(like)
    # (time_to_go and delta_at_go too are zero for envs without metrics, as in vector.py: their
    # -1 and NaN mark a finished trial that never went.)
    if arr.dtype == object:
        return np.full(n, None, dtype=object)
    return np.zeros((n, *arr.shape[1:]), dtype=arr.dtype)


def _merge(parts: Sequence[Mapping[str, Any]], sizes: Sequence[int]) -> dict[str, Any]:
    """Joins per-block vector infos (Gymnasium's ``key`` / ``_key`` arrays) in env order."""
    keys: list[str] = []
    for p in parts:
        keys.extend(k for k in p if k not in keys)
    out: dict[str, Any] = {}
    for key in keys:
        like = next(p[key] for p in parts if key in p)
        values = [
            p[key] if key in p else _blank(key, like, n) for p, n in zip(parts, sizes, strict=True)
        ]
        if isinstance(like, dict):
            out[key] = _merge(values, sizes)
        else:
            out[key] = np.concatenate([np.asarray(v) for v in values])
    return out
