"""Security defaults of `junction serve`: loopback only unless asked, an optional shared-secret
token checked in the handshake before any request is read, limits on connections, and idle
clients' handles freed."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq

from junction_gym.server import free_tcp_port as free_port


class Peer:
    def __init__(self, endpoint: str, token: str | None = None) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if token is not None:  # the PLAIN mechanism, the token as its password
            self.sock.plain_username = b"pytest"
            self.sock.plain_password = token.encode()
        self.sock.connect(endpoint)

    def call(self, msg: dict[str, Any], timeout_ms: int = 5000) -> dict[str, Any]:
        self.sock.send(msgpack.packb(msg, use_bin_type=True))
        assert self.sock.poll(timeout_ms), f"no reply to {msg['cmd']}"
        reply: dict[str, Any] = msgpack.unpackb(self.sock.recv(), raw=False)
        return reply

    def close(self) -> None:
        self.sock.close(0)


def start(
    binary: Path, *args: str, token: str | None = None, **popen: Any
) -> tuple[subprocess.Popen[bytes], str]:
    """A server on a free loopback port, answering; `token` is what the probe gives."""
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    if token is None and "--token" in args:
        token = args[args.index("--token") + 1]
    proc = subprocess.Popen(
        [str(binary), "serve", "--endpoint", endpoint, "--log-level", "warn", *args],
        stderr=subprocess.PIPE,
        **popen,
    )
    probe = Peer(endpoint, token)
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
    """The token is the PLAIN password, checked in the handshake: a connection without it, or
    with another one, gets no request read at all, and the Python client says why at once."""
    from junction_gym import JunctionError
    from junction_gym.client import Client

    proc, endpoint = start(junction_bin, "--token", "s3cret")
    stop.append(proc)
    for token in (None, "guess"):
        stranger = Peer(endpoint, token)
        stranger.sock.send(msgpack.packb({"cmd": "hello", "token": "s3cret"}))
        assert not stranger.sock.poll(1500), f"token={token!r}: no request is read"
        stranger.close()
    with pytest.raises(JunctionError, match="the token is wrong") as wrong:
        Client(endpoint, token="guess", timeout=10)
    assert wrong.value.code == "unauthorized"
    with pytest.raises(JunctionError, match="another security mechanism") as none:
        Client(endpoint, timeout=10)
    assert none.value.code == "unauthorized"

    friend = Client(endpoint, token="s3cret", timeout=10)
    assert friend.request("hello", {})["auth"] == "token"
    made = friend.make("t-junction-left")
    friend.reset(made.handle, seed=1)
    friend.close()


def test_token_from_the_environment(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("JUNCTION_TOKEN", "from-env")
    proc, endpoint = start(junction_bin, token="from-env")
    stop.append(proc)
    stranger = Peer(endpoint)
    stranger.sock.send(msgpack.packb({"cmd": "hello"}))
    assert not stranger.sock.poll(1000)
    stranger.close()
    peer = Peer(endpoint, "from-env")
    assert peer.call({"cmd": "hello"})["auth"] == "token"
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


# ------------------------------------------------------------------------------------------------
# Hostile and careless peers (docs/security.md, "What one peer can cost"). Each test is bounded
# in time and fails on a server built on the pure-Rust zeromq 0.7.0 crate (commit 49fe50e).


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def alive_and_answering(proc: subprocess.Popen[bytes], endpoint: str) -> None:
    assert proc.poll() is None, f"the server exited {proc.returncode}"
    peer = Peer(endpoint)
    try:
        assert peer.call({"cmd": "hello"}, timeout_ms=3000)["ok"]
    finally:
        peer.close()


def zmtp_greeting() -> bytes:
    """A ZMTP 3.0 greeting for the NULL mechanism, as a client sends it."""
    return b"\xff" + b"\x00" * 8 + b"\x7f" + b"\x03\x00" + b"NULL".ljust(20, b"\x00") + b"\x00" * 32


def zmtp_ready(socket_type: bytes = b"DEALER") -> bytes:
    body = b"\x05READY" + b"\x0bSocket-Type" + len(socket_type).to_bytes(4, "big") + socket_type
    return b"\x04" + bytes([len(body)]) + body


def raw_connect(endpoint: str) -> socket.socket:
    host, port = endpoint.removeprefix("tcp://").rsplit(":", 1)
    s = socket.create_connection((host, int(port)), timeout=5)
    return s


def closed_by_peer(s: socket.socket, within: float) -> bool:
    """Whether the server closes the connection within `within` seconds (reading what it sends)."""
    s.settimeout(0.2)
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            if s.recv(65536) == b"":
                return True
        except TimeoutError:
            continue
        except OSError:
            return True
    return False


@pytest.mark.parametrize("when", ["before-handshake", "after-handshake"])
def test_a_huge_frame_header_is_refused_before_allocation(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]], when: str
) -> None:
    """A long-frame header announcing 1 TiB (a 73-byte attack before the handshake, or the same
    after a valid handshake): the server allocates nothing for it, closes that connection and
    keeps serving."""
    proc, endpoint = start(junction_bin)
    stop.append(proc)
    before = rss_mb(proc.pid)
    s = raw_connect(endpoint)
    s.sendall(zmtp_greeting())
    if when == "after-handshake":
        s.sendall(zmtp_ready())
    s.sendall(b"\x02" + (1 << 40).to_bytes(8, "big"))  # long data frame of 1 TiB
    assert closed_by_peer(s, within=3), "the connection is closed"
    s.close()
    alive_and_answering(proc, endpoint)
    assert rss_mb(proc.pid) < before + 50


def test_a_peer_that_never_reads_costs_bounded_memory(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """A peer floods the largest replies the server allows (2048 x 2048 renders, 12.6 MB each)
    for a minute and never reads: the server's RSS stays within its steady state plus the
    per-peer queue (16 replies), another client keeps its latency (the renders are drawn off the
    serving loop), and one warning is logged for the peer. After `--send-timeout` the peer's
    handles are freed, so its later renders are answered (and dropped) as `unknown_handle`."""
    proc, endpoint = start(junction_bin, "--threads", "1")
    stop.append(proc)
    ctx = zmq.Context.instance()
    deaf = ctx.socket(zmq.DEALER)
    deaf.setsockopt(zmq.LINGER, 0)
    deaf.setsockopt(zmq.RCVHWM, 1)
    deaf.setsockopt(zmq.RCVBUF, 4096)
    deaf.connect(endpoint)
    deaf.send(msgpack.packb({"cmd": "make", "scenario": "t-junction-left"}))
    assert deaf.poll(5000)
    handle = msgpack.unpackb(deaf.recv())["handle"]
    good = Peer(endpoint)
    steady = rss_mb(proc.pid)
    render = msgpack.packb({"cmd": "render", "handle": handle, "width": 2048, "height": 2048})
    t_end = time.monotonic() + 60
    worst_latency = 0.0
    peak = steady
    hellos = 0
    while time.monotonic() < t_end:
        for _ in range(4):
            with contextlib.suppress(zmq.Again):
                deaf.send(render, zmq.NOBLOCK)
        t0 = time.monotonic()
        assert good.call({"cmd": "hello"}, timeout_ms=5000)["ok"]
        worst_latency = max(worst_latency, time.monotonic() - t0)
        hellos += 1
        peak = max(peak, rss_mb(proc.pid))
        time.sleep(0.05)
    deaf.close(0)
    good.close()
    reply_mb = 2048 * 2048 * 3 / 1e6
    assert peak < steady + 18 * reply_mb + 64, f"RSS {steady:.0f} -> {peak:.0f} MB"
    # The renders run off the serving loop: the good client waits for none of them (the bound
    # leaves room for a loaded two-core machine).
    assert worst_latency < 1.0, f"a working client waited {worst_latency:.2f} s"
    assert hellos > 100, f"only {hellos} requests answered in a minute"
    proc.terminate()
    _, err = proc.communicate(timeout=10)
    assert err.decode().count("not reading its replies") == 1, err.decode()[-2000:]


def test_handles_of_peers_that_vanish_while_the_server_is_busy_are_freed(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """2,000 clients each hold an env and vanish at once while the server runs a long reset:
    every env is freed (none is left to an event queue that overflowed)."""
    n = 2000
    proc, endpoint = start(
        junction_bin,
        "--max-envs",
        str(n + 64),
        "--reserved-envs",
        "0",
        "--threads",
        "1",
        "--max-connections",
        str(n + 64),
    )
    stop.append(proc)
    ctx = zmq.Context()
    ctx.setsockopt(zmq.LINGER, 0)
    ctx.set(zmq.MAX_SOCKETS, n + 100)
    try:
        busy = ctx.socket(zmq.DEALER)
        busy.connect(endpoint)
        heavy = {"cmd": "make", "scenario": "t-junction-left", "num_envs": 64}
        heavy["overrides"] = {"time.warmup": 1500.0}
        busy.send(msgpack.packb(heavy))
        assert busy.poll(5000)
        made = msgpack.unpackb(busy.recv())
        assert made["ok"], made
        peers = []
        for _ in range(n // 100):
            batch = [ctx.socket(zmq.DEALER) for _ in range(100)]
            for p in batch:
                p.connect(endpoint)
                p.send(msgpack.packb({"cmd": "make", "scenario": "t-junction-left"}))
            for p in batch:
                assert p.poll(10_000), "make answered"
                assert msgpack.unpackb(p.recv())["ok"]
            peers += batch
        busy.send(msgpack.packb({"cmd": "reset", "handle": made["handle"]}))
        time.sleep(0.1)  # the reset is running
        for p in peers:
            p.close(0)
        assert busy.poll(30_000), "the reset is answered"
        busy.recv()
        probe = ctx.socket(zmq.DEALER)
        probe.connect(endpoint)
        deadline = time.monotonic() + 10
        while True:
            probe.send(msgpack.packb({"cmd": "make", "scenario": "t-junction-left", "num_envs": n}))
            assert probe.poll(5000)
            reply = msgpack.unpackb(probe.recv())
            if reply["ok"]:
                break
            assert reply["error"]["code"] == "limit_exceeded", reply
            assert time.monotonic() < deadline, f"envs of vanished peers still held: {reply}"
            time.sleep(0.25)
    finally:
        ctx.destroy(linger=0)


def test_a_costly_request_is_refused_before_any_work(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """64 envs warming up for an hour of traffic at dt 0.01 (a minute of CPU at the time this
    was found) and a 4096 x 4096 render are refused with limit_exceeded at once. An episode
    start is costed by what it simulates: the warm-up with `env.start = "warm-up"`, the
    settling with the placed start."""
    proc, endpoint = start(junction_bin)
    stop.append(proc)
    peer = Peer(endpoint)
    hour = {"time.warmup": 3600.0, "time.dt": 0.01, "env.start": "warm-up"}
    costly = {
        "cmd": "make",
        "id": 4,
        "scenario": "t-junction-left",
        "num_envs": 64,
        "overrides": hour,
    }
    t0 = time.monotonic()
    r = peer.call(costly, timeout_ms=3000)
    assert r["ok"] is False and r["error"]["code"] == "limit_exceeded", r
    assert r["id"] == 4 and "max_request_cost" in r["error"]["message"]
    # 360,000 warm-up steps, 60,000 of waiting for a go at most, a 100-step trial.
    assert "64 envs x 420100 world steps" in r["error"]["message"], r
    assert time.monotonic() - t0 < 1
    # Placed, the same road settles for 30 s (3,000 steps) instead.
    placed = {**hour, "env.start": "placed"}
    r = peer.call({**costly, "num_envs": 512, "overrides": placed}, timeout_ms=3000)
    assert "512 envs x 63100 world steps" in r["error"]["message"], r
    # The same through reset options on a cheap handle.
    made = peer.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 64})
    assert made["ok"]
    opts = hour
    r = peer.call({"cmd": "reset", "handle": made["handle"], "options": opts}, timeout_ms=3000)
    assert r["error"]["code"] == "limit_exceeded", r
    r = peer.call({"cmd": "render", "handle": made["handle"], "width": 4096, "height": 4096})
    assert r["error"]["code"] == "limit_exceeded", r
    peer.close()


def terminates_within_a_second(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM, then the server must be gone within a second."""
    t0 = time.monotonic()
    proc.terminate()
    proc.wait(timeout=5)
    assert time.monotonic() - t0 < 1.0, f"stopped after {time.monotonic() - t0:.2f} s"


def answered_meanwhile(
    busy: Peer, ask: Callable[[], None], limit_s: float, pause_s: float = 0.0
) -> tuple[float, int]:
    """Runs `ask` (another client's request, asserting its reply) until `busy` has a reply
    waiting; each must come back within 0.5 s. Returns the seconds waited and the count."""
    t0 = time.monotonic()
    answered = 0
    while not busy.sock.poll(0):
        t = time.monotonic()
        ask()
        assert time.monotonic() - t < 0.5, f"a request waited {time.monotonic() - t:.2f} s"
        answered += 1
        assert time.monotonic() - t0 < limit_s
        time.sleep(pause_s)
    return time.monotonic() - t0, answered


def test_sigterm_stops_the_server_within_a_second_during_a_long_request(
    junction_bin: Path,
) -> None:
    proc, endpoint = start(junction_bin, "--threads", "1")
    try:
        peer = Peer(endpoint)
        slow = {"cmd": "make", "scenario": "t-junction-left", "num_envs": 64}
        slow["overrides"] = {"time.warmup": 3000.0}
        made = peer.call(slow)
        assert made["ok"], made
        peer.sock.send(msgpack.packb({"cmd": "reset", "handle": made["handle"]}))
        time.sleep(0.3)  # the reset (seconds of warm-up) is running
        terminates_within_a_second(proc)
        peer.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_decoding_is_bounded_by_the_message(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """A 60 MB request under the 64 MiB limit (an overrides array of small integers) and a step
    whose actions are a 4-million-entry list are refused quickly, without the server's memory
    growing by more than a fraction of their size."""
    proc, endpoint = start(junction_bin)
    stop.append(proc)
    peer = Peer(endpoint)
    made = peer.call({"cmd": "make", "scenario": "t-junction-left"})
    base = rss_mb(proc.pid)
    big = msgpack.packb(
        {"cmd": "make", "scenario": "t-junction-left", "overrides": {"x": [1] * 60_000_000}}
    )
    assert 59e6 < len(big) < 64 << 20
    peer.sock.send(big)
    assert peer.sock.poll(5000), "answered within 5 s"
    r = msgpack.unpackb(peer.sock.recv())
    assert r["ok"] is False and r["error"]["code"] == "limit_exceeded", r
    peer.sock.send(
        msgpack.packb({"cmd": "step", "handle": made["handle"], "actions": [0] * 4_000_000})
    )
    assert peer.sock.poll(5000)
    r = msgpack.unpackb(peer.sock.recv())
    assert r["error"]["code"] == "limit_exceeded", r
    # libzmq keeps the received message until it is answered: at most its size, no more.
    assert rss_mb(proc.pid) < base + 2 * 64 + 32, f"{base:.0f} -> {rss_mb(proc.pid):.0f} MB"
    peer.close()


def test_a_live_ipc_socket_is_never_taken_over(
    junction_bin: Path, tmp_path: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    path = tmp_path / "j.sock"
    endpoint = f"ipc://{path}"
    first = subprocess.Popen(
        [str(junction_bin), "serve", "--endpoint", endpoint, "--log-level", "warn"],
        stderr=subprocess.PIPE,
    )
    stop.append(first)
    peer = Peer(endpoint)
    assert peer.call({"cmd": "hello"}, timeout_ms=10_000)["ok"]
    second = subprocess.run(
        [str(junction_bin), "serve", "--endpoint", endpoint, "--log-level", "warn"],
        capture_output=True,
        timeout=10,
    )
    assert second.returncode != 0
    assert "another process is listening" in second.stderr.decode(), second.stderr.decode()
    # The first server is untouched and still reachable, by a new client too.
    assert path.is_socket()
    assert peer.call({"cmd": "hello"})["ok"]
    peer.close()
    alive_and_answering(first, endpoint)


def test_a_routing_id_gives_a_tokenless_peer_nothing(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """A tokenless connection that claims the routing id of an authorised client gets nothing
    done, while that client is connected and after it left (its handshake fails first)."""
    proc, endpoint = start(junction_bin, "--token", "s3cret")
    stop.append(proc)
    ctx = zmq.Context.instance()

    def peer(identity: bytes, token: str | None) -> zmq.Socket[bytes]:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.ROUTING_ID, identity)
        if token is not None:
            s.plain_username, s.plain_password = b"u", token.encode()
        s.connect(endpoint)
        return s

    def call(s: zmq.Socket[bytes], msg: dict[str, Any], timeout_ms: int = 1500) -> Any:
        s.send(msgpack.packb(msg))
        return msgpack.unpackb(s.recv()) if s.poll(timeout_ms) else None

    victim = peer(b"victim-id", "s3cret")
    assert call(victim, {"cmd": "hello"}, 5000)["ok"]
    made = call(victim, {"cmd": "make", "scenario": "t-junction-left"})
    assert made["ok"]
    mallory = peer(b"victim-id", None)
    assert call(mallory, {"cmd": "close", "handle": made["handle"]}) is None
    mallory.close(0)
    assert call(victim, {"cmd": "reset", "handle": made["handle"]})["ok"], "the handle is intact"
    victim.close(0)
    time.sleep(0.2)
    mallory = peer(b"victim-id", "wrong")
    assert call(mallory, {"cmd": "make", "scenario": "t-junction-left"}) is None
    mallory.close(0)


def test_curve_encrypts_and_admits_only_listed_keys(junction_bin: Path, tmp_path: Path) -> None:
    """End to end: `junction keygen`, `serve --curve-secret --curve-authorized`, the Python
    client with `curve=`; an unlisted key and a plain connection get nothing."""
    from junction_gym import JunctionError
    from junction_gym.client import Client

    for name in ("server", "alice", "mallory"):
        subprocess.run([str(junction_bin), "keygen", str(tmp_path / name)], check=True, timeout=10)
    assert (tmp_path / "alice.key_secret").stat().st_mode & 0o077 == 0, "secret files are private"
    authorized = tmp_path / "authorized"
    authorized.mkdir()
    (authorized / "alice.key").write_bytes((tmp_path / "alice.key").read_bytes())
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [
            str(junction_bin),
            "serve",
            "--endpoint",
            endpoint,
            "--log-level",
            "warn",
            "--curve-secret",
            str(tmp_path / "server.key_secret"),
            "--curve-authorized",
            str(authorized),
        ],
        stderr=subprocess.PIPE,
    )
    server_key = tmp_path / "server.key"
    try:
        alice = Client(endpoint, timeout=10, curve=(server_key, tmp_path / "alice.key_secret"))
        assert alice.info is not None
        assert alice.request("hello", {})["auth"] == "curve"
        made = alice.make("t-junction-left", num_envs=2)
        alice.reset(made.handle, seed=3)
        alice.close()
        # The env classes take the same keys (curve=), as docs/python.md's multi-host example.
        from junction_gym import JunctionEnv, JunctionVectorEnv

        keys = (server_key, tmp_path / "alice.key_secret")
        env = JunctionEnv(endpoint=endpoint, curve=keys, timeout=10)
        env.reset(seed=1)
        env.step(0)
        env.close()
        venv = JunctionVectorEnv(2, endpoints=[endpoint, endpoint], curve=keys, timeout=10)
        venv.reset(seed=1)
        venv.step([0, 0])
        venv.close()
        with pytest.raises(ValueError, match="curve= needs endpoint="):
            JunctionEnv(curve=keys)
        with pytest.raises(JunctionError, match="CURVE key is not authorised") as refused:
            Client(endpoint, timeout=10, curve=(server_key, tmp_path / "mallory.key_secret"))
        assert refused.value.code == "unauthorized"
        plain = Peer(endpoint)
        plain.sock.send(msgpack.packb({"cmd": "hello"}))
        assert not plain.sock.poll(1500), "a connection without CURVE gets no reply"
        plain.close()
        # The server's ZMTP greeting names the CURVE mechanism.
        s = raw_connect(endpoint)
        s.sendall(zmtp_greeting()[:11])  # signature and major version: the server sends the rest
        greeting = b""
        while len(greeting) < 64:
            chunk = s.recv(64 - len(greeting))
            assert chunk, "the server closed the connection before its greeting"
            greeting += chunk
        s.close()
        assert greeting[12:32].rstrip(b"\x00") == b"CURVE"
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert "not authorised" in err.decode(), err.decode()[-2000:]


def test_keygen_refuses_to_overwrite(junction_bin: Path, tmp_path: Path) -> None:
    key = tmp_path / "k"
    subprocess.run([str(junction_bin), "keygen", str(key)], check=True, timeout=10)
    again = subprocess.run([str(junction_bin), "keygen", str(key)], capture_output=True, timeout=10)
    assert again.returncode != 0 and b"must not exist" in again.stderr


def test_other_clients_are_answered_while_a_large_request_runs(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """A valid reset of seconds of warm-up runs off the serving loop: another client's requests
    are answered meanwhile, and the first client's next request still comes back after its
    reset's reply."""
    proc, endpoint = start(junction_bin, "--threads", "1")
    stop.append(proc)
    big, other = Peer(endpoint), Peer(endpoint)
    slow = {"cmd": "make", "scenario": "t-junction-left", "num_envs": 64}
    # The full warm-up (the placed start would make this reset cheap): 64 × 3600 s of traffic,
    # about 1.2 M world steps, well inside the default max_request_cost of 16 M.
    slow["overrides"] = {"time.warmup": 3600.0, "env.start": "warm-up"}
    made = big.call(slow)
    assert made["ok"], made
    small = other.call({"cmd": "make", "scenario": "t-junction-left"})
    assert other.call({"cmd": "reset", "handle": small["handle"]})["ok"]
    big.sock.send(msgpack.packb({"cmd": "reset", "id": 1, "handle": made["handle"]}))
    big.sock.send(msgpack.packb({"cmd": "hello", "id": 2}))

    def step() -> None:
        r = other.call({"cmd": "step", "handle": small["handle"], "actions": [0]}, timeout_ms=3000)
        assert r["ok"] or r["error"]["code"] == "episode_over", r

    took, answered = answered_meanwhile(big, step, limit_s=60)
    first = msgpack.unpackb(big.sock.recv())
    assert first["id"] == 1 and first["ok"], "the reset's reply comes first"
    assert big.sock.poll(5000)
    assert msgpack.unpackb(big.sock.recv())["id"] == 2
    assert took > 0.3 and answered >= 3, f"the reset took {took:.2f} s; {answered} steps meanwhile"
    big.close()
    other.close()


def test_a_step_whose_episodes_all_end_does_not_hold_the_server(
    junction_bin: Path,
) -> None:
    """A step that ends all 64 episodes of a handle with an hour of warm-up each at dt 0.1
    (same-step autoreset, a one-decision trial) restarts them off the serving loop: another
    client's steps
    are answered meanwhile, the step's reply still comes before its client's next one, every
    env is restarted in it, and SIGTERM during such a step stops the server within a second."""
    proc, endpoint = start(junction_bin, "--threads", "1")
    try:
        big, other = Peer(endpoint), Peer(endpoint)
        slow = {"cmd": "make", "scenario": "t-junction-left", "num_envs": 64}
        slow["autoreset"] = "same-step"
        slow["overrides"] = {
            "time.warmup": 3600.0,
            "env.start": "warm-up",
            "time.decision_steps": 1,
            "time.dt": 0.1,
        }
        made = big.call(slow)
        assert made["ok"], made
        handle = made["handle"]
        assert big.call({"cmd": "reset", "handle": handle}, timeout_ms=120_000)["ok"]
        small = other.call({"cmd": "make", "scenario": "t-junction-left"})
        assert other.call({"cmd": "reset", "handle": small["handle"]})["ok"]
        wait = {"cmd": "step", "handle": handle, "actions": bytes(4 * 64)}
        big.sock.send(msgpack.packb({**wait, "id": 1}))
        big.sock.send(msgpack.packb({"cmd": "hello", "id": 2}))

        def step() -> None:
            r = other.call({"cmd": "step", "handle": small["handle"], "actions": [0]})
            assert r["ok"] or r["error"]["code"] == "episode_over", r

        took, answered = answered_meanwhile(big, step, limit_s=120)
        first = msgpack.unpackb(big.sock.recv())
        assert first["id"] == 1 and first["ok"], first
        assert sorted(i["env"] for i in first["infos"] if i["reset"]) == list(range(64))
        assert big.sock.poll(5000)
        assert msgpack.unpackb(big.sock.recv())["id"] == 2
        assert took > 0.3 and answered >= 3, f"the step took {took:.2f} s; {answered} steps"
        # The next step ends and restarts them all again: SIGTERM in the middle of it.
        big.sock.send(msgpack.packb(wait))
        time.sleep(0.3)
        assert not big.sock.poll(0), "the step is still running"
        terminates_within_a_second(proc)
        big.close()
        other.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_make_that_builds_long_does_not_hold_the_server(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """An hour of warm-up at dt 0.01 makes an env's road precompute a long free-flow profile
    (seconds): the `make` is built off the serving loop, other clients are answered meanwhile,
    and its handle works once it is made."""
    proc, endpoint = start(junction_bin, "--threads", "1")
    stop.append(proc)
    big, other = Peer(endpoint), Peer(endpoint)
    long = {"cmd": "make", "id": 1, "scenario": "t-junction-left"}
    long["overrides"] = {"time.warmup": 3600.0, "time.dt": 0.01}
    big.sock.send(msgpack.packb(long))

    def hello() -> None:
        assert other.call({"cmd": "hello"})["ok"]

    took, answered = answered_meanwhile(big, hello, limit_s=60, pause_s=0.01)
    made = msgpack.unpackb(big.sock.recv())
    assert made["ok"] and made["id"] == 1, made
    assert took > 0.3 and answered >= 3, f"the make took {took:.2f} s; {answered} hellos"
    assert big.call({"cmd": "close", "handle": made["handle"]})["ok"]
    big.close()
    other.close()


def crawling_scenario(repo_root: Path) -> str:
    """t-junction-left with the shield off and an ego target speed of 1e-9 m/s (finding 1 of
    issue 30): a go never clears the junction."""
    text = (repo_root / "scenarios" / "t-junction-left.toml").read_text()
    text = text.replace("target_speed = 8.0", "target_speed = 1e-9", 1)
    text = text.replace("enabled = true", "enabled = false", 1)
    return text.replace('name = "t-junction-left"', 'name = "crawl"', 1)


def test_a_go_that_never_clears_ends_within_its_bound(
    junction_bin: Path, repo_root: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """The fast-forwarded go of an ego that never reaches its target speed used to run on the
    serving loop for ever: it ends as a timeout after `time.max_go_steps` world steps (10,000
    by default; 2,000 here), within seconds, and another client is answered meanwhile."""
    proc, endpoint = start(junction_bin, "--threads", "1")
    stop.append(proc)
    peer, other = Peer(endpoint), Peer(endpoint)
    for bound in (None, 2000):
        make: dict[str, Any] = {"cmd": "make", "toml": crawling_scenario(repo_root)}
        if bound is not None:
            make["overrides"] = {"time.max_go_steps": bound}
        made = peer.call(make)
        assert made["ok"], made
        reset = peer.call({"cmd": "reset", "handle": made["handle"], "seed": 1})
        assert reset["ok"], reset
        go = {"cmd": "step", "id": 9, "handle": made["handle"], "actions": [1]}
        peer.sock.send(msgpack.packb(go))

        def hello() -> None:
            assert other.call({"cmd": "hello"}, timeout_ms=2000)["ok"]

        answered_meanwhile(peer, hello, limit_s=10)
        r = msgpack.unpackb(peer.sock.recv())
        assert r["ok"] and r["id"] == 9, r
        episode = r["infos"][0]["agents"][0]["episode"]
        assert episode["outcome"] == "timeout" and episode["time_to_go"] == 0, episode
        # Warm-up and wait before the go, then exactly the bound after it.
        before = episode["env_steps"] - (bound or 10_000)
        assert 0 < before <= 150 + 3000, episode
        assert peer.call({"cmd": "close", "handle": made["handle"]})["ok"]
    peer.close()
    other.close()


def test_an_options_reset_that_rebuilds_every_env_is_cut_within_its_budget(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """Finding 3 of issue 30: reset options of an hour of warm-up at dt 0.01 (counted as 100
    world steps per env) rebuild every env's road and free-flow profile, about 0.5 s and 6 MB
    each (67 s and 1.5 GB for 256 envs). The rebuild is metered against each env's share of
    `max_request_work` before it is built: the reset is cut at once, names all 256 envs, the
    server's RSS stays within 100 MB of where it was, and a plain reset makes the handle whole."""
    proc, endpoint = start(junction_bin)
    stop.append(proc)
    peer = Peer(endpoint)
    hello = peer.call({"cmd": "hello"})
    assert hello["limits"]["max_request_work"] == 1_000_000_000
    made = peer.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 256})
    assert made["ok"], made
    handle = made["handle"]
    assert peer.call({"cmd": "reset", "handle": handle}, timeout_ms=30_000)["ok"]
    before = rss_mb(proc.pid)
    options = {
        "time.warmup": 3600.0,
        "time.dt": 0.01,
        "time.settle": 0.0,
        "time.max_start_wait": 0.0,
        "sensing.warmup": 0.0,
    }
    r = peer.call({"cmd": "reset", "handle": handle, "options": options}, timeout_ms=20_000)
    assert r["ok"] is False and r["error"]["code"] == "limit_exceeded", r
    assert r["error"]["envs"] == list(range(256)), r
    assert "max_request_work" in r["error"]["message"], r
    assert rss_mb(proc.pid) - before < 100, f"RSS {before:.0f} -> {rss_mb(proc.pid):.0f} MB"
    refused = peer.call({"cmd": "step", "handle": handle, "actions": bytes(4 * 256)})
    assert refused["error"]["code"] == "episode_over", refused
    assert "reset it" in refused["error"]["message"], refused
    assert peer.call({"cmd": "reset", "handle": handle}, timeout_ms=30_000)["ok"]
    assert peer.call({"cmd": "step", "handle": handle, "actions": bytes(4 * 256)})["ok"]
    peer.close()


def test_oversized_scenarios_are_refused_before_anything_is_built(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """Findings 4 and 5 of issue 30: a 10 km road sensed over 5 km at density 1 with 100 IDM
    sub-steps per step (a 4-env reset held the server 40 s) and 1000 observation bins (a
    197 MB step reply) are refused by `make` at once with limit_exceeded naming the field and
    the flag, and the server's RSS does not grow; a server started with a smaller
    --max-reply-bytes refuses a handle whose step reply would exceed it."""
    proc, endpoint = start(junction_bin, "--max-reply-bytes", "1000000")
    stop.append(proc)
    peer = Peer(endpoint)
    before = rss_mb(proc.pid)
    road = {
        "road.arm_length": 5000.0,
        "traffic.density": 1.0,
        "time.dt": 1.0,
        "traffic.idm.stepping": 0.01,
        "sensing.range": 5000.0,
    }
    for overrides, named in (
        (road, "--max-road-sensing"),
        ({"observation.bins": 1000}, "--max-bins"),
        ({"time.dt": 1.0, "traffic.idm.stepping": 0.01}, "--max-idm-sub-steps"),
    ):
        make = {"cmd": "make", "scenario": "t-junction-left", "num_envs": 4, "overrides": overrides}
        t0 = time.monotonic()
        r = peer.call(make, timeout_ms=3000)
        assert r["ok"] is False and r["error"]["code"] == "limit_exceeded", r
        assert named in r["error"]["message"], r
        assert time.monotonic() - t0 < 1
    # 2048 envs of 100 bins: a 5 MB step reply, above this server's 1 MB.
    wide = {"cmd": "make", "scenario": "t-junction-left", "num_envs": 2048}
    r = peer.call({**wide, "overrides": {"observation.bins": 100}})
    assert "--max-reply-bytes" in r["error"]["message"], r
    assert peer.call({**wide, "num_envs": 64})["ok"]
    assert rss_mb(proc.pid) - before < 50
    peer.close()


# ------------------------------------------------------------------------------------------------
# Authentication before the first frame and limits on connections (issue 30, point 5).


def flood_of_more_frames(endpoint: str, megabytes: int) -> int:
    """What finding 2's attacker did: a ZMTP handshake with the NULL mechanism, then one message
    of 1 MiB frames that all carry MORE, so libzmq holds them until a last frame that never
    comes. Returns the bytes sent before the server closed the connection."""
    frame = b"\\x03" + (1 << 20).to_bytes(8, "big") + b"\\x00" * (1 << 20)  # MORE | LONG
    sent = 0
    s = raw_connect(endpoint)
    try:
        s.sendall(zmtp_greeting() + zmtp_ready())
        for _ in range(megabytes):
            s.sendall(frame)
            sent += len(frame)
    except OSError:
        pass  # closed by the server
    finally:
        s.close()
    return sent


def test_a_tokenless_multipart_flood_costs_no_memory(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """Finding 2 of issue 30: with --token, a peer without it sent 104 MB of MORE frames and the
    server grew to 3.2 GB. Now its handshake fails before any frame is read: 100 MiB of them
    leave the server's RSS within a few MB of its steady state, and honest clients are
    answered."""
    proc, endpoint = start(junction_bin, "--token", "s3cret")
    stop.append(proc)
    honest = Peer(endpoint, "s3cret")
    made = honest.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 4})
    assert made["ok"]
    assert honest.call({"cmd": "reset", "handle": made["handle"]})["ok"]
    before = rss_mb(proc.pid)
    sent = [flood_of_more_frames(endpoint, 100) for _ in range(3)]
    after = rss_mb(proc.pid)
    assert after < before + 5, f"RSS {before:.1f} -> {after:.1f} MB after {sent} bytes sent"
    assert max(sent) < 100 << 20, f"the connection is closed at the handshake ({sent} bytes sent)"
    assert honest.call({"cmd": "step", "handle": made["handle"], "actions": [0] * 4})["ok"]
    honest.close()
    alive = Peer(endpoint, "s3cret")
    assert alive.call({"cmd": "hello"})["ok"]
    alive.close()


def low_fd_limit(n: int) -> Callable[[], None]:
    def limit() -> None:
        import resource

        resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))

    return limit


def test_tokenless_connections_do_not_lock_out_clients(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """Finding 8 of issue 30: at a 1024-descriptor limit, 1,100 tokenless PINGing connections
    locked new clients out, and nothing was logged. Here the server may open 512 descriptors
    and 700 connections come at once, half of them handshaken with the NULL mechanism and
    PINGing, half silent: the first fail their handshake, the silent ones beyond --max-pending
    are closed oldest first, a client with the token is served meanwhile, and the refusals are
    logged as one warning per burst, not one per connection."""
    from junction_gym.client import Client

    proc, endpoint = start(
        junction_bin,
        "--token",
        "s3cret",
        "--max-connections",
        "64",
        "--max-pending",
        "32",
        preexec_fn=low_fd_limit(512),
    )
    ping = b"\\x04\\x07\\x04PING\\x00\\x00"  # PING command, TTL 0, no context
    crowd: list[socket.socket] = []
    try:
        for i in range(700):
            s = raw_connect(endpoint)
            if i % 2 == 0:
                with contextlib.suppress(OSError):
                    s.sendall(zmtp_greeting() + zmtp_ready() + ping)
            crowd.append(s)
        client = Client(endpoint, token="s3cret", timeout=10)
        made = client.make("t-junction-left", num_envs=2)
        client.reset(made.handle, seed=1)
        client.close()
        still_open = sum(1 for s in crowd if not closed_by_peer(s, within=0.01))
    finally:
        for s in crowd:
            s.close()
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    log = err.decode()
    assert still_open <= 64, f"{still_open} of the crowd's connections are still open"
    warnings = log.count("refusing connections")
    assert 1 <= warnings <= 3, log[-3000:]
    assert "security mechanism" in log or "--max-pending" in log, log[-3000:]


def test_max_connections_refuses_the_newcomer_clearly(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """At --max-connections connections, a new one's first request is answered limit_exceeded
    (naming the flag) and it is closed; once a served client leaves, a newcomer is served."""
    from junction_gym import JunctionError
    from junction_gym.client import Client

    proc, endpoint = start(junction_bin, "--max-connections", "2")
    stop.append(proc)
    # The probe that `start` used has gone: two clients are served.
    served = [Client(endpoint, timeout=10) for _ in range(2)]
    with pytest.raises(JunctionError, match="--max-connections") as refused:
        Client(endpoint, timeout=10)
    assert refused.value.code == "limit_exceeded"
    served.pop().close()
    deadline = time.monotonic() + 10
    while True:
        try:
            served.append(Client(endpoint, timeout=10))
            break
        except JunctionError as e:
            assert e.code == "limit_exceeded" and time.monotonic() < deadline, e
            time.sleep(0.1)
    for c in served:
        c.make("t-junction-left")
        c.close()
    proc.terminate()
    _, err = proc.communicate(timeout=10)
    assert err.decode().count("refusing connections") >= 1


def test_an_abstract_ipc_endpoint_needs_a_token_or_curve(
    junction_bin: Path, stop: list[subprocess.Popen[bytes]]
) -> None:
    """Finding 11 of issue 30: `ipc://@name` (a Linux abstract socket, no file and so no file
    permissions) started with nothing guarding it. It is refused without --token or CURVE, and
    served with a token."""
    from junction_gym.client import Client

    endpoint = f"ipc://@junction-test-{free_port()}"
    refused = subprocess.run(
        [str(junction_bin), "serve", "--endpoint", endpoint],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert refused.returncode == 1
    assert "abstract" in refused.stderr and "--token" in refused.stderr, refused.stderr
    proc = subprocess.Popen(
        [str(junction_bin), "serve", "--endpoint", endpoint, "--token", "s3cret"],
        stderr=subprocess.DEVNULL,
    )
    stop.append(proc)
    client = Client(endpoint, token="s3cret", timeout=10)
    assert client.request("hello", {})["auth"] == "token"
    client.make("t-junction-left")
    client.close()
    assert not Path("@" + endpoint.removeprefix("ipc://@")).exists(), "no file is made"
