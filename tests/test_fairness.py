"""Sharing `junction serve` between clients (issue 30, points 4, 6 and 7; findings 5, 6, 7, 9
and 10): every env job runs on the worker threads, which share the cores fairly between
clients; quotas count per client with a reserve for newcomers; only using a handle keeps it;
a request in flight outlives the idle timeout; a peer that never reads loses what was queued
for it; renders are charged against the work budget. Real servers over real sockets."""

from __future__ import annotations

import subprocess
import threading
import time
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

    def call(self, msg: dict[str, Any], timeout_ms: int = 10_000) -> dict[str, Any]:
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
def servers() -> Any:
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.terminate()
            p.wait(timeout=10)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


# ------------------------------------------------------------------------------------------------
# Finding 6: one client's jobs stall others.

# The dearest jobs the defaults admit, each kept running by a connection of its own:
# a reset whose options rebuild 4 envs with an hour of free-flow profile and warm-up at dt 0.01
# (seconds each, cut by max_request_work), resets of a 4096-env handle (thousands of episode
# starts), and resets of a 2 km road sensed over 1 km at 20 IDM sub-steps (dear world steps).
HOUR = {
    "time.warmup": 3600.0,
    "time.dt": 0.01,
    "env.start": "warm-up",
    "time.settle": 0.0,
    "sensing.warmup": 0.0,
}
LONG_ROAD = {
    "road.arm_length": 2000.0,
    "sensing.range": 1000.0,
    "traffic.density": 1.0,
    "time.dt": 1.0,
    "traffic.idm.stepping": 0.05,
}


def attacker(
    endpoint: str, make: dict[str, Any], reset: dict[str, Any], stop: threading.Event
) -> None:
    peer = Peer(endpoint)
    try:
        made = peer.call(make, timeout_ms=120_000)
        assert made["ok"], made
        while not stop.is_set():
            peer.sock.send(msgpack.packb({"cmd": "reset", "handle": made["handle"], **reset}))
            while not stop.is_set() and not peer.sock.poll(100):
                pass
            if not stop.is_set():
                peer.sock.recv()
    finally:
        peer.close()


def step_latencies(peer: Peer, handle: int, steps: int) -> list[float]:
    """Round trips of `steps` steps, 2 ms apart (a trainer's policy between two steps)."""
    actions = bytes(4 * 16)
    out = []
    for _ in range(steps):
        t0 = time.perf_counter()
        r = peer.call({"cmd": "step", "handle": handle, "actions": actions})
        out.append(time.perf_counter() - t0)
        assert r["ok"], r
        time.sleep(0.002)
    return out


def busy_loops(n: int) -> list[subprocess.Popen[bytes]]:
    """`n` processes that only spin, at the server's own priority: CPU load from outside it."""
    return [subprocess.Popen(["sh", "-c", "while :; do :; done"]) for _ in range(n)]


def test_an_honest_clients_step_latency_holds_while_others_run_their_largest_jobs(
    junction_bin: Path, servers: list[subprocess.Popen[bytes]]
) -> None:
    """A 16-env client stepping every 2 ms while three other connections run the dearest jobs
    the server admits back to back: its p99 step latency stays within 3 times what the same
    client gets while two busy loops outside the server (one per server thread, at the
    server's priority) load the machine (or 3 times 3x its unloaded p99, if that is more), and
    the jobs make progress meanwhile (measured: 1.3-3.2 times the floor). That floor, not the
    unloaded latency, is the reference: on a 2-core machine any CPU-bound load raises a
    client's p99 several times over, whoever runs it (docs/security.md has the figures).
    Before the scheduling (0cd7df8) such a client stalled 10-11 s whenever another client's
    job ran."""
    proc, endpoint = start(junction_bin, "--threads", "2")
    servers.append(proc)
    honest = Peer(endpoint)
    made = honest.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 16})
    assert made["ok"], made
    handle = made["handle"]
    assert honest.call({"cmd": "reset", "handle": handle, "seed": 1})["ok"]
    step_latencies(honest, handle, 50)  # warm
    steps = 800
    cpu0, t0 = sum(proc_cpu(proc.pid)), time.monotonic()
    unloaded = step_latencies(honest, handle, steps)
    cpu_unloaded = (sum(proc_cpu(proc.pid)) - cpu0) / (time.monotonic() - t0)

    loops = busy_loops(2)
    try:
        time.sleep(0.5)
        floor = step_latencies(honest, handle, steps)
    finally:
        for p in loops:
            p.kill()
            p.wait()

    stop = threading.Event()
    jobs = [
        ({"cmd": "make", "scenario": "t-junction-left", "num_envs": 4}, {"options": HOUR}),
        ({"cmd": "make", "scenario": "t-junction-left", "num_envs": 4096}, {}),
        ({"cmd": "make", "scenario": "t-junction-left", "num_envs": 4, "overrides": LONG_ROAD}, {}),
    ]
    threads = [
        threading.Thread(target=attacker, args=(endpoint, m, r, stop), daemon=True) for m, r in jobs
    ]
    for t in threads:
        t.start()
    try:
        time.sleep(3.0)  # the handles are made and their jobs run
        cpu0, t0 = sum(proc_cpu(proc.pid)), time.monotonic()
        loaded = step_latencies(honest, handle, steps)
        cpu_loaded = (sum(proc_cpu(proc.pid)) - cpu0) / (time.monotonic() - t0)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
    p99 = {k: percentile(v, 0.99) for k, v in (("u", unloaded), ("f", floor), ("l", loaded))}
    p50 = {k: percentile(v, 0.5) for k, v in (("u", unloaded), ("f", floor), ("l", loaded))}
    report = (
        f"p50 {p50['u'] * 1e3:.2f} / {p50['f'] * 1e3:.2f} / {p50['l'] * 1e3:.2f} ms, "
        f"p99 {p99['u'] * 1e3:.2f} / {p99['f'] * 1e3:.2f} / {p99['l'] * 1e3:.2f} ms "
        f"(unloaded / two busy loops / the attack), max {max(loaded) * 1e3:.1f} ms, "
        f"server CPU {cpu_unloaded:.2f} -> {cpu_loaded:.2f} cores"
    )
    print(report)
    # The others' jobs did run meanwhile (a loaded machine may lend the server little).
    assert cpu_loaded > cpu_unloaded + 0.2, report
    # The floor's own p99 varies 3.5-7.7 ms from run to run on two shared cores; the unloaded
    # p99 times 3 (the goal where the machine allows it) keeps a lucky floor from setting it.
    assert p99["l"] < 3 * max(p99["f"], 3 * p99["u"]), report
    honest.close()


def proc_cpu(pid: int) -> tuple[float, float]:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tick = 100.0
    return int(fields[11]) / tick, int(fields[12]) / tick


# ------------------------------------------------------------------------------------------------
# Finding 7: quotas per connection; hello keeps envs for ever.


def test_many_connections_cannot_take_the_reserve_nor_keep_envs_with_hello(
    junction_bin: Path, servers: list[subprocess.Popen[bytes]]
) -> None:
    """Eight connections holding envs that take more until refused leave the reserve (64 envs)
    free: a newcomer's make of 64 envs succeeds (65 would not), the refusal names
    reserved_envs. Sending `hello` keeps
    no envs: handles no request used for the idle timeout are freed while their connections
    keep saying hello, and then a newcomer gets most of the server."""
    proc, endpoint = start(junction_bin, "--max-envs", "2000", "--idle-timeout", "3")
    servers.append(proc)
    hello = Peer(endpoint).call({"cmd": "hello"})
    assert hello["limits"]["reserved_envs"] == 64
    takers = [Peer(endpoint) for _ in range(8)]
    taken, refusals = 0, []
    for p in takers:
        assert p.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 200})["ok"]
        taken += 200
    for size in (1024, 256, 64, 16, 4, 1):
        for p in takers:
            while True:
                r = p.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": size})
                if not r["ok"]:
                    refusals.append(r["error"])
                    break
                taken += size
    assert taken == 2000 - 64, taken
    assert all(e["code"] == "limit_exceeded" for e in refusals)
    assert any("reserved_envs" in e["message"] for e in refusals), refusals[-1]
    newcomer = Peer(endpoint)
    r = newcomer.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 65})
    assert r["error"]["code"] == "limit_exceeded", r
    r = newcomer.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 64})
    assert r["ok"], r
    # The takers only say hello from now on: their handles are freed after the idle timeout.
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end:
        for p in takers:
            assert p.call({"cmd": "hello"})["ok"]
        time.sleep(0.25)
    late = Peer(endpoint)
    r = late.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 1500})
    assert r["ok"], r
    gone = takers[0].call({"cmd": "reset", "handle": 1})
    assert gone["error"]["code"] == "unknown_handle", gone
    for p in [*takers, newcomer, late]:
        p.close()
    proc.terminate()
    _, err = proc.communicate(timeout=10)
    assert "unused for longer than --idle-timeout" in err.decode(), err.decode()[-2000:]


# ------------------------------------------------------------------------------------------------
# Finding 9: the idle timeout dropped a running request.


def test_a_request_running_longer_than_the_idle_timeout_gets_its_reply(
    junction_bin: Path, servers: list[subprocess.Popen[bytes]]
) -> None:
    """With --idle-timeout 2 a reset that runs for longer than that (16 envs rebuilt with an
    hour of free-flow profile and warm-up at dt 0.01 on one thread) gets its reply, and its
    handle still steps afterwards; no handle is freed."""
    proc, endpoint = start(
        junction_bin, "--idle-timeout", "2", "--threads", "1", "--max-request-work", "100000000000"
    )
    servers.append(proc)
    peer = Peer(endpoint)
    made = peer.call({"cmd": "make", "scenario": "t-junction-left", "num_envs": 16})
    assert made["ok"], made
    t0 = time.monotonic()
    r = peer.call({"cmd": "reset", "handle": made["handle"], "options": HOUR}, timeout_ms=300_000)
    took = time.monotonic() - t0
    assert r["ok"], r
    assert took > 2.5, f"the reset took only {took:.1f} s: it does not outlast the idle timeout"
    step = peer.call({"cmd": "step", "handle": made["handle"], "actions": bytes(4 * 16)})
    assert step["ok"], step
    peer.close()
    proc.terminate()
    _, err = proc.communicate(timeout=10)
    assert "freed" not in err.decode(), err.decode()[-2000:]


# ------------------------------------------------------------------------------------------------
# Finding 5: replies pinned for a peer that never reads.


def test_replies_queued_for_a_peer_that_never_reads_are_released_with_its_handles(
    junction_bin: Path, servers: list[subprocess.Popen[bytes]]
) -> None:
    """A peer asks for the largest renders (12.6 MB each) and never reads: once it counts as not
    reading (--send-timeout 1) its handles are freed and the replies queued for it go with its
    connection, so the server's RSS comes back to within four replies of where it started
    (what glibc keeps of freed buffers)."""
    proc, endpoint = start(junction_bin, "--threads", "1", "--send-timeout", "1")
    servers.append(proc)
    ctx = zmq.Context.instance()
    deaf = ctx.socket(zmq.DEALER)
    deaf.setsockopt(zmq.LINGER, 0)
    deaf.setsockopt(zmq.RCVHWM, 1)
    deaf.setsockopt(zmq.RCVBUF, 4096)
    deaf.setsockopt(zmq.RECONNECT_IVL, 60_000)
    deaf.connect(endpoint)
    deaf.send(msgpack.packb({"cmd": "make", "scenario": "t-junction-left"}))
    assert deaf.poll(5000)
    handle = msgpack.unpackb(deaf.recv())["handle"]
    steady = rss_mb(proc.pid)
    render = msgpack.packb({"cmd": "render", "handle": handle, "width": 2048, "height": 2048})
    for _ in range(16):
        deaf.send(render)
    reply_mb = 2048 * 2048 * 3 / 1e6
    peak = steady
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end:
        peak = max(peak, rss_mb(proc.pid))
        if peak > steady + 8 * reply_mb and rss_mb(proc.pid) < steady + 4 * reply_mb:
            break
        time.sleep(0.1)
    now = rss_mb(proc.pid)
    assert peak > steady + 8 * reply_mb, (
        f"the replies were never pinned: {steady:.0f} -> {peak:.0f} MB"
    )
    assert now < steady + 4 * reply_mb, f"RSS {steady:.0f} -> {peak:.0f} -> {now:.0f} MB"
    other = Peer(endpoint)
    assert other.call({"cmd": "hello"})["ok"]
    other.close()
    deaf.close(0)


# ------------------------------------------------------------------------------------------------
# Finding 10: renders bounded by pixels and by the work budget.


def test_a_render_is_charged_against_the_work_budget(
    junction_bin: Path, servers: list[subprocess.Popen[bytes]]
) -> None:
    """A frame's pixels and the go-profile steps it draws count against max_request_work,
    before it is drawn: the default 600 x 400 frame of t-junction-left is drawn under a budget
    of 300,000 units and refused, by name, under 200,000."""
    for work, ok in (("300000", True), ("200000", False)):
        proc, endpoint = start(junction_bin, "--max-request-work", work)
        servers.append(proc)
        peer = Peer(endpoint)
        made = peer.call({"cmd": "make", "scenario": "t-junction-left"})
        assert peer.call({"cmd": "reset", "handle": made["handle"]})["ok"]
        r = peer.call({"cmd": "render", "handle": made["handle"]})
        if ok:
            assert r["ok"] and r["width"] == 600, r.get("error")
        else:
            assert r["error"]["code"] == "limit_exceeded", r
            assert "max_request_work" in r["error"]["message"], r
        peer.close()
