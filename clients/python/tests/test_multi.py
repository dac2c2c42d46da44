"""JunctionVectorEnv over several servers (endpoints=[...], a ServerSpan transport): two real
local servers give exactly one server's trajectories in every autoreset mode, render the same
frames, refuse the same steps, and step concurrently (both servers hold a request at once)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from junction_gym import JunctionError, JunctionVectorEnv, Server
from junction_gym.transport import OneServer, ServerSpan, blocks

N = 5
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]


@pytest.fixture(scope="module")
def two_servers(junction_bin: Path) -> Iterator[tuple[Server, Server]]:
    with Server(binary=junction_bin, threads=1) as a, Server(binary=junction_bin, threads=1) as b:
        yield a, b


def _same(x: Any, y: Any, where: str = "") -> None:
    """Equal values, keys and dtypes, recursively (NaN equal to NaN)."""
    if isinstance(x, dict):
        assert isinstance(y, dict) and set(x) == set(y), f"{where}: keys {set(x) ^ set(y)}"
        for k in x:
            _same(x[k], y[k], f"{where}.{k}")
        return
    if isinstance(x, tuple):
        assert isinstance(y, tuple) and len(x) == len(y), where
        for k, (u, v) in enumerate(zip(x, y, strict=True)):
            _same(u, v, f"{where}[{k}]")
        return
    a, b = np.asarray(x), np.asarray(y)
    assert a.dtype == b.dtype and a.shape == b.shape, (
        f"{where}: {a.dtype}{a.shape} {b.dtype}{b.shape}"
    )
    if a.dtype == object:
        assert len(a) == len(b)
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            if u is None or v is None:
                assert u is v, f"{where}[{i}]"
            else:
                _same(u, v, f"{where}[{i}]")
    else:
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), where


def _policy(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in mask])


def test_blocks_are_contiguous_and_even() -> None:
    assert blocks(5, 2) == [(0, 3), (3, 2)]
    assert blocks(6, 3) == [(0, 2), (2, 2), (4, 2)]
    with pytest.raises(ValueError, match="fewer"):
        blocks(1, 2)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_two_servers_give_one_servers_trajectories(
    two_servers: tuple[Server, Server], mode: AutoresetMode
) -> None:
    a, b = two_servers
    one = JunctionVectorEnv(N, server=a, autoreset_mode=mode, density=0.2)
    many = JunctionVectorEnv(N, endpoints=[a.endpoint, b], autoreset_mode=mode, density=0.2)
    try:
        assert isinstance(many._transport, ServerSpan) and isinstance(one._transport, OneServer)
        assert type(many) is JunctionVectorEnv and len(many.clients) == 2
        assert many.num_envs == N and many.action_space == one.action_space
        assert many.metadata["autoreset_mode"] is mode
        rng = np.random.default_rng(0)
        _same(one.reset(seed=11), many.reset(seed=11), "reset")
        finished = 0
        for step in range(120):
            actions = _policy(one.action_masks(), rng)
            r1, r2 = one.step(actions), many.step(actions)
            _same(r1, r2, f"step {step}")
            _same(one.action_masks(), many.action_masks(), "masks")
            ended = r1[2] | r1[3]
            finished += int(ended.sum())
            if mode == AutoresetMode.DISABLED and ended.any():
                opts = {"reset_mask": ended}
                _same(one.reset(options=opts), many.reset(options=opts), f"masked reset {step}")
        assert finished >= N, "episodes must end (and restart) during the run"
        # Per-env seeds from a list, and a reset without a seed (each env's own sequence).
        _same(one.reset(seed=[3, None, 5, 6, 7]), many.reset(seed=[3, None, 5, 6, 7]), "None")
        _same(one.reset(seed=[3, 9, 5, 6, 7]), many.reset(seed=[3, 9, 5, 6, 7]), "seed list")
        _same(one.reset(), many.reset(), "unseeded reset")
    finally:
        one.close()
        many.close()


def test_render_and_refusals_match_one_server(two_servers: tuple[Server, Server]) -> None:
    a, b = two_servers
    kw: dict[str, Any] = {"render_mode": "rgb_array", "render_size": (120, 80)}
    one = JunctionVectorEnv(3, server=a, **kw)
    many = JunctionVectorEnv(3, endpoints=[a, b], **kw)
    try:
        one.reset(seed=4)
        many.reset(seed=4)
        f1, f2 = one.render(), many.render()
        assert f1 is not None and f2 is not None and len(f2) == 3
        for x, y in zip(f1, f2, strict=True):
            assert np.array_equal(x, y)
        for bad in ([0, 0, 9], [0, -1, 0]):
            with pytest.raises(JunctionError) as e1:
                one.step(np.array(bad))
            with pytest.raises(JunctionError) as e2:
                many.step(np.array(bad))
            assert (e1.value.code, e1.value.message) == (e2.value.code, e2.value.message)
        with pytest.raises(JunctionError) as e2:
            many.step(np.zeros(4, dtype=np.int64))
        assert e2.value.code == "bad_action"
        # Nothing moved: the next valid step is the same on both.
        _same(one.step(np.zeros(3, dtype=np.int64)), many.step(np.zeros(3, dtype=np.int64)))
    finally:
        one.close()
        many.close()


def test_steps_are_in_flight_on_every_server_at_once(two_servers: tuple[Server, Server]) -> None:
    a, b = two_servers
    many = JunctionVectorEnv(4, endpoints=[a, b])
    try:
        many.reset(seed=0)
        sent: list[int] = []
        for client in many.clients:
            for name in ("send", "wait"):
                original = getattr(client, name)

                def spy(*args: Any, _orig: Any = original, _name: str = name, **kw: Any) -> Any:
                    sent.append(_name)
                    return _orig(*args, **kw)

                setattr(client, name, spy)
        many.step_async(np.zeros(4, dtype=np.int64))
        # Both requests are out before any reply is read.
        assert sent == ["send", "send"]
        many.step_wait()
        assert sent == ["send", "send", "wait", "wait"]
        for client in many.clients:
            del client.send, client.wait
    finally:
        many.close()


def test_bad_endpoint_lists_are_refused(two_servers: tuple[Server, Server]) -> None:
    a, _ = two_servers
    with pytest.raises(ValueError, match="at least one"):
        JunctionVectorEnv(2, endpoints=[])
    with pytest.raises(ValueError, match="fewer"):
        JunctionVectorEnv(1, endpoints=[a, a])
    with pytest.raises(TypeError, match="endpoint"):
        JunctionVectorEnv(2, endpoints=[a], server=a)
