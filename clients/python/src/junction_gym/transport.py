"""Where a vector env's envs live: one server handle (:class:`OneServer`) or contiguous blocks
of envs on several servers (:class:`ServerSpan`), behind one interface (:class:`Transport`) that
speaks in :class:`~junction_gym.protocol.Batch` replies of the whole vector env.

:class:`~junction_gym.JunctionVectorEnv` picks one from its arguments (``endpoints=[...]``: a
span) and turns batches into Gymnasium's results the same way for both, so a span gives exactly
one server's observations, rewards, infos, seeds and autoresets.

A span splits the envs into contiguous blocks, one per server (the first
``num_envs % len(endpoints)`` blocks one env larger). A step sends every block's actions before
waiting for any reply, so all servers step at once and the step takes as long as the slowest.
Env ``i`` gets the seed one server would give it (``seed + i``, or its own sequence), so the same
trajectory. What differs from one server: observations are joined into a new (writable) array,
not a view on one reply; resets go to the servers one after another. A step is checked here as a
server checks it (count, range, envs not yet reset, a finished env under disabled autoreset)
before anything is sent, so such a step fails on every server or none; a refusal only a server
can make (an action the shield does not offer, with ``env.invalid_action = "error"``) leaves the
other blocks stepped.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from junction_gym._connection import Connection, CurveKeys, ScenarioArg
from junction_gym.client import DEFAULT, Client, Timeout
from junction_gym.errors import JunctionError
from junction_gym.protocol import AutoresetName, Batch, EnvInfoDict, EnvSpec, OverrideValue
from junction_gym.server import Server

__all__ = ["OneServer", "ServerSpan", "Transport", "blocks"]


class Transport(Protocol):
    """A vector env's envs on one or several servers: requests in, whole-batch replies out."""

    spec: EnvSpec
    num_envs: int

    @property
    def clients(self) -> list[Client]:
        """One client per server."""
        ...

    def reset(
        self,
        *,
        seed: int | None,
        seeds: list[int] | None,
        options: Mapping[str, OverrideValue] | None,
        envs: list[int] | None,
    ) -> Batch:
        """As :meth:`Client.reset` of one handle holding every env."""
        ...

    def step_async(self, actions: NDArray[Any]) -> None:
        """Sends a step (``[num_envs]`` actions); :meth:`step_wait` returns its batch."""
        ...

    def step_wait(self, timeout: Timeout = DEFAULT) -> Batch:
        """The batch of the step in flight."""
        ...

    def render(self, env: int, *, width: int | None, height: int | None) -> NDArray[np.uint8]:
        """Env ``env`` drawn by its server."""
        ...

    def close(self) -> None:
        """Frees every handle and socket; idempotent."""
        ...


class OneServer:
    """Every env on one server handle: each request is one round trip."""

    def __init__(
        self,
        conn: Connection,
        scenario: ScenarioArg | None,
        *,
        toml: str | None,
        overrides: Mapping[str, OverrideValue],
        num_envs: int,
        autoreset: AutoresetName,
    ) -> None:
        made = conn.make(
            scenario, toml=toml, overrides=overrides, num_envs=num_envs, autoreset=autoreset
        )
        self.conn = conn
        self.handle: int = made.handle
        self.spec: EnvSpec = made.spec
        self.num_envs: int = made.num_envs
        self._pending: int | None = None

    @property
    def client(self) -> Client:
        return self.conn.client

    @property
    def clients(self) -> list[Client]:
        return [self.conn.client]

    def reset(
        self,
        *,
        seed: int | None,
        seeds: list[int] | None,
        options: Mapping[str, OverrideValue] | None,
        envs: list[int] | None,
    ) -> Batch:
        return self.conn.client.reset(
            self.handle, seed=seed, seeds=seeds, options=options, envs=envs
        )

    def step_async(self, actions: NDArray[Any]) -> None:
        self._pending = self.conn.client.step_async(self.handle, actions.reshape(-1, 1))

    def step_wait(self, timeout: Timeout = DEFAULT) -> Batch:
        pending, self._pending = self._pending, None
        assert pending is not None, "the vector env checks that a step is in flight"
        return self.conn.client.step_wait(pending, timeout=timeout)

    def render(self, env: int, *, width: int | None, height: int | None) -> NDArray[np.uint8]:
        return self.conn.client.render(self.handle, env, width=width, height=height)

    def close(self) -> None:
        self.conn.close()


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


class ServerSpan:
    """The envs in contiguous blocks on several servers, answering as one handle would (see the
    module doc)."""

    def __init__(
        self,
        endpoints: Sequence[str | Server],
        scenario: ScenarioArg | None,
        *,
        toml: str | None,
        overrides: Mapping[str, OverrideValue],
        num_envs: int,
        autoreset: AutoresetName,
        token: str | None,
        curve: CurveKeys | None,
        timeout: float | None,
    ) -> None:
        if not endpoints:
            raise ValueError("endpoints must name at least one server")
        self._at = blocks(num_envs, len(endpoints))
        self._parts: list[OneServer] = []
        try:
            for (_, n), where in zip(self._at, endpoints, strict=True):
                conn = Connection(
                    endpoint=where if isinstance(where, str) else None,
                    server=where if isinstance(where, Server) else None,
                    token=token,
                    timeout=timeout,
                    curve=curve,
                )
                self._parts.append(
                    OneServer(
                        conn,
                        scenario,
                        toml=toml,
                        overrides=overrides,
                        num_envs=n,
                        autoreset=autoreset,
                    )
                )
            first = self._parts[0].spec
            for part, where in zip(self._parts, endpoints, strict=True):
                if part.spec != first:
                    raise ValueError(
                        f"server {where!r} declares another spec than {endpoints[0]!r}: "
                        "every server must run the same scenario and version"
                    )
        except BaseException:
            self.close()
            raise
        self.spec: EnvSpec = first
        self.num_envs: int = num_envs
        self._autoreset: AutoresetName = autoreset
        self._last: list[Batch | None] = [None] * len(self._parts)
        self._in_flight: list[OneServer] = []
        # What a server's check of a step needs: which envs were reset, and which have ended.
        self._started = np.zeros(num_envs, dtype=bool)
        self._ended = np.zeros(num_envs, dtype=bool)

    @property
    def clients(self) -> list[Client]:
        return [p.client for p in self._parts]

    def reset(
        self,
        *,
        seed: int | None,
        seeds: list[int] | None,
        options: Mapping[str, OverrideValue] | None,
        envs: list[int] | None,
    ) -> Batch:
        n = self.num_envs
        # Each reset env's seed, as one server derives them from a base (env i: base + i);
        # a list holds one seed per reset env.
        seed_of: dict[int, int] = {}
        if seed is not None:
            seed_of = {e: seed + e for e in (envs if envs is not None else range(n))}
        elif seeds is not None:
            seed_of = dict(zip(envs if envs is not None else range(n), seeds, strict=True))
        wanted = np.zeros(n, dtype=bool)
        wanted[envs if envs is not None else slice(None)] = True
        replies: list[Batch] = []
        for b, (part, (first, m)) in enumerate(zip(self._parts, self._at, strict=True)):
            local = [j for j in range(m) if wanted[first + j]]
            if not local:
                # A block with nothing to reset reports its envs unchanged, as a server does.
                replies.append(_unchanged(self._last[b], self.spec, m))
                continue
            got = part.reset(
                seed=None,
                seeds=[seed_of[first + j] for j in local] if seed_of else None,
                options=options,
                envs=None if envs is None else local,
            )
            self._last[b] = got
            replies.append(got)
        self._started |= wanted
        self._ended &= ~wanted
        return _joined(replies, self._at)

    def step_async(self, actions: NDArray[Any]) -> None:
        if actions.size != self.num_envs:
            raise JunctionError(
                "bad_action",
                f"expected {self.num_envs} actions ({self.num_envs} envs × 1 agents), got "
                f"{actions.size}",
                "step",
            )
        acts = actions.reshape(self.num_envs)
        self._check(acts)
        sent: list[OneServer] = []
        try:
            for part, (first, m) in zip(self._parts, self._at, strict=True):
                part.step_async(acts[first : first + m])
                sent.append(part)
        except BaseException:
            for part in sent:
                _drain(part)
            raise
        self._in_flight = sent

    def step_wait(self, timeout: Timeout = DEFAULT) -> Batch:
        replies: list[Batch] = []
        error: BaseException | None = None
        for part, (first, _) in zip(self._in_flight, self._at, strict=True):
            try:
                replies.append(part.step_wait(timeout=timeout))
            except JunctionError as err:
                error = error or _renumbered(err, first)
            except BaseException as err:
                error = error or err
        self._in_flight = []
        if error is not None:
            raise error
        self._last = list(replies)
        batch = _joined(replies, self._at)
        # Envs a server will find finished at the next step (same-step autoreset resets them now).
        if self._autoreset == "same-step":
            self._ended[:] = False
        else:
            self._ended = (batch.terminated | batch.truncated).reshape(self.num_envs)
        return batch

    def _check(self, acts: NDArray[Any]) -> None:
        """The checks a server makes of a whole step before any env moves (as one server)."""
        n_actions = self.spec.n_actions
        for e in range(self.num_envs):
            if not self._started[e]:
                raise JunctionError(
                    "episode_over", f"env {e} has not been reset: call reset first", "step"
                )
            if self._ended[e]:
                if self._autoreset == "disabled":
                    raise JunctionError(
                        "episode_over",
                        f"env {e}'s episode is over and autoreset is disabled: reset it "
                        f"(envs=[{e}])",
                        "step",
                    )
                continue
            if self.spec.continuous:
                a = np.float32(acts[e])
                if not np.isfinite(a) or not -1.0 <= a <= 1.0 or (a != 0 and abs(a) < _TINY):
                    raise JunctionError(
                        "bad_action",
                        f"actions: env {e} agent 0: action {a!r} is not a finite float32 in "
                        "[-1, 1] (Box(-1, 1, (1,), float32); subnormals are refused)",
                        "step",
                    )
                continue
            v = int(acts[e])
            if v < 0 or v >= n_actions:
                raise JunctionError(
                    "bad_action",
                    f"env {e} agent 0: action {v} is outside Discrete({n_actions})",
                    "step",
                )

    def render(self, env: int, *, width: int | None, height: int | None) -> NDArray[np.uint8]:
        for part, (first, m) in zip(self._parts, self._at, strict=True):
            if first <= env < first + m:
                return part.render(env - first, width=width, height=height)
        raise IndexError(f"env {env} is outside the {self.num_envs} envs")

    def close(self) -> None:
        for part in getattr(self, "_parts", []):
            part.close()


def _drain(part: OneServer) -> None:
    """Collects a sent step's reply so the part's socket can be used again."""
    with contextlib.suppress(Exception):  # the first error is the one raised
        part.step_wait()


_TINY = np.finfo(np.float32).tiny
"""The smallest normal float32: a continuous action below it (and not 0) is subnormal."""

_ENV_INDEX = re.compile(r"\benv (\d+)")


def _renumbered(err: JunctionError, first: int) -> JunctionError:
    """A server's refusal with its block's env numbers turned into the vector env's."""
    message = _ENV_INDEX.sub(lambda m: f"env {int(m.group(1)) + first}", err.message)
    message = re.sub(r"envs=\[(\d+)\]", lambda m: f"envs=[{int(m.group(1)) + first}]", message)
    return JunctionError(err.code, message, err.cmd)


def _unchanged(last: Batch | None, spec: EnvSpec, m: int) -> Batch:
    """A block's part of a reset that resets none of its envs: its current observations and
    masks (zeros before its first reset), nothing reset (no infos), as a server reports the
    envs a reset leaves alone."""
    shape = (m, spec.num_agents)
    if last is None:
        obs = np.zeros((*shape, spec.obs_len), dtype=np.float32)
        mask = np.zeros((*shape, spec.n_actions), dtype=np.uint8)
        active = np.zeros(shape, dtype=bool)
    else:
        obs, mask, active = last.obs, last.mask, last.active
    return Batch(
        handle=-1 if last is None else last.handle,
        num_envs=m,
        num_agents=spec.num_agents,
        obs=obs,
        mask=mask,
        reward=np.zeros(shape, dtype=np.float32),
        terminated=np.zeros(shape, dtype=bool),
        truncated=np.zeros(shape, dtype=bool),
        active=active,
        cost=np.zeros(shape, dtype=np.float32),
        costs=np.zeros((*shape, len(spec.cost_terms)), dtype=np.float32),
        infos=[],
    )


def _joined(replies: Sequence[Batch], at: Sequence[tuple[int, int]]) -> Batch:
    """The blocks' replies as one handle's: arrays joined in env order, infos renumbered."""
    infos: list[EnvInfoDict] = []
    for reply, (first, _) in zip(replies, at, strict=True):
        for entry in reply.infos:
            infos.append({**entry, "env": entry["env"] + first})  # type: ignore[typeddict-item]
    return Batch(
        handle=replies[0].handle,
        num_envs=sum(r.num_envs for r in replies),
        num_agents=replies[0].num_agents,
        obs=np.concatenate([r.obs for r in replies]),
        mask=np.concatenate([r.mask for r in replies]),
        reward=np.concatenate([r.reward for r in replies]),
        terminated=np.concatenate([r.terminated for r in replies]),
        truncated=np.concatenate([r.truncated for r in replies]),
        active=np.concatenate([r.active for r in replies]),
        cost=np.concatenate([r.cost for r in replies]),
        costs=np.concatenate([r.costs for r in replies]),
        infos=infos,
    )
