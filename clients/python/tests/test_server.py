"""junction_gym.Server: launching `junction serve`, readiness, and stopping it every way."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import junction_gym
from junction_gym import (
    BinaryNotFoundError,
    JunctionEnv,
    Server,
    ServerGone,
    ServerStartError,
)
from junction_gym import server as server_module


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _wait_gone(pid: int, seconds: float = 10.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if not _pid_alive(pid):
            return True
        time.sleep(0.05)
    return False


def test_starts_on_a_private_ipc_endpoint_and_stops_on_close(junction_bin: Path) -> None:
    srv = Server(binary=junction_bin)
    try:
        assert srv.endpoint.startswith("ipc://")
        assert srv.running and srv.pid is not None
        assert srv.info.protocol == junction_gym.PROTOCOL_VERSION
        assert srv.info.limits.max_envs_per_handle >= 256
        folder = srv.log_path.parent
        with srv.client() as client:
            names = {s.name for s in client.scenarios()}
        assert {"t-junction-left", "t-junction-right", "t-junction-two-egos"} <= names
    finally:
        srv.close()
    assert not srv.running
    assert not folder.exists(), "the server's temporary folder should be removed"
    assert srv.pid is not None and _wait_gone(srv.pid)
    srv.close()  # idempotent


def test_tcp_transport_and_context_manager(junction_bin: Path) -> None:
    with Server(binary=junction_bin, transport="tcp") as srv:
        assert srv.endpoint.startswith("tcp://127.0.0.1:")
        with srv.client() as client:
            assert client.hello().server.startswith("junction")
        pid = srv.pid
    assert pid is not None and _wait_gone(pid)


def test_explicit_endpoint(junction_bin: Path, tmp_path: Path) -> None:
    endpoint = f"ipc://{tmp_path}/explicit.sock"
    with Server(binary=junction_bin, endpoint=endpoint, threads=1) as srv:
        assert srv.endpoint == endpoint
        assert srv.info.threads == 1


def test_server_dies_with_its_parent(junction_bin: Path, tmp_path: Path) -> None:
    """A Python process that launched a server and is then SIGKILLed leaves no server behind."""
    script = textwrap.dedent(
        f"""
        import sys, time
        from junction_gym import Server
        srv = Server(binary={str(junction_bin)!r})
        print(srv.pid, srv.log_path.parent, flush=True)
        time.sleep(60)
        """
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL
    )
    try:
        assert parent.stdout is not None
        line = parent.stdout.readline()
        pid, folder = line.split()
        assert pid.isdigit(), f"the launcher printed {line!r}"
        child = int(pid)
        assert _pid_alive(child)
        parent.kill()
        parent.wait(timeout=10)
        if sys.platform.startswith("linux"):
            assert _wait_gone(child), "the server outlived the Python process that launched it"
        elif _pid_alive(child):  # pragma: no cover - no PDEATHSIG off Linux
            os.kill(child, 15)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        # Nobody is left to remove the launcher's temporary folder (the server's log).
        if "folder" in locals():
            shutil.rmtree(folder, ignore_errors=True)


def test_atexit_stops_the_server(junction_bin: Path) -> None:
    script = textwrap.dedent(
        f"""
        from junction_gym import Server
        srv = Server(binary={str(junction_bin)!r})
        print(srv.pid, flush=True)
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True
    )
    assert _wait_gone(int(done.stdout.strip()))


def test_missing_binary_says_what_to_do(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("JUNCTION_BIN", str(tmp_path / "no-such-junction"))
    with pytest.raises(BinaryNotFoundError) as info:
        Server()
    message = str(info.value)
    assert "JUNCTION_BIN" in message and "cargo build --release -p junction" in message
    # The envs launch a server when given no endpoint, so they say the same.
    with pytest.raises(BinaryNotFoundError, match="cargo build --release -p junction"):
        JunctionEnv()


def test_missing_binary_without_env_var(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("JUNCTION_BIN", raising=False)
    monkeypatch.delenv("CARGO_TARGET_DIR", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    # Search from outside any cargo workspace, as an installed package would.
    monkeypatch.setattr(
        server_module,
        "find_binary",
        lambda: junction_gym.find_binary(search_from=tmp_path),
    )
    with pytest.raises(BinaryNotFoundError) as info:
        Server()
    message = str(info.value)
    assert "Could not find the `junction` executable" in message
    assert "cargo build --release -p junction" in message
    assert "JUNCTION_BIN" in message


def _script(path: Path, body: str) -> Path:
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def test_a_server_that_exits_at_once_is_reported_with_its_output(tmp_path: Path) -> None:
    fake = _script(tmp_path / "junction", 'echo "no such subcommand: $1" >&2\nexit 3\n')
    started = time.monotonic()
    with pytest.raises(ServerStartError) as info:
        Server(binary=fake, transport="ipc", startup_timeout=20)
    assert time.monotonic() - started < 10, "an exited server must be noticed, not waited for"
    message = str(info.value)
    assert "exited with status 3" in message
    assert "no such subcommand: serve" in message


def test_a_server_that_never_answers_times_out(tmp_path: Path) -> None:
    fake = _script(tmp_path / "junction", "exec sleep 30\n")
    started = time.monotonic()
    with pytest.raises(ServerStartError, match="did not answer hello within 1 s"):
        Server(binary=fake, transport="ipc", startup_timeout=1.0)
    assert time.monotonic() - started < 10


def test_check_alive_after_the_server_is_killed(own_server: Server) -> None:
    own_server.check_alive()
    assert own_server.pid is not None
    os.kill(own_server.pid, 9)
    deadline = time.monotonic() + 10
    while own_server.running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert own_server.returncode == -9
    with pytest.raises(ServerGone, match="has exited with status -9"):
        own_server.check_alive()


def test_envs_without_an_endpoint_share_one_server() -> None:
    first = JunctionEnv()
    second = JunctionEnv("t-junction-right")
    try:
        shared = first._conn.server
        assert shared is not None and shared is second._conn.server
        pid = shared.pid
        assert pid is not None and shared.running
        first.close()
        assert shared.running, "the shared server stops only when its last env closes"
        second.reset(seed=1)
    finally:
        first.close()
        second.close()
    assert _wait_gone(pid)
    # A later env starts a fresh one.
    third = JunctionEnv()
    try:
        assert third._conn.server is not None and third._conn.server.pid != pid
    finally:
        third.close()
