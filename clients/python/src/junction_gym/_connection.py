"""What the three envs share: where the server is, the scenario arguments, and clean-up."""

from __future__ import annotations

import contextlib
import os
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from junction_gym.client import Client, plain_overrides
from junction_gym.errors import JunctionError, RequestTimeout, ServerGone
from junction_gym.protocol import OVERRIDE_ALIASES, AutoresetName, MakeInfo, OverrideValue
from junction_gym.server import Server, acquire_shared_server, release_shared_server

DEFAULT_SCENARIO = "t-junction-left"
_CLOSE_TIMEOUT = 5.0

ScenarioArg = str | os.PathLike[str]
"""A built-in scenario name, or the path of a scenario TOML file (as ``--scenario`` takes)."""

CurveKeys = tuple[str | os.PathLike[str], str | os.PathLike[str]]
"""CURVE key files (docs/security.md): the server's public key, this client's secret key."""

_FILE_HINT = (
    "a scenario file: scenario='path/to/mine.toml' (a path ending in .toml) or "
    "toml=Path(path).read_text()"
)


def scenario_file(scenario: ScenarioArg) -> Path | None:
    """The file ``scenario`` names, as the command line's ``--scenario`` reads it: a path object,
    or a string ending in ``.toml`` or holding a path separator (no built-in name does)."""
    if isinstance(scenario, os.PathLike):
        return Path(scenario)
    if scenario.endswith(".toml") or os.sep in scenario or "/" in scenario:
        return Path(scenario)
    return None


def read_scenario(scenario: ScenarioArg | None, toml: str | None) -> tuple[str | None, str | None]:
    """``(scenario, toml)`` as ``make`` sends them: a scenario file is read here into ``toml``."""
    if scenario is None:
        return (DEFAULT_SCENARIO, None) if toml is None else (None, toml)
    path = scenario_file(scenario)
    if path is None:
        return str(scenario), toml
    if toml is not None:
        raise ValueError(f"give scenario={str(scenario)!r} (a file) or toml=, not both")
    try:
        return None, path.read_text(encoding="utf-8")
    except OSError as err:
        raise FileNotFoundError(
            f"scenario={str(scenario)!r} names a scenario file (it ends in .toml or holds a "
            f"path separator), which cannot be read: {err.strerror or err}"
        ) from err


@dataclass(frozen=True)
class ScenarioSource:
    """What a handle was made from, as ``make`` got it: a built-in ``scenario`` name or a
    ``toml`` text, and the ``overrides`` (a recording stores these, docs/recording.md)."""

    scenario: str | None
    toml: str | None
    overrides: dict[str, Any] = field(default_factory=dict)


def scenario_overrides(
    *,
    density: float | None = None,
    reward: str | None = None,
    z: float | None = None,
    margin: float | None = None,
    overrides: Mapping[str, OverrideValue] | None = None,
) -> dict[str, OverrideValue]:
    """The ``make`` overrides from the short keyword arguments and a dict of dotted keys."""
    out: dict[str, OverrideValue] = dict(overrides or {})
    for alias, value in (("density", density), ("reward", reward), ("z", z), ("margin", margin)):
        if value is None:
            continue
        dotted = OVERRIDE_ALIASES[alias]
        if alias in out or dotted in out:
            raise ValueError(f"{alias}= and overrides[{dotted!r}] both set {dotted}; give one")
        out[alias] = value
    return out


def reset_overrides(options: Mapping[str, Any] | None) -> dict[str, OverrideValue] | None:
    """The scenario overrides in ``reset(options=...)``: ``options["overrides"]``, if any.

    Other keys are left to wrappers (Gymnasium and PettingZoo pass options through).
    """
    if not options:
        return None
    value = options.get("overrides")
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise TypeError(
            f"options['overrides'] must be a dict of scenario keys to values, not {value!r}"
        )
    return dict(value)


def _release(client: Client, shared: Server | None) -> None:
    client.close()
    if shared is not None:
        release_shared_server(shared)


class Connection:
    """A client of an explicit endpoint, of a given :class:`Server`, or of the shared server."""

    client: Client

    def __init__(
        self,
        *,
        endpoint: str | None,
        server: Server | None,
        token: str | None,
        timeout: float | None,
        curve: CurveKeys | None = None,
    ) -> None:
        if endpoint is not None and server is not None:
            raise ValueError("give endpoint= or server=, not both")
        if curve is not None and endpoint is None:
            raise ValueError("curve= needs endpoint= (a server started here is on loopback)")
        shared: Server | None = None
        if server is not None:
            client = server.client(timeout=timeout, token=token)
        elif endpoint is not None:
            client = Client(endpoint, timeout=timeout, token=token, curve=curve)
        else:
            shared = acquire_shared_server()
            try:
                client = shared.client(timeout=timeout, token=token)
            except BaseException:
                release_shared_server(shared)
                raise
        self.client = client
        self.server = server if server is not None else shared
        self.handle: int | None = None
        self.source: ScenarioSource | None = None
        self._finalizer = weakref.finalize(self, _release, client, shared)

    def make(
        self,
        scenario: ScenarioArg | None,
        *,
        toml: str | None,
        overrides: Mapping[str, OverrideValue],
        num_envs: int,
        autoreset: AutoresetName,
    ) -> MakeInfo:
        """Makes the handle of a built-in ``scenario``, a scenario file or a ``toml`` text."""
        try:
            scenario, toml = read_scenario(scenario, toml)
            made = self.client.make(
                scenario,
                toml=toml,
                overrides=overrides,
                num_envs=num_envs,
                seed=0,
                autoreset=autoreset,
            )
        except JunctionError as err:
            self.close()
            if err.code == "unknown_scenario":
                raise JunctionError(err.code, f"{err.message}; for {_FILE_HINT}", err.cmd) from None
            raise
        except BaseException:
            self.close()
            raise
        self.handle = made.handle
        self.source = ScenarioSource(scenario, toml, plain_overrides(overrides))
        return made

    @property
    def closed(self) -> bool:
        return not self._finalizer.alive

    def close(self) -> None:
        """Frees the handle (if the server is still there) and the socket; idempotent."""
        if not self._finalizer.alive:
            return
        handle, self.handle = self.handle, None
        if handle is not None:
            with contextlib.suppress(JunctionError, ServerGone, RequestTimeout):
                self.client.close_handle(handle, timeout=_CLOSE_TIMEOUT)
        self._finalizer()
