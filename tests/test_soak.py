"""Soak test: 32 clients at once against one real server on loopback, each
on its own DEALER socket in its own thread, running mixed commands in waves; some vanish
mid-episode (close the socket without `close`). Bounded in time (about 45 s) and count.

Checked: every request gets its reply; the server's resident memory stays flat after warm-up;
the handles of vanished clients are freed (the server runs with a small `--max-envs`, which
leaked envs would exhaust within a few waves, and at the end one client can take all of them);
and a client that stays connected but goes silent loses its handles after `--idle-timeout`.
"""

from __future__ import annotations

import itertools
import random
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq

from junction_gym import Server

CLIENTS = 32
ENVS_PER_CLIENT = 2
# Room for every client's live envs plus those of vanished clients whose disconnect the server
# has not seen yet; a leak of ENVS_PER_CLIENT per vanished client exhausts it within a few waves.
MAX_ENVS = CLIENTS * ENVS_PER_CLIENT + 32
# Since every env job runs on a runner thread of its own (server/sched.rs), the first waves
# also grow the runners and glibc's per-thread malloc arenas (16 on 2 cores). The server gives
# free pages back after handles are freed, so RSS then moves between about 17 and 26 MiB from
# wave to wave (`pytest -s tests/test_soak.py -k soak_32` prints the series: 16-26 MiB over
# 100 waves, its troughs drifting up some 50 kB a wave).
WARMUP_WAVES = 10
MAX_WAVES = 100
TIME_BUDGET_S = 30.0
RECV_TIMEOUT_MS = 20_000
# Growth of the server's resident set allowed between the end of warm-up and the end.
RSS_GROWTH_LIMIT_KB = 16 * 1024
SCENARIOS = ["t-junction-left", "t-junction-two-egos"]


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS in /proc/PID/status")


@dataclass
class Tally:
    """Counts shared by the client threads (under `lock`)."""

    vanished: int = 0
    closed: int = 0
    retries: int = 0
    failures: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def fail(self, what: str) -> None:
        with self.lock:
            self.failures.append(what)


class Peer:
    """One client thread's connection; `vanish` drops it without closing its handles."""

    def __init__(self, ctx: zmq.Context[zmq.Socket[bytes]], endpoint: str, tally: Tally) -> None:
        self.ctx, self.endpoint, self.tally = ctx, endpoint, tally
        self.requests = self.replies = 0
        self.sock = self._connect()

    def _connect(self) -> zmq.Socket[bytes]:
        sock = self.ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, RECV_TIMEOUT_MS)
        sock.connect(self.endpoint)
        return sock

    def request(self, msg: dict[str, Any]) -> dict[str, Any]:
        self.requests += 1
        self.sock.send(msgpack.packb(msg))
        try:
            reply: dict[str, Any] = msgpack.unpackb(self.sock.recv())
        except zmq.Again:
            raise AssertionError(
                f"no reply to {msg.get('cmd')} within {RECV_TIMEOUT_MS} ms"
            ) from None
        self.replies += 1
        if reply.get("id") != msg.get("id"):
            raise AssertionError(f"reply id {reply.get('id')} for request id {msg.get('id')}")
        return reply

    def ok(self, msg: dict[str, Any]) -> dict[str, Any]:
        reply = self.request(msg)
        if reply.get("ok") is not True:
            raise AssertionError(f"{msg['cmd']} failed: {reply}")
        return reply

    def make(self, scenario: str, num_envs: int, seed: int) -> dict[str, Any]:
        """A make that waits out envs of vanished clients not yet freed (their disconnect is
        seen asynchronously); a leak makes it fail for good."""
        msg = {
            "cmd": "make",
            "v": 1,
            "id": seed,
            "scenario": scenario,
            "num_envs": num_envs,
            "seed": seed,
        }
        deadline = time.monotonic() + 5.0
        while True:
            reply = self.request(msg)
            if reply["ok"]:
                return reply
            if reply["error"]["code"] != "limit_exceeded" or time.monotonic() > deadline:
                raise AssertionError(f"make failed: {reply}")
            with self.tally.lock:
                self.tally.retries += 1
            time.sleep(0.05)

    def vanish(self) -> None:
        self.sock.close()
        self.sock = self._connect()

    def close(self) -> None:
        self.sock.close()


def random_offered(reply: dict[str, Any], rng: random.Random) -> bytes:
    mask = np.frombuffer(reply["mask"], dtype=np.uint8).reshape(reply["mask_shape"])
    active = np.frombuffer(reply["active"], dtype=np.uint8).reshape(mask.shape[:2])
    actions = np.zeros(mask.shape[:2], dtype="<i4")
    for idx in np.ndindex(*mask.shape[:2]):
        offered = np.flatnonzero(mask[idx])
        if active[idx] and offered.size:
            actions[idx] = rng.choice(offered.tolist())
    return actions.tobytes()


def episode(peer: Peer, rng: random.Random, wave: int, me: int) -> None:
    """One client's part of a wave: mixed commands, then close or vanish mid-episode."""
    seed = wave * 1000 + me
    if rng.random() < 0.5:
        peer.ok({"cmd": "hello", "v": 1, "id": seed, "client": f"soak-{me}"})
    if rng.random() < 0.2:
        peer.ok({"cmd": "scenarios", "v": 1, "id": seed})
    made = peer.make(rng.choice(SCENARIOS), ENVS_PER_CLIENT, seed)
    h = made["handle"]
    reply = peer.ok({"cmd": "reset", "v": 1, "id": seed, "handle": h})
    for k in range(rng.randint(1, 6)):
        step = {
            "cmd": "step",
            "v": 1,
            "id": seed + k,
            "handle": h,
            "actions": random_offered(reply, rng),
        }
        reply = peer.ok(step)
        if rng.random() < 0.1:
            bad = peer.request({"cmd": "step", "v": 1, "id": seed, "handle": h, "actions": [0]})
            assert bad["error"]["code"] == "bad_action", bad
    if rng.random() < 0.25:
        peer.vanish()  # mid-episode, the handle still open
        with peer.tally.lock:
            peer.tally.vanished += 1
        return
    peer.ok({"cmd": "close", "v": 1, "id": seed, "handle": h})
    gone = peer.request({"cmd": "step", "v": 1, "id": seed, "handle": h, "actions": [0] * 4})
    assert gone["error"]["code"] == "unknown_handle", gone
    with peer.tally.lock:
        peer.tally.closed += 1


@pytest.fixture(scope="module")
def server(junction_bin: Path) -> Iterator[Server]:
    s = Server(
        binary=junction_bin,
        transport="tcp",
        threads=2,
        log_level="warn",
        # No reserve for newcomers: the end fills the server from one client to prove the
        # vanished clients' envs were freed (the reserve is tested in test_fairness.py).
        args=["--max-envs", str(MAX_ENVS), "--reserved-envs", "0"],
    )
    try:
        yield s
    finally:
        s.close()


def test_soak_32_clients(server: Server) -> None:
    assert server.pid is not None
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    tally = Tally()
    peers = [Peer(ctx, server.endpoint, tally) for _ in range(CLIENTS)]
    rngs = [random.Random(1000 + i) for i in range(CLIENTS)]
    rss: list[int] = []
    start = time.monotonic()
    waves = 0
    try:
        while waves < MAX_WAVES and (
            waves < WARMUP_WAVES + 5 or time.monotonic() - start < TIME_BUDGET_S
        ):

            def run(i: int, wave: int = waves) -> None:
                try:
                    episode(peers[i], rngs[i], wave, i)
                except Exception as err:  # noqa: BLE001 - reported by the main thread
                    tally.fail(f"client {i} wave {wave}: {err!r}")

            threads = [threading.Thread(target=run, args=(i,)) for i in range(CLIENTS)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert not tally.failures, tally.failures[:5]
            assert server.running, "the server died"
            waves += 1
            rss.append(rss_kb(server.pid))
        elapsed = time.monotonic() - start
        requests = sum(p.requests for p in peers)
        missing = requests - sum(p.replies for p in peers)
        assert missing == 0, f"{missing} of {requests} replies missing"
        assert waves >= WARMUP_WAVES + 5, f"only {waves} waves in {elapsed:.0f} s"
        assert tally.vanished >= CLIENTS, f"only {tally.vanished} clients vanished"
        growth = rss[-1] - rss[WARMUP_WAVES - 1]
        series = ", ".join(f"{r // 1024}" for r in rss)
        print(f"{waves} waves; server RSS per wave, MiB: {series}")  # pytest -s shows it
        assert growth < RSS_GROWTH_LIMIT_KB, (
            f"RSS grew {growth} kB after warm-up (MiB per wave: {series})"
        )
        # Leaked envs of MAX_ENVS/ENVS_PER_CLIENT vanished clients would have filled the server.
        assert tally.vanished * ENVS_PER_CLIENT > MAX_ENVS, (
            "too few vanished clients to prove freeing"
        )
    finally:
        for p in peers:
            p.close()
    # Every client is gone now (closed or vanished): one client can take every env.
    last = Peer(ctx, server.endpoint, tally)
    try:
        all_envs = last.make("t-junction-left", MAX_ENVS, 1)
        over = last.request(
            {"cmd": "make", "v": 1, "id": 2, "scenario": "t-junction-left", "num_envs": 1}
        )
        assert over["error"]["code"] == "limit_exceeded", over
        last.ok({"cmd": "close", "v": 1, "id": 3, "handle": all_envs["handle"]})
    finally:
        last.close()
        ctx.term()
    print(
        f"soak: {waves} waves, {requests} requests, {tally.vanished} vanished, "
        f"{tally.closed} closed, {tally.retries} make retries, {elapsed:.1f} s, "
        f"RSS MiB per wave {series}"
    )


CHURN_CONNECTIONS = 15_000
CHURN_GROWTH_LIMIT_KB = 512
CHURN_SAMPLE_EVERY = 1_500


def test_connection_churn_leaves_memory_flat(junction_bin: Path) -> None:
    """Clients that connect, say hello and disconnect, one after another, 15,000 times (on a
    server of its own: memory the soak freed would hide the growth). RSS is sampled after every
    1,500 connections; a leak grows it at every sample, while the allocator's arenas grow in a
    step now and then when the machine is loaded (seen: +700 kB once, then flat), so the largest
    single step is left out of the growth."""
    server = Server(binary=junction_bin, transport="tcp", threads=1, log_level="warn")
    assert server.pid is not None
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    rss = []
    try:
        for i in range(CHURN_CONNECTIONS):
            sock = ctx.socket(zmq.DEALER)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.RCVTIMEO, RECV_TIMEOUT_MS)
            sock.connect(server.endpoint)
            sock.send(msgpack.packb({"cmd": "hello", "v": 1, "id": i}))
            assert msgpack.unpackb(sock.recv())["ok"]
            sock.close()
            if i % CHURN_SAMPLE_EVERY == CHURN_SAMPLE_EVERY - 1:
                rss.append(rss_kb(server.pid))
    finally:
        ctx.term()
        server.close()
    steps = [b - a for a, b in itertools.pairwise(rss)]
    growth = rss[-1] - rss[0] - max(steps)
    assert growth < CHURN_GROWTH_LIMIT_KB, (
        f"RSS grew {growth} kB over {CHURN_CONNECTIONS} connections: {rss}"
    )


IDLE_TIMEOUT_S = 1


def test_silent_clients_lose_their_handles_after_the_idle_timeout(junction_bin: Path) -> None:
    """A client that holds every env and then goes silent, still connected: after the idle
    timeout its envs are free for others and its handle is gone; an active client keeps its own
    handle far beyond the timeout."""
    server = Server(
        binary=junction_bin,
        transport="tcp",
        threads=1,
        log_level="warn",
        args=["--max-envs", "8", "--idle-timeout", str(IDLE_TIMEOUT_S)],
    )
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    tally = Tally()
    silent, active, other = (Peer(ctx, server.endpoint, tally) for _ in range(3))
    try:
        make = {"cmd": "make", "v": 1, "id": 1, "scenario": "t-junction-left"}
        held = silent.ok({**make, "num_envs": 7})["handle"]
        mine = active.ok({**make, "num_envs": 1})["handle"]
        reply = active.ok({"cmd": "reset", "v": 1, "id": 2, "handle": mine})
        refused = other.request({**make, "num_envs": 7})
        assert refused["error"]["code"] == "limit_exceeded", refused
        went_silent = time.monotonic()
        freed_after = None
        rng = random.Random(5)
        # The active client steps every 0.2 s, the other asks for the silent client's envs.
        while time.monotonic() - went_silent < IDLE_TIMEOUT_S + 4:
            step = {"cmd": "step", "v": 1, "id": 3, "handle": mine}
            reply = active.ok({**step, "actions": random_offered(reply, rng)})
            if freed_after is None:
                got = other.request({**make, "num_envs": 7})
                if got["ok"]:
                    freed_after = time.monotonic() - went_silent
                else:
                    assert got["error"]["code"] == "limit_exceeded", got
            time.sleep(0.2)
        assert freed_after is not None, "the silent client's envs were never freed"
        assert IDLE_TIMEOUT_S * 0.9 <= freed_after <= IDLE_TIMEOUT_S + 2.5, freed_after
        gone = silent.request({"cmd": "reset", "v": 1, "id": 4, "handle": held})
        assert gone["error"]["code"] == "unknown_handle", gone
        # Once it speaks again it is served as a new client.
        silent.ok({"cmd": "hello", "v": 1, "id": 5})
    finally:
        for p in (silent, active, other):
            p.close()
        ctx.term()
        server.close()
