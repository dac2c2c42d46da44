"""Security defaults of `junction serve`: loopback only unless asked, an optional shared-secret
token required before any other command, and idle clients' handles freed."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq

from junction_gym.server import free_tcp_port as free_port


class Peer:
    def __init__(self, endpoint: str) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)

    def call(self, msg: dict[str, Any], timeout_ms: int = 5000) -> dict[str, Any]:
        self.sock.send(msgpack.packb(msg, use_bin_type=True))
        assert self.sock.poll(timeout_ms), f"no reply to {msg['cmd']}"
        reply: dict[str, Any] = msgpack.unpackb(self.sock.recv(), raw=False)
        return reply

    def close(self) -> None:
        self.sock.close(0)


def start(binary: Path, *args: str) -> tuple[subprocess.Popen[bytes], str]:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [str(binary), "serve", "--endpoint", endpoint, "--log-level", "warn", *args],
        stderr=subprocess.PIPE,
    )
    probe = Peer(endpoint)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        probe.sock.send(msgpack.packb({"cmd": "scenarios"}, use_bin_type=True))
        if probe.sock.poll(200):
            probe.sock.recv()
            break
    else:
        proc.kill()
        pytest.fail("server did not answer")
    probe.close()
    return proc, endpoint


@pytest.fixture
def stop() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        p.terminate()
        p.wait(timeout=10)


def test_non_loopback_endpoint_needs_allow_remote(junction_bin: Path) -> None:
    out = subprocess.run(
        [str(junction_bin), "serve", "--endpoint", f"tcp://0.0.0.0:{free_port()}"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode != 0
    assert "--allow-remote" in out.stderr and "security.md" in out.stderr


def test_allow_remote_binds_every_interface(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [str(junction_bin), "serve", "--endpoint", f"tcp://0.0.0.0:{port}", "--allow-remote"],
        stderr=subprocess.DEVNULL,
    )
    stop.append(proc)
    peer = Peer(f"tcp://127.0.0.1:{port}")
    for _ in range(50):
        peer.sock.send(msgpack.packb({"cmd": "hello"}, use_bin_type=True))
        if peer.sock.poll(200):
            assert msgpack.unpackb(peer.sock.recv())["ok"]
            break
    else:
        pytest.fail("no answer on loopback from a server bound to 0.0.0.0")
    peer.close()


def test_a_client_without_the_token_is_refused(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    proc, endpoint = start(junction_bin, "--token", "s3cret")
    stop.append(proc)
    stranger = Peer(endpoint)
    refused = stranger.call({"cmd": "make", "scenario": "t-junction-left"})
    assert refused["ok"] is False and refused["error"]["code"] == "unauthorized"
    wrong = stranger.call({"cmd": "hello", "token": "guess"})
    assert wrong["error"]["code"] == "unauthorized"
    still = stranger.call({"cmd": "make", "scenario": "t-junction-left"})
    assert still["error"]["code"] == "unauthorized"

    friend = Peer(endpoint)
    assert friend.call({"cmd": "hello", "token": "s3cret"})["ok"]
    made = friend.call({"cmd": "make", "scenario": "t-junction-left"})
    assert made["ok"], made
    assert friend.call({"cmd": "reset", "handle": made["handle"]})["ok"]
    # Being authorised is per connection: the stranger is still refused.
    assert stranger.call({"cmd": "scenarios"})["error"]["code"] == "unauthorized"
    stranger.close()
    friend.close()


def test_token_from_the_environment(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("JUNCTION_TOKEN", "from-env")
    proc, endpoint = start(junction_bin)
    stop.append(proc)
    peer = Peer(endpoint)
    assert peer.call({"cmd": "make", "scenario": "t-junction-left"})["error"]["code"] == (
        "unauthorized"
    )
    assert peer.call({"cmd": "hello", "token": "from-env"})["ok"]
    assert peer.call({"cmd": "make", "scenario": "t-junction-left"})["ok"]
    peer.close()


def test_idle_clients_lose_their_handles(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    proc, endpoint = start(junction_bin, "--max-envs", "2", "--idle-timeout", "1")
    stop.append(proc)
    idle = Peer(endpoint)
    made = idle.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 2})
    assert made["ok"]
    other = Peer(endpoint)
    full = other.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 2})
    assert full["error"]["code"] == "limit_exceeded"
    time.sleep(2.5)  # the idle client stays connected but silent
    assert other.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 2})["ok"]
    gone = idle.call({"cmd": "reset", "handle": made["handle"]})
    assert gone["error"]["code"] == "unknown_handle"
    idle.close()
    other.close()
