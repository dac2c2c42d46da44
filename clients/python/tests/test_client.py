"""junction_gym.Client against a real server: replies, error codes, timeouts, a dead server."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq

from junction_gym import (
    ERROR_CODES,
    Client,
    JunctionError,
    RequestTimeout,
    Server,
    ServerGone,
)
from junction_gym.protocol import unpack


@pytest.fixture
def client(server: Server) -> Iterator[Client]:
    with server.client(timeout=30) as c:
        yield c


def _code(excinfo: pytest.ExceptionInfo[JunctionError]) -> str:
    assert excinfo.value.code in ERROR_CODES
    return excinfo.value.code


def test_hello_and_scenarios(client: Client) -> None:
    assert client.info is not None and client.info.protocol == 1
    scenarios = {s.name: s for s in client.scenarios()}
    assert scenarios["t-junction-left"].agents == ("ego",)
    assert len(scenarios["t-junction-two-egos"].agents) == 2
    assert len(scenarios["four-way-two-egos"].agents) == 2


def test_make_reset_step_close(client: Client) -> None:
    made = client.make("t-junction-left", num_envs=3, seed=7, autoreset="same-step")
    spec = made.spec
    assert made.num_envs == 3 and made.autoreset == "same-step"
    assert spec.agents == ("ego",) and spec.n_actions == len(spec.go_accels) + 1
    low, high = spec.obs_bounds()
    assert low.shape == high.shape == (spec.obs_len,)
    grid = spec.field("grid")
    assert grid.shape == (len(spec.lanes), spec.bins, 3)
    batch = client.reset(made.handle, seed=7)
    assert batch.obs.shape == (3, 1, spec.obs_len) and batch.obs.dtype == np.float32
    assert batch.mask.shape == (3, 1, spec.n_actions)
    assert not batch.obs.flags.writeable, "observations are views on the reply bytes"
    assert sorted((i["env"], i["seed"]) for i in batch.infos) == [(0, 7), (1, 8), (2, 9)]
    assert ((batch.obs >= low) & (batch.obs <= high)).all()
    stepped = client.step(made.handle, np.zeros((3, 1), dtype=np.int32))
    assert stepped.reward.shape == (3, 1) and stepped.terminated.dtype == np.bool_
    # A list of ints is accepted too.
    client.step(made.handle, [0, 0, 0])
    client.close_handle(made.handle)
    with pytest.raises(JunctionError) as info:
        client.step(made.handle, [0, 0, 0])
    assert _code(info) == "unknown_handle"


def test_reset_only_some_envs(client: Client) -> None:
    made = client.make("t-junction-left", num_envs=3)
    first = client.reset(made.handle, seed=1)
    again = client.reset(made.handle, seeds=[50], envs=[1])
    assert [i["env"] for i in again.infos if i["reset"]] == [1]
    assert np.array_equal(first.obs[[0, 2]], again.obs[[0, 2]])
    assert not np.array_equal(first.obs[1], again.obs[1])
    client.close_handle(made.handle)


@pytest.mark.parametrize(
    ("make_kwargs", "code"),
    [
        ({"scenario": "no-such-scenario"}, "unknown_scenario"),
        ({"scenario": "t-junction-left", "overrides": {"traffic.densty": 0.1}}, "bad_override"),
        ({"scenario": "t-junction-left", "overrides": {"density": -1.0}}, "bad_override"),
        ({"toml": "this is not toml ["}, "bad_scenario"),
        ({"scenario": "t-junction-left", "num_envs": 10**6}, "limit_exceeded"),
    ],
)
def test_make_errors(client: Client, make_kwargs: dict[str, object], code: str) -> None:
    with pytest.raises(JunctionError) as info:
        client.make(**make_kwargs)  # type: ignore[arg-type]
    assert _code(info) == code
    assert info.value.message and info.value.cmd == "make"
    assert code in str(info.value)


def test_step_errors(client: Client) -> None:
    made = client.make("t-junction-left", num_envs=2, autoreset="disabled")
    with pytest.raises(JunctionError) as info:
        client.step(made.handle, [0, 0])
    assert _code(info) == "episode_over", "stepping before the first reset"
    client.reset(made.handle, seed=3)
    with pytest.raises(JunctionError) as info:
        client.step(made.handle, [0])
    assert _code(info) == "bad_action", "one action for two envs"
    with pytest.raises(JunctionError) as info:
        client.step(made.handle, [0, 99])
    assert _code(info) == "bad_action", "an action outside Discrete(n)"
    with pytest.raises(JunctionError) as info:
        client.reset(made.handle, options={"no.such.key": 1})
    assert _code(info) == "bad_override"
    # Disabled autoreset: a finished env refuses steps until a reset names it (even when the
    # other envs are still running).
    batch = client.reset(made.handle, seed=3)
    for _ in range(made.spec.decision_steps + 1):
        go = batch.mask[:, 0, 1:].argmax(axis=1) + 1  # the first go profile that is offered
        actions = np.where(batch.mask[:, 0, 1:].any(axis=1), go, 0).astype(np.int32)
        batch = client.step(made.handle, actions.reshape(2, 1))
        if batch.terminated.any():
            break
    assert batch.terminated.any()
    finished = int(np.flatnonzero(batch.terminated[:, 0])[0])
    with pytest.raises(JunctionError) as info:
        client.step(made.handle, [0, 0])
    assert _code(info) == "episode_over"
    assert f"env {finished}" in info.value.message
    client.reset(made.handle, envs=np.flatnonzero(batch.terminated[:, 0]).tolist())
    client.step(made.handle, [0, 0])
    client.close_handle(made.handle)


def test_protocol_level_errors(client: Client) -> None:
    with pytest.raises(JunctionError) as info:
        client.request("no-such-command")
    assert _code(info) == "unknown_command"
    with pytest.raises(JunctionError) as info:
        client.request("scenarios", {"unexpected": 1})
    assert _code(info) == "malformed"
    with pytest.raises(JunctionError) as info:
        client.request("hello", {"v": 99})
    assert _code(info) == "unsupported_version"
    with pytest.raises(JunctionError) as info:
        client.request("close", {"handle": 123456})
    assert _code(info) == "unknown_handle"


def test_handles_belong_to_their_socket(server: Server, client: Client) -> None:
    made = client.make("t-junction-left")
    with server.client() as other, pytest.raises(JunctionError) as info:
        other.reset(made.handle)
    assert _code(info) == "unknown_handle"
    client.close_handle(made.handle)


def test_a_bad_frame_is_answered_and_harms_nobody(server: Server, client: Client) -> None:
    sock: zmq.Socket[Any] = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.endpoint)
    try:
        sock.send(b"\xc1 not msgpack")
        assert sock.poll(10_000), "the server did not answer a malformed frame"
        reply = unpack(sock.recv())
        assert reply["ok"] is False and reply["error"]["code"] == "malformed"
        sock.send(msgpack.packb([1, 2, 3]))
        assert sock.poll(10_000)
        assert unpack(sock.recv())["error"]["code"] == "malformed"
    finally:
        sock.close()
    assert client.hello().protocol == 1


def test_nothing_at_the_endpoint_times_out(tmp_path: Path) -> None:
    started = time.monotonic()
    with pytest.raises(RequestTimeout, match="no reply to 'hello'"):
        Client(f"ipc://{tmp_path}/nobody.sock", timeout=0.5)
    assert time.monotonic() - started < 5


def test_a_stalled_server_times_out_and_late_replies_are_dropped(own_server: Server) -> None:
    assert own_server.pid is not None
    with own_server.client(timeout=30) as client:
        made = client.make("t-junction-left")
        client.reset(made.handle, seed=1)
        os.kill(own_server.pid, signal.SIGSTOP)
        try:
            started = time.monotonic()
            with pytest.raises(RequestTimeout):
                client.request("scenarios", timeout=0.5)
            assert time.monotonic() - started < 3
        finally:
            os.kill(own_server.pid, signal.SIGCONT)
        # The late answer to `scenarios` arrives first and is dropped, not taken for this one.
        batch = client.reset(made.handle, seed=1)
        assert batch.obs.shape[0] == 1


def test_a_dead_server_raises_server_gone_at_once(own_server: Server) -> None:
    assert own_server.pid is not None
    with own_server.client(timeout=60) as client:
        made = client.make("t-junction-left")
        client.reset(made.handle, seed=1)
        os.kill(own_server.pid, signal.SIGKILL)
        started = time.monotonic()
        with pytest.raises(ServerGone, match="has exited"):
            client.step(made.handle, [0])
        assert time.monotonic() - started < 5, "a dead server must not wait out the timeout"


def test_closed_client_refuses_requests(server: Server) -> None:
    client = server.client()
    client.close()
    client.close()
    assert client.closed
    with pytest.raises(RuntimeError, match="closed"):
        client.scenarios()


def test_requests_in_flight_are_answered_in_any_wait_order(client: Client) -> None:
    """Steps of two handles sent back to back and waited for in reverse order: each wait gets
    its own batch (the other's reply is kept), equal to the one a one-at-a-time client gets."""
    handles = [client.make("t-junction-left", num_envs=4, seed=s).handle for s in (3, 4)]
    for h in handles:
        client.reset(h)
    zeros = np.zeros((4, 1), dtype=np.int32)
    pending = [client.step_async(h, zeros) for h in handles]
    # An error in flight between them raises at its own wait and disturbs neither.
    bad = client.step_async(handles[0], np.zeros((3, 1), dtype=np.int32))
    later = client.step_async(handles[1], zeros)
    with pytest.raises(JunctionError) as info:
        client.step_wait(bad)
    assert _code(info) == "bad_action"
    batches = [client.step_wait(p) for p in reversed(pending)][::-1]
    second = client.step_wait(later)
    with pytest.raises(ValueError, match="no request"):
        client.step_wait(pending[0])  # each reply is waited for once
    for h in handles:
        client.close_handle(h)
    # The same steps one at a time.
    for k, s in enumerate((3, 4)):
        h = client.make("t-junction-left", num_envs=4, seed=s).handle
        client.reset(h)
        one = client.step(h, zeros)
        assert np.array_equal(one.obs, batches[k].obs)
        assert np.array_equal(one.reward, batches[k].reward)
        if k == 1:
            two = client.step(h, zeros)
            assert np.array_equal(two.obs, second.obs)
        client.close_handle(h)
