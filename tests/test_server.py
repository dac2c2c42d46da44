"""End-to-end tests of `junction serve` over real ZeroMQ sockets, with raw pyzmq and msgpack
(the normative spec is docs/protocol.md; section numbers below refer to it).

A server is started per module (and a few more with special flags); every test talks to it as
a client written from the spec alone would.
"""

from __future__ import annotations

import contextlib
import random
import re
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt
import pytest
import zmq

from junction_gym.server import free_tcp_port as free_port

Msg = dict[str, Any]

REPO_ROOT = Path(__file__).resolve().parents[1]
SPEC = REPO_ROOT / "docs" / "protocol.md"
RECV_TIMEOUT_MS = 20_000
U64 = (1 << 64) - 1
EPISODE_KEYS = {
    "outcome",
    "min_distance",
    "braking_steps",
    "ego_braking_steps",
    "decision_steps",
    "time_to_go",
    "delta_at_go",
    "episode_return",
    "env_steps",
    "cost",
    "costs",
}
INFO_KEYS = {"env", "agents", "reset", "seed", "final_obs", "final_mask"}
BATCH_KEYS = {
    "ok",
    "id",
    "handle",
    "num_envs",
    "num_agents",
    "obs",
    "obs_shape",
    "mask",
    "mask_shape",
    "reward",
    "terminated",
    "truncated",
    "active",
    "cost",
    "costs",
    "costs_shape",
    "infos",
}
ERROR_CODES = {
    "malformed",
    "message_too_large",
    "unknown_command",
    "unsupported_version",
    "unknown_handle",
    "unknown_scenario",
    "bad_scenario",
    "bad_override",
    "bad_action",
    "episode_over",
    "limit_exceeded",
    "unauthorized",
    "internal",
}


def episode_seed(seed: int, k: int) -> int:
    """docs/protocol.md §6."""
    if k == 0:
        return seed
    z = seed ^ ((k * 0x9E3779B97F4A7C15) & U64)
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & U64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & U64
    return z ^ (z >> 31)


def pack(msg: Any) -> bytes:
    data: bytes = msgpack.packb(msg)
    return data


def unpack(data: bytes) -> Msg:
    msg = msgpack.unpackb(data)
    assert isinstance(msg, dict), f"a reply is a map, got {msg!r}"
    return msg


# ------------------------------------------------------------------------------------------------
# A server process and a client socket.


class Server:
    """One `junction serve` subprocess; its output goes to a log file."""

    def __init__(self, binary: Path, endpoint: str, log: Path, *flags: str) -> None:
        self.endpoint = endpoint
        self.log = log
        self._log_file = log.open("wb")
        self.proc = subprocess.Popen(
            [str(binary), "serve", "--endpoint", endpoint, "--log-level", "warn", *flags],
            stdin=subprocess.DEVNULL,
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
        )

    def output(self) -> str:
        if not self._log_file.closed:
            self._log_file.flush()
        return self.log.read_text(errors="replace")

    def wait_ready(self, ctx: zmq.Context[zmq.Socket[bytes]], timeout: float = 20.0) -> None:
        """Waits until the server answers `hello` (a DEALER queues it until the bind)."""
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        try:
            sock.connect(self.endpoint)
            sock.send(pack({"cmd": "hello", "v": 1}))
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if sock.poll(100):
                    assert unpack(sock.recv())["ok"]
                    return
                if self.proc.poll() is not None:
                    pytest.fail(f"junction serve exited {self.proc.returncode}:\n{self.output()}")
            pytest.fail(f"junction serve did not answer within {timeout} s:\n{self.output()}")
        finally:
            sock.close()

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log_file.close()
        return self.proc.returncode


class Client:
    """A DEALER (or REQ) socket speaking the protocol; remembers and closes its handles."""

    def __init__(
        self,
        ctx: zmq.Context[zmq.Socket[bytes]],
        endpoint: str,
        kind: int = zmq.DEALER,
        identity: bytes | None = None,
    ) -> None:
        self.sock = ctx.socket(kind)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVTIMEO, RECV_TIMEOUT_MS)
        if identity is not None:
            self.sock.setsockopt(zmq.ROUTING_ID, identity)
        self.sock.connect(endpoint)
        self.handles: set[int] = set()

    def send(self, msg: Msg) -> None:
        self.sock.send(pack(msg))

    def recv(self) -> Msg:
        try:
            return unpack(self.sock.recv())
        except zmq.Again:
            pytest.fail(f"no reply within {RECV_TIMEOUT_MS} ms")

    def raw(self, payload: bytes) -> Msg:
        self.sock.send(payload)
        return self.recv()

    def request(self, msg: Msg) -> Msg:
        self.send(msg)
        return self.recv()

    def ok(self, msg: Msg) -> Msg:
        reply = self.request(msg)
        assert reply["ok"] is True, f"{msg.get('cmd')} failed: {reply}"
        return reply

    def make(self, **fields: Any) -> tuple[int, Msg]:
        fields.setdefault("scenario", "t-junction-left")
        reply = self.ok({"cmd": "make", "v": 1, **fields})
        handle: int = reply["handle"]
        self.handles.add(handle)
        return handle, reply

    def reset(self, handle: int, **fields: Any) -> Batch:
        return Batch.of(self.ok({"cmd": "reset", "v": 1, "handle": handle, **fields}))

    def step(self, handle: int, actions: npt.ArrayLike) -> Batch:
        return Batch.of(self.ok(step_msg(handle, actions)))

    def close_handle(self, handle: int) -> None:
        self.ok({"cmd": "close", "v": 1, "handle": handle})
        self.handles.discard(handle)

    def close(self) -> None:
        for h in sorted(self.handles):
            try:
                self.request({"cmd": "close", "handle": h})
            except BaseException:  # noqa: BLE001 - best effort at teardown
                break
        self.handles.clear()
        self.sock.close()


def step_msg(handle: int, actions: npt.ArrayLike) -> Msg:
    """A step request with the actions as little-endian int32 bytes."""
    data = np.asarray(actions, dtype="<i4").tobytes()
    return {"cmd": "step", "v": 1, "handle": handle, "actions": data}


def expect_error(reply: Msg, code: str, id_: int | None = None) -> str:
    assert reply.get("ok") is False, f"expected {code}, got {reply}"
    assert set(reply) == {"ok", "id", "error"}, reply
    assert reply["id"] == id_, reply
    assert set(reply["error"]) == {"code", "message"}, reply
    assert reply["error"]["code"] == code, reply
    message: str = reply["error"]["message"]
    assert isinstance(message, str) and message, reply
    return message


@dataclass
class Batch:
    """A decoded batch reply (docs/protocol.md §4)."""

    obs: npt.NDArray[np.float32]
    mask: npt.NDArray[np.uint8]
    reward: npt.NDArray[np.float32]
    terminated: npt.NDArray[np.bool_]
    truncated: npt.NDArray[np.bool_]
    active: npt.NDArray[np.bool_]
    infos: dict[int, Msg]
    raw: Msg

    @staticmethod
    def of(r: Msg) -> Batch:
        assert set(r) == BATCH_KEYS, sorted(r)
        n, na = r["num_envs"], r["num_agents"]
        assert r["obs_shape"][:2] == [n, na] and r["mask_shape"][:2] == [n, na]

        def flags(name: str) -> npt.NDArray[np.bool_]:
            a = np.frombuffer(r[name], dtype=np.uint8)
            assert set(a.tolist()) <= {0, 1}, (name, a)
            return a.reshape(n, na).astype(bool)

        infos: dict[int, Msg] = {}
        for info in r["infos"]:
            assert set(info) == INFO_KEYS, info
            assert info["env"] not in infos, "one info per env"
            infos[info["env"]] = info
        assert list(infos) == sorted(infos), "infos in env order"
        return Batch(
            obs=np.frombuffer(r["obs"], dtype="<f4").reshape(r["obs_shape"]),
            mask=np.frombuffer(r["mask"], dtype=np.uint8).reshape(r["mask_shape"]),
            reward=np.frombuffer(r["reward"], dtype="<f4").reshape(n, na),
            terminated=flags("terminated"),
            truncated=flags("truncated"),
            active=flags("active"),
            infos=infos,
            raw=r,
        )

    def content(self) -> Msg:
        """Everything but the handle and id, to compare two runs."""
        return {k: v for k, v in self.raw.items() if k not in ("handle", "id")}


def go_when_offered(b: Batch) -> npt.NDArray[np.int32]:
    """Per agent, the strongest go the shield offers, else wait."""
    n_actions = b.mask.shape[2]
    offered = b.mask.astype(bool)
    best: npt.NDArray[np.int32] = (
        np.where(offered, np.arange(n_actions), 0).max(axis=2).astype(np.int32)
    )
    return best


def random_offered(b: Batch, rng: np.random.Generator) -> npt.NDArray[np.int32]:
    out = np.zeros(b.mask.shape[:2], dtype=np.int32)
    for e, a in np.ndindex(*out.shape):
        choices = np.flatnonzero(b.mask[e, a])
        out[e, a] = rng.choice(choices) if choices.size else 0
    return out


# ------------------------------------------------------------------------------------------------
# Fixtures.


@pytest.fixture(scope="module")
def ctx() -> Iterator[zmq.Context[zmq.Socket[bytes]]]:
    context: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    yield context
    context.destroy(linger=0)


@pytest.fixture(scope="module")
def start_server(
    junction_bin: Path,
    ctx: zmq.Context[zmq.Socket[bytes]],
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Callable[..., Server]]:
    """Starts servers that are all stopped at the end of the module."""
    servers: list[Server] = []

    def start(*flags: str, endpoint: str | None = None, ready: bool = True) -> Server:
        ep = endpoint or f"tcp://127.0.0.1:{free_port()}"
        log = tmp_path_factory.mktemp("serve") / "serve.log"
        srv = Server(junction_bin, ep, log, *flags)
        servers.append(srv)
        if ready:
            srv.wait_ready(ctx)
        return srv

    yield start
    for srv in servers:
        srv.stop()


@pytest.fixture(scope="module")
def server(start_server: Callable[..., Server]) -> str:
    """The module's main server (default limits, two worker threads)."""
    return start_server("--threads", "2").endpoint


@pytest.fixture(scope="module")
def limited(start_server: Callable[..., Server]) -> str:
    """A server with small limits and one worker thread."""
    return start_server(
        "--threads",
        "1",
        "--max-message-bytes",
        "1000",
        "--max-envs-per-handle",
        "4",
        "--max-handles-per-client",
        "2",
        "--max-envs",
        "6",
    ).endpoint


@pytest.fixture
def connect(ctx: zmq.Context[zmq.Socket[bytes]]) -> Iterator[Callable[..., Client]]:
    """Opens clients that are closed (with their handles) after the test."""
    clients: list[Client] = []

    def open_client(endpoint: str, kind: int = zmq.DEALER, identity: bytes | None = None) -> Client:
        c = Client(ctx, endpoint, kind, identity)
        clients.append(c)
        return c

    yield open_client
    for c in clients:
        c.close()


@pytest.fixture
def client(server: str, connect: Callable[..., Client]) -> Client:
    return connect(server)


# ------------------------------------------------------------------------------------------------
# hello, scenarios, make.


def test_hello_reports_protocol_and_limits(client: Client) -> None:
    r = client.ok({"cmd": "hello", "v": 1, "id": 7, "client": "pytest", "token": None})
    assert set(r) == {
        "ok",
        "id",
        "protocol",
        "server",
        "limits",
        "threads",
        "idle_timeout",
        "auth",
        "costs",
    }
    assert r["costs"] is True
    assert r["id"] == 7 and r["protocol"] == 1 and r["threads"] == 2
    assert r["server"].startswith("junction ")
    assert r["limits"] == {
        "max_message_bytes": 64 << 20,
        "max_envs_per_handle": 4096,
        "max_envs_total": 100_000,
        "max_handles_per_client": 256,
        "max_envs_per_client": 16_384,
        "reserved_envs": 64,
        "max_request_cost": 16_000_000,
        "max_request_work": 1_000_000_000,
        "max_render_pixels": 2048 * 2048,
        "peer_queue": 16,
    }
    assert r["idle_timeout"] == 3600.0 and r["auth"] == "none"
    # v and id are optional.
    assert client.ok({"cmd": "hello"})["id"] is None


def test_hello_reports_configured_limits(limited: str, connect: Callable[..., Client]) -> None:
    r = connect(limited).ok({"cmd": "hello", "v": 1})
    assert r["threads"] == 1
    assert r["limits"] == {
        "max_message_bytes": 1000,
        "max_envs_per_handle": 4,
        "max_envs_total": 6,
        "max_handles_per_client": 2,
        "max_envs_per_client": 16_384,
        "reserved_envs": 64,
        "max_request_cost": 16_000_000,
        "max_request_work": 1_000_000_000,
        "max_render_pixels": 2048 * 2048,
        "peer_queue": 16,
    }


def test_scenarios_lists_the_builtins(client: Client) -> None:
    r = client.ok({"cmd": "scenarios", "v": 1, "id": 2})
    assert set(r) == {"ok", "id", "scenarios"} and r["id"] == 2
    by_name = {s["name"]: s for s in r["scenarios"]}
    for s in r["scenarios"]:
        assert set(s) == {"name", "description", "agents"} and s["description"]
    assert by_name["t-junction-left"]["agents"] == ["ego"]
    assert len(by_name["t-junction-two-egos"]["agents"]) == 2
    assert {"t-junction-right", "four-way-two-egos"} <= set(by_name)


@pytest.mark.parametrize("scenario", ["t-junction-left", "t-junction-two-egos"])
def test_make_reports_the_spaces(client: Client, scenario: str) -> None:
    handle, r = client.make(scenario=scenario, num_envs=3, autoreset="same-step")
    assert set(r) == {"ok", "id", "handle", "num_envs", "autoreset", "spec"}
    assert r["num_envs"] == 3 and r["autoreset"] == "same-step"
    spec = r["spec"]
    assert spec["scenario"] == scenario
    assert spec["n_actions"] == len(spec["go_accels"]) + 1
    assert sum(int(np.prod(f["shape"])) for f in spec["obs_fields"]) == spec["obs_len"]
    grid = spec["obs_fields"][0]
    assert grid["name"] == "grid" and grid["shape"] == [len(spec["lanes"]), spec["bins"], 3]
    b = client.reset(handle)
    assert b.obs.shape == (3, len(spec["agents"]), spec["obs_len"])
    assert b.mask.shape == (3, len(spec["agents"]), spec["n_actions"])
    for f in spec["obs_fields"]:
        block = b.obs[..., f["offset"] : f["offset"] + int(np.prod(f["shape"]))]
        assert block.min() >= f["low"] and block.max() <= f["high"], f["name"]


def test_handles_are_distinct_and_closed_handles_are_gone(client: Client) -> None:
    h1, _ = client.make()
    h2, _ = client.make()
    assert h1 != h2
    client.close_handle(h1)
    expect_error(client.request({"cmd": "reset", "handle": h1}), "unknown_handle")
    expect_error(client.request({"cmd": "close", "handle": h1, "id": 3}), "unknown_handle", 3)
    client.reset(h2)


# ------------------------------------------------------------------------------------------------
# Episodes.


def test_full_episode_single_env_waiting_times_out(client: Client) -> None:
    handle, made = client.make(num_envs=1, seed=5)
    cap = made["spec"]["decision_steps"]
    b = client.reset(handle)
    assert b.infos[0]["reset"] and b.infos[0]["seed"] == 5 and b.infos[0]["agents"] == []
    assert b.active.all() and not b.terminated.any() and b.mask[0, 0, 0] == 1
    rewards = []
    steps = 0
    for _ in range(cap):
        b = client.step(handle, [0])
        steps += 1
        rewards.append(float(b.reward[0, 0]))
        assert not b.truncated.any()
        if b.terminated[0, 0]:
            break
        assert b.active[0, 0] and 0 not in b.infos
    assert steps == cap, "waiting always times out after decision_steps steps"
    info = b.infos[0]
    assert info["reset"] is False and info["seed"] is None and info["final_obs"] is None
    (agent,) = info["agents"]
    episode = agent["episode"]
    assert set(episode) == EPISODE_KEYS
    assert episode["outcome"] == "timeout"
    assert episode["decision_steps"] == cap
    assert episode["time_to_go"] is None and episode["delta_at_go"] is None
    assert episode["episode_return"] == pytest.approx(sum(rewards), abs=1e-4)
    assert isinstance(episode["env_steps"], int) and episode["env_steps"] > cap
    assert not b.active[0, 0] and not b.mask.any()


def test_full_episode_going_when_offered(client: Client) -> None:
    handle, made = client.make(num_envs=1, seed=5)
    b = client.reset(handle)
    rewards = []
    for _ in range(made["spec"]["decision_steps"]):
        b = client.step(handle, go_when_offered(b))
        rewards.append(float(b.reward[0, 0]))
        if b.terminated[0, 0]:
            break
    assert b.terminated[0, 0]
    episode = b.infos[0]["agents"][0]["episode"]
    assert set(episode) == EPISODE_KEYS
    assert episode["outcome"] in ("success", "collision")
    assert isinstance(episode["time_to_go"], int) and isinstance(episode["delta_at_go"], float)
    assert 0 <= episode["min_distance"] <= 50
    assert episode["episode_return"] == pytest.approx(sum(rewards), abs=1e-4)


def test_batched_steps_match_single_envs(client: Client) -> None:
    """Env i of an 8-env handle behaves exactly as a 1-env handle seeded seed + i."""
    n, seed = 8, 100
    batch_h, _ = client.make(num_envs=n, seed=seed)
    singles = [client.make(num_envs=1, seed=seed + i)[0] for i in range(n)]
    b = client.reset(batch_h)
    assert [b.infos[i]["seed"] for i in range(n)] == [seed + i for i in range(n)]
    ones = [client.reset(h) for h in singles]
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(40):
        for i in range(n):
            assert ones[i].obs[0].tobytes() == b.obs[i].tobytes()
            assert ones[i].mask[0].tobytes() == b.mask[i].tobytes()
        actions = random_offered(b, rng)
        b = client.step(batch_h, actions)
        assert b.obs.shape == (n, 1, 160) and b.reward.shape == (n, 1)
        for i in range(n):
            one = client.step(singles[i], actions[i : i + 1])
            assert one.reward[0].tobytes() == b.reward[i].tobytes()
            assert (one.terminated[0] == b.terminated[i]).all()
            assert (one.active[0] == b.active[i]).all()
            info, one_info = b.infos.get(i), one.infos.get(0)
            assert (info is None) == (one_info is None)
            if info is not None and one_info is not None:
                assert {**info, "env": 0} == one_info
            ones[i] = one
        finished += int(b.terminated.sum())
    assert finished > 0, "some episodes ended (and were autoreset) during the run"


def test_results_do_not_depend_on_thread_count(
    server: str, limited: str, connect: Callable[..., Client]
) -> None:
    two, one = connect(server), connect(limited)
    h2, _ = two.make(num_envs=4, seed=9)
    h1, _ = one.make(num_envs=4, seed=9)
    b2, b1 = two.reset(h2), one.reset(h1)
    rng = np.random.default_rng(1)
    for _ in range(25):
        assert b2.content() == b1.content()
        actions = random_offered(b2, rng)
        b2, b1 = two.step(h2, actions), one.step(h1, actions)
    assert b2.content() == b1.content()


def test_actions_may_be_a_list_or_int32_bytes(client: Client) -> None:
    h_list, _ = client.make(num_envs=2, seed=3)
    h_bin, _ = client.make(num_envs=2, seed=3)
    client.reset(h_list)
    client.reset(h_bin)
    for actions in ([0, 1], [2, 0], [3, 3]):
        a = Batch.of(client.ok({"cmd": "step", "handle": h_list, "actions": actions}))
        b = client.step(h_bin, actions)
        assert a.content() == b.content()


# ------------------------------------------------------------------------------------------------
# Autoreset (§5), step by step. Env 0 goes as soon as it may, env 1 always waits.


@dataclass
class Run:
    handle: int
    seed: int
    before: list[Batch]  # the reset and the steps before the finishing step
    final: Batch  # the step on which env 0's episode ended


def run_to_first_end(client: Client, mode: str, seed: int = 11) -> Run:
    handle, made = client.make(num_envs=2, seed=seed, autoreset=mode)
    assert made["autoreset"] == mode
    b = client.reset(handle)
    before = [b]
    for _ in range(made["spec"]["decision_steps"]):
        actions = go_when_offered(b)
        actions[1] = 0
        b = client.step(handle, actions)
        if b.terminated[0, 0]:
            return Run(handle, seed, before, b)
        before.append(b)
    pytest.fail("env 0 never finished")


def test_autoreset_next_step(client: Client) -> None:
    run = run_to_first_end(client, "next-step")
    final = run.final
    # The finishing step: final observation, terminated, nothing active or offered.
    assert final.terminated[0, 0] and not final.truncated[0, 0]
    assert not final.active[0, 0] and not final.mask[0].any()
    info = final.infos[0]
    assert info["reset"] is False and info["seed"] is None and info["final_obs"] is None
    assert set(info["agents"][0]["episode"]) == EPISODE_KEYS
    assert final.active[1, 0] and not final.terminated[1, 0]
    # The next step resets env 0; its action (even an invalid one) is ignored.
    nxt = client.step(run.handle, [99, 0])
    info = nxt.infos[0]
    assert info["reset"] is True and info["seed"] == episode_seed(run.seed, 1)
    assert info["agents"] == [{"replaced": False, "episode": None}]
    assert info["final_obs"] is None and info["final_mask"] is None
    assert nxt.reward[0, 0] == 0.0 and not nxt.terminated[0, 0] and not nxt.truncated[0, 0]
    assert nxt.active[0, 0] and nxt.mask[0, 0, 0] == 1
    assert not np.array_equal(nxt.obs[0], final.obs[0])
    # Then env 0 steps normally again.
    after = client.step(run.handle, [0, 0])
    assert 0 not in after.infos or after.infos[0]["reset"] is False
    assert after.active[0, 0]


def test_autoreset_same_step(client: Client) -> None:
    run = run_to_first_end(client, "same-step")
    final = run.final
    info = final.infos[0]
    # The finishing step's reward and flags, the new episode's observation.
    assert final.terminated[0, 0] and not final.truncated[0, 0]
    assert final.active[0, 0] and final.mask[0, 0, 0] == 1
    assert info["reset"] is True and info["seed"] == episode_seed(run.seed, 1)
    assert set(info["agents"][0]["episode"]) == EPISODE_KEYS
    final_obs = np.frombuffer(info["final_obs"], dtype="<f4")
    assert final_obs.shape == (final.obs.shape[1] * final.obs.shape[2],)
    assert info["final_mask"] == bytes(final.mask.shape[2]), "the finished agent is offered nothing"
    assert not np.array_equal(final_obs, final.obs[0].ravel())
    # The next step is an ordinary step of the new episode.
    nxt = client.step(run.handle, [0, 0])
    assert 0 not in nxt.infos or nxt.infos[0]["reset"] is False
    assert not nxt.terminated[0, 0] and nxt.active[0, 0]


def test_autoreset_disabled(client: Client) -> None:
    run = run_to_first_end(client, "disabled")
    final = run.final
    assert final.terminated[0, 0] and not final.active[0, 0] and not final.mask[0].any()
    assert final.infos[0]["reset"] is False
    # Stepping the handle is refused while env 0 is over, and moves nothing.
    for actions in ([0, 0], [3, 0]):
        msg = expect_error(
            client.request({**step_msg(run.handle, actions), "id": 5}), "episode_over", 5
        )
        assert "env 0" in msg
    # Reset only env 0; it continues its seed sequence; env 1 is untouched.
    b = client.reset(run.handle, envs=[0])
    assert list(b.infos) == [0] and b.infos[0]["seed"] == episode_seed(run.seed, 1)
    assert b.active.all() and b.obs[1].tobytes() == final.obs[1].tobytes()
    nxt = client.step(run.handle, [0, 0])
    assert nxt.active.all()


def test_autoreset_modes_agree_step_by_step(client: Client) -> None:
    ns = run_to_first_end(client, "next-step")
    ss = run_to_first_end(client, "same-step")
    dis = run_to_first_end(client, "disabled")
    assert len(ns.before) == len(ss.before) == len(dis.before)
    for a, b, c in zip(ns.before, ss.before, dis.before, strict=True):
        assert a.content() == b.content() == c.content()
    # The finishing step: next-step and disabled show the final obs; same-step returns it aside.
    assert ns.final.content() == dis.final.content()
    ss_info = ss.final.infos[0]
    assert ss_info["final_obs"] == ns.final.obs[0].tobytes()
    assert ss_info["final_mask"] == ns.final.mask[0].tobytes()
    assert ss.final.raw["reward"] == ns.final.raw["reward"]
    assert ss.final.raw["terminated"] == ns.final.raw["terminated"]
    assert ss_info["agents"] == ns.final.infos[0]["agents"]
    assert ss.final.obs[1].tobytes() == ns.final.obs[1].tobytes()
    # The new episode's first observation: same-step at once, next-step one step later,
    # disabled after an explicit reset of env 0.
    ns_next = client.step(ns.handle, [0, 0])
    dis_reset = client.reset(dis.handle, envs=[0])
    first = ss.final.obs[0].tobytes()
    assert ns_next.obs[0].tobytes() == first == dis_reset.obs[0].tobytes()
    assert ns_next.infos[0]["seed"] == ss_info["seed"] == dis_reset.infos[0]["seed"]
    # The new episode's first step, waiting, is the same in all three.
    ss_1 = client.step(ss.handle, [0, 0])
    ns_1 = client.step(ns.handle, [0, 0])
    dis_1 = client.step(dis.handle, [0, 0])
    assert ss_1.obs[0].tobytes() == ns_1.obs[0].tobytes() == dis_1.obs[0].tobytes()
    assert ss_1.raw["reward"][:4] == ns_1.raw["reward"][:4] == dis_1.raw["reward"][:4]


# ------------------------------------------------------------------------------------------------
# Seeds (§6).


def test_spec_seed_test_vectors() -> None:
    vectors = re.findall(r"`episode_seed\((\d+), (\d+)\)` = (\d+)", SPEC.read_text())
    assert len(vectors) >= 4
    for seed, k, want in vectors:
        assert episode_seed(int(seed), int(k)) == int(want)


def test_episode_seed_sequence(client: Client) -> None:
    handle, _ = client.make(num_envs=1, seed=42)
    b = client.reset(handle)
    seeds = [b.infos[0]["seed"]]
    for _ in range(200):
        b = client.step(handle, go_when_offered(b))
        info = b.infos.get(0)
        if info is not None and info["reset"]:
            seeds.append(info["seed"])
            if len(seeds) == 4:
                break
    assert seeds == [episode_seed(42, k) for k in range(4)]
    # A reset without seeds moves one episode on; a seed starts a new sequence.
    assert client.reset(handle).infos[0]["seed"] == episode_seed(42, 4)
    assert client.reset(handle, seed=7).infos[0]["seed"] == 7
    assert client.reset(handle).infos[0]["seed"] == episode_seed(7, 1)
    assert client.reset(handle, seeds=[U64]).infos[0]["seed"] == U64
    assert client.reset(handle).infos[0]["seed"] == episode_seed(U64, 1)


def test_same_seed_same_episode(client: Client) -> None:
    a, _ = client.make(num_envs=1)
    b, _ = client.make(num_envs=1)
    ra = client.reset(a, seed=1234)
    client.reset(b, seed=99)
    rb = client.reset(b, seeds=[1234])
    assert ra.content() == rb.content()


def test_make_seeds_wrap_around(client: Client) -> None:
    handle, _ = client.make(num_envs=3, seed=U64 - 1)
    b = client.reset(handle)
    assert [b.infos[i]["seed"] for i in range(3)] == [U64 - 1, U64, 0]


def test_reset_subset_with_seed_counts_positions(client: Client) -> None:
    handle, _ = client.make(num_envs=4, seed=0)
    b = client.reset(handle, envs=[3, 1], seed=10)
    assert {e: i["seed"] for e, i in b.infos.items()} == {1: 11, 3: 10}
    assert b.infos[1]["agents"] == [] and b.infos[3]["agents"] == []
    # Envs 0 and 2 have not been reset yet.
    msg = expect_error(client.request(step_msg(handle, [0, 0, 0, 0])), "episode_over")
    assert "env 0" in msg
    b = client.reset(handle, envs=[0, 2], seeds=[5, 6])
    assert {e: i["seed"] for e, i in b.infos.items()} == {0: 5, 2: 6}
    client.step(handle, [0, 0, 0, 0])


def test_reset_options_apply_to_that_episode_only(client: Client) -> None:
    handle, made = client.make(num_envs=1, seed=21, overrides={"density": 0.3})
    grid = made["spec"]["obs_fields"][0]
    occupied = np.arange(grid["offset"] + 2, grid["offset"] + int(np.prod(grid["shape"])), 3)
    b = client.reset(handle, options={"density": 0})
    assert not b.obs[0, 0, occupied].any(), "no traffic at density 0"
    for _ in range(200):
        b = client.step(handle, go_when_offered(b))
        if 0 in b.infos and b.infos[0]["reset"]:
            break
    next_seed = b.infos[0]["seed"]
    # The autoreset episode uses the scenario as made: the same as a plain reset with its seed.
    other, _ = client.make(num_envs=1, overrides={"density": 0.3})
    plain = client.reset(other, seeds=[next_seed])
    assert plain.obs.tobytes() == b.obs.tobytes()
    assert plain.obs[0, 0, occupied].any()


# ------------------------------------------------------------------------------------------------
# Several agents (§7).


def test_multi_agent_layout_and_finished_agents(client: Client) -> None:
    handle, made = client.make(scenario="t-junction-two-egos", num_envs=2, seed=1)
    assert len(made["spec"]["agents"]) == 2
    b = client.reset(handle)
    assert b.obs.shape == (2, 2, made["spec"]["obs_len"]) and b.reward.shape == (2, 2)
    # Agent 1 goes when it may, agent 0 waits: agent 1 finishes first.
    seen: tuple[int, int] | None = None
    for _ in range(2 * made["spec"]["decision_steps"]):
        actions = go_when_offered(b)
        actions[:, 0] = 0
        if seen is not None:
            actions[seen] = 99  # a finished agent's action is ignored
        b = client.step(handle, actions)
        if seen is not None:
            e, a = seen
            if b.terminated[e].all():
                break  # the env's episode is over
            assert not b.active[e, a] and not b.mask[e, a].any()
            assert b.terminated[e, a], "terminated stays 1 until the env resets"
            assert b.reward[e, a] == 0.0
            if e in b.infos:
                assert b.infos[e]["agents"][a]["episode"] is None
            assert b.active[e, 1 - a]
            continue
        for e, a in zip(*np.nonzero(b.terminated), strict=True):
            if b.active[e, 1 - a]:
                seen = (int(e), int(a))
                assert not b.active[e, a] and not b.mask[e, a].any()
                assert set(b.infos[int(e)]["agents"][a]["episode"]) == EPISODE_KEYS
                assert b.infos[int(e)]["agents"][1 - a]["episode"] is None
                break
    assert seen is not None, "one agent finished before the other"
    # The action count is num_envs * num_agents.
    expect_error(client.request(step_msg(handle, [0, 0, 0])), "bad_action")


def test_continuous_actions_travel_as_float32_and_bad_ones_are_refused(client: Client) -> None:
    """§3.6: a continuous handle reads `bin` actions as float32 LE and a list as numbers; NaN,
    infinite, out-of-range and subnormal actions are `bad_action`, naming the env; a discrete
    handle refuses floats."""
    cont = {"overrides": {"env.action": "continuous", "env.fast_forward": False}}
    handle, made = client.make(num_envs=2, **cont)
    spec = made["spec"]
    assert (spec["action"], spec["max_accel"], spec["obs_len"]) == ("continuous", 1.5, 175)
    assert spec["safe_accels"] == pytest.approx([1.5 * k / 15 for k in range(1, 16)])
    assert spec["obs_fields"][-1]["name"] == "safe_accels"
    client.reset(handle, seed=3)
    twin, _ = client.make(num_envs=2, **cont)
    client.reset(twin, seed=3)

    def floats(h: int, actions: list[float]) -> Msg:
        return {"cmd": "step", "v": 1, "handle": h, "actions": np.asarray(actions, "<f4").tobytes()}

    subnormal = np.frombuffer(np.int32(1).tobytes(), "<f4")[0]
    for bad in [np.nan, np.inf, 1.5, -3.0, subnormal]:
        msg = expect_error(client.request(floats(handle, [0.0, bad])), "bad_action")
        assert "env 1 agent 0" in msg and "action" in msg, msg
    expect_error(
        client.request({"cmd": "step", "handle": handle, "actions": [0.0, 2.5]}), "bad_action"
    )
    for actions in ([0.0, 0.0], [-1.0, 0.25], [1, 0]):
        # Lists of numbers (integers included) are read as floats.
        a = Batch.of(client.ok({"cmd": "step", "handle": handle, "actions": actions}))
        b = Batch.of(client.ok(floats(twin, [float(x) for x in actions])))
        assert np.array_equal(a.obs, b.obs), "the refused steps changed nothing"
    d, made = client.make()
    assert (made["spec"]["action"], made["spec"]["max_accel"], made["spec"]["safe_accels"]) == (
        "discrete",
        None,
        [],
    )
    client.reset(d, seed=1)
    expect_error(client.request({"cmd": "step", "handle": d, "actions": [0.5]}), "bad_action")


# ------------------------------------------------------------------------------------------------
# Errors (§8).


MALFORMED: list[tuple[str, bytes]] = [
    ("not msgpack", b"\xc1"),
    ("empty frame", b""),
    ("truncated msgpack", pack({"cmd": "hello"})[:-2]),
    ("an integer", pack(3)),
    ("a string", pack("hello")),
    ("nil", pack(None)),
    ("missing cmd", pack({})),
    ("cmd not a string", pack({"cmd": 1})),
    ("v not an integer", pack({"cmd": "hello", "v": "1"})),
    ("negative id", pack({"cmd": "hello", "id": -1})),
    ("unknown field", pack({"cmd": "hello", "bogus": 1})),
    ("misspelt field", pack({"cmd": "make", "scenario": "t-junction-left", "num_env": 2})),
    ("num_envs a string", pack({"cmd": "make", "scenario": "t-junction-left", "num_envs": "2"})),
    ("num_envs nil", pack({"cmd": "make", "scenario": "t-junction-left", "num_envs": None})),
    ("num_envs 0", pack({"cmd": "make", "scenario": "t-junction-left", "num_envs": 0})),
    ("negative seed", pack({"cmd": "make", "scenario": "t-junction-left", "seed": -1})),
    ("bad autoreset", pack({"cmd": "make", "scenario": "t-junction-left", "autoreset": "x"})),
    ("make without scenario", pack({"cmd": "make"})),
    ("make with both", pack({"cmd": "make", "scenario": "t-junction-left", "toml": "x"})),
    (
        "override is a map",
        pack({"cmd": "make", "scenario": "t-junction-left", "overrides": {"a": {}}}),
    ),
    ("missing handle", pack({"cmd": "close"})),
    ("handle a string", pack({"cmd": "step", "handle": "1", "actions": [0]})),
    ("actions missing", pack({"cmd": "step", "handle": 1})),
    ("actions strings", pack({"cmd": "step", "handle": 1, "actions": ["0"]})),
    ("actions nil", pack({"cmd": "step", "handle": 1, "actions": None})),
    ("envs not a list", pack({"cmd": "reset", "handle": 1, "envs": 0})),
]


@pytest.mark.parametrize(("what", "payload"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_requests(client: Client, what: str, payload: bytes) -> None:
    expect_error(client.raw(payload), "malformed")
    assert client.ok({"cmd": "hello"})["protocol"] == 1, "the server goes on"


def test_malformed_reply_carries_the_id_once_the_header_was_read(client: Client) -> None:
    expect_error(client.request({"cmd": "hello", "id": 41, "bogus": True}), "malformed", 41)
    expect_error(client.request({"cmd": "make", "id": 42}), "malformed", 42)
    expect_error(client.raw(b"\xc1"), "malformed", None)


def test_more_than_one_payload_frame_is_malformed(client: Client) -> None:
    client.sock.send_multipart([pack({"cmd": "hello"}), pack({"cmd": "hello"})])
    expect_error(client.recv(), "malformed")
    client.sock.send_multipart([b"", pack({"cmd": "hello"}), b"x"])
    expect_error(client.recv(), "malformed")


def test_array_request_is_malformed(client: Client) -> None:
    expect_error(client.raw(pack(["hello", 1, 5])), "malformed")


def test_trailing_bytes_are_malformed(client: Client) -> None:
    expect_error(client.raw(pack({"cmd": "hello"}) + b"\x00"), "malformed")


def test_reset_consistency_errors_are_malformed(client: Client) -> None:
    handle, _ = client.make(num_envs=2)
    for fields in (
        {"envs": [2]},
        {"seed": 1, "seeds": [1, 2]},
        {"seeds": [1]},
        {"envs": [0], "seeds": [1, 2]},
    ):
        msg = expect_error(
            client.request({"cmd": "reset", "handle": handle, **fields}), "malformed"
        )
        assert msg


def test_message_too_large(limited: str, connect: Callable[..., Client]) -> None:
    c = connect(limited)

    def hello_of(size: int) -> bytes:
        base = len(pack({"cmd": "hello", "id": 1, "client": "x" * 300}))
        data = pack({"cmd": "hello", "id": 1, "client": "x" * (300 + size - base)})
        assert len(data) == size
        return data

    assert c.raw(hello_of(1000))["ok"] is True, "a request of exactly the limit is served"
    # One byte more: libzmq's decoder refuses the frame from its header, before allocating it,
    # and closes the connection; nothing is answered (§9). The DEALER reconnects by itself.
    for oversized in (hello_of(1001), b"\xc1" * 5000):
        c.sock.send(oversized)
        assert not c.sock.poll(1000), "a frame over the limit is not answered"
        assert c.ok({"cmd": "hello"})["ok"], "the server still answers, on a new connection"


@pytest.mark.parametrize("cmd", ["frob", "draw", "", "HELLO", "RENDER"])
def test_unknown_command(client: Client, cmd: str) -> None:
    msg = expect_error(client.request({"cmd": cmd, "id": 9}), "unknown_command", 9)
    assert "render" in msg, "the message lists the commands"


def test_error_messages_are_bounded(client: Client) -> None:
    """§8: a 50 MB command name (or field name) is not echoed back: the reply stays small."""
    big = "x" * 50_000_000
    client.sock.send(pack({"cmd": big, "id": 3}))
    assert client.sock.poll(20_000)
    raw = client.sock.recv()
    assert len(raw) < 1024, f"a {len(raw)}-byte error reply"
    expect_error(unpack(raw), "unknown_command", 3)
    raw = client.sock.send(pack({"cmd": "hello", "id": 4, big[:1_000_000]: 1}))
    assert client.sock.poll(20_000)
    raw = client.sock.recv()
    assert len(raw) < 1024, f"a {len(raw)}-byte error reply"
    expect_error(unpack(raw), "malformed", 4)


@pytest.mark.parametrize(
    "payload",
    [
        b"\x81\xc4\x03cmd\xa5hello",  # {bin "cmd": "hello"}
        b"\x81\xa3cmd\xc4\x05hello",  # {"cmd": bin "hello"}
        b"\x82\xa3cmd\xa5hello\xc4\x02id\x01",  # a bin key beside a str cmd
    ],
    ids=["bin-key", "bin-cmd", "bin-other-key"],
)
def test_keys_and_cmd_must_be_str(client: Client, payload: bytes) -> None:
    """§2.1: map keys and `cmd` are MessagePack str; bin is malformed, even holding UTF-8."""
    expect_error(client.raw(payload), "malformed", None)


def test_reset_with_empty_envs_resets_nothing(client: Client) -> None:
    """§3.5: `envs: []` resets no env; the reply repeats the current state with no infos."""
    handle, _ = client.make(num_envs=2, seed=5)
    first = client.reset(handle)
    again = Batch.of(client.ok({"cmd": "reset", "handle": handle, "envs": []}))
    assert again.raw["infos"] == []
    assert again.obs.tobytes() == first.obs.tobytes()


def test_two_egos_on_one_approach_are_a_bad_scenario(client: Client) -> None:
    """Egos that start on the same approach would start on top of each other."""
    ego = "length = 5.0\nwidth = 1.8\nstop_gap = 3.0\ntarget_speed = 8.0\ngo_accels = [0.5]\n"
    toml = 'extends = "t-junction-left"\nname = "x"\n'
    toml += f'[[ego]]\nname = "a"\nroute = "south-left"\n{ego}'
    toml += f'[[ego]]\nname = "b"\nroute = "south-left"\n{ego}'
    ok = toml.replace('name = "b"\nroute = "south-left"', 'name = "b"\nroute = "east-left"')
    assert client.ok({"cmd": "make", "toml": ok})["spec"]["agents"] == ["a", "b"]
    msg = expect_error(client.request({"cmd": "make", "toml": toml}), "bad_scenario")
    assert "south stem" in msg


def test_render_returns_an_rgb_frame(client: Client) -> None:
    """§3.8: one env of a handle as width·height·3 bytes of RGB, row-major."""
    h, _ = client.make(num_envs=2, seed=4)
    client.reset(h)
    r = client.ok({"cmd": "render", "v": 1, "id": 3, "handle": h})
    assert set(r) == {"ok", "id", "width", "height", "rgb"}
    assert (r["id"], r["width"], r["height"]) == (3, 600, 400)
    assert isinstance(r["rgb"], bytes) and len(r["rgb"]) == 600 * 400 * 3
    frame = np.frombuffer(r["rgb"], dtype=np.uint8).reshape(400, 600, 3)
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10, "a picture, not a blank"
    small = client.ok({"cmd": "render", "handle": h, "env": 1, "width": 32, "height": 20})
    assert (small["width"], small["height"], len(small["rgb"])) == (32, 20, 32 * 20 * 3)
    # Rendering changes nothing: the next step is the one it would have been.
    again = client.ok({"cmd": "render", "handle": h, "env": 1, "width": 32, "height": 20})
    assert again["rgb"] == small["rgb"]


def test_render_errors(server: str, connect: Callable[..., Client]) -> None:
    alice, mallory = connect(server), connect(server)
    h, _ = alice.make(num_envs=2)
    for fields in ({"env": 2}, {"env": -1}, {"width": 0}, {"height": 4097}, {"envs": [0]}, {}):
        msg = {"cmd": "render", "id": 4, "handle": h, **fields}
        if not fields:
            del msg["handle"]
        expect_error(alice.request(msg), "malformed", 4)
    assert "out of range" in expect_error(
        alice.request({"cmd": "render", "id": 4, "handle": h, "env": 2}), "malformed", 4
    )
    expect_error(alice.request({"cmd": "render", "id": 5, "handle": h + 99}), "unknown_handle", 5)
    expect_error(mallory.request({"cmd": "render", "id": 6, "handle": h}), "unknown_handle", 6)


@pytest.mark.parametrize("v", [0, 2, 99])
def test_unsupported_version(client: Client, v: int) -> None:
    msg = expect_error(client.request({"cmd": "hello", "v": v, "id": 5}), "unsupported_version", 5)
    assert str(v) in msg
    # The version is checked before the command and its fields.
    expect_error(client.request({"cmd": "frob", "v": v, "bogus": 1}), "unsupported_version")


def test_unknown_handle(client: Client) -> None:
    for msg in (
        {"cmd": "reset", "handle": 987654},
        step_msg(987654, [0]),
        {"cmd": "close", "handle": 987654},
        {"cmd": "close", "handle": U64},
    ):
        expect_error(client.request({**msg, "id": 1}), "unknown_handle", 1)


def test_handles_are_isolated_between_clients(server: str, connect: Callable[..., Client]) -> None:
    alice, mallory = connect(server), connect(server)
    h, _ = alice.make(num_envs=1, seed=3)
    reference, _ = alice.make(num_envs=1, seed=3)
    b = alice.reset(h)
    ref = alice.reset(reference)
    for msg in (
        {"cmd": "reset", "handle": h},
        step_msg(h, [0]),
        {"cmd": "close", "handle": h},
    ):
        expect_error(mallory.request(msg), "unknown_handle")
    mine, _ = mallory.make()
    expect_error(alice.request({"cmd": "close", "handle": mine}), "unknown_handle")
    # Alice's env was not touched.
    for _ in range(5):
        b, ref = alice.step(h, [0]), alice.step(reference, [0])
        assert b.content() == ref.content()


def test_same_routing_id_does_not_share_handles(
    server: str, connect: Callable[..., Client]
) -> None:
    first = connect(server, identity=b"pytest-shared-id")
    h, _ = first.make()
    second = connect(server, identity=b"pytest-shared-id")
    time.sleep(0.2)
    second.send({"cmd": "close", "handle": h})
    if second.sock.poll(2000):  # a server may also refuse the second connection outright
        expect_error(second.recv(), "unknown_handle")
    first.reset(h)


def test_unknown_scenario(client: Client) -> None:
    for name in ("t-junction-rigth", "scenarios/t-junction-left.toml", ""):
        msg = expect_error(client.request({"cmd": "make", "scenario": name}), "unknown_scenario")
        assert "t-junction-left" in msg, "the message lists the built-ins"


BAD_TOML = {
    "unknown key": 'extends = "t-junction-left"\n[traffic]\ndensty = 0.2\n',
    "syntax": 'extends = "t-junction-left"\n[traffic\n',
    "out of range": 'extends = "t-junction-left"\n[traffic]\ndensity = -1.0\n',
    "wrong type": 'extends = "t-junction-left"\nname = 1\n',
    "unknown extends": 'extends = "no-such-scenario"\n',
    "incomplete": 'name = "x"\n',
}


@pytest.mark.parametrize("what", list(BAD_TOML))
def test_bad_scenario(client: Client, what: str) -> None:
    msg = expect_error(client.request({"cmd": "make", "toml": BAD_TOML[what]}), "bad_scenario")
    if what == "unknown key":
        assert "densty" in msg


def test_inline_toml_scenario(client: Client) -> None:
    toml = 'extends = "t-junction-left"\nname = "mine"\n[observation]\nbins = 10\n'
    handle, made = client.make(scenario=None, toml=toml)
    assert made["spec"]["scenario"] == "mine" and made["spec"]["bins"] == 10
    assert client.reset(handle).obs.shape == (1, 1, 2 * 10 * 3 + 4)


@pytest.mark.parametrize(
    "overrides",
    [{"traffic.densty": 0.1}, {"density": -1}, {"density": "high"}, {"observation.bins": 0}],
)
def test_bad_override_at_make(client: Client, overrides: Msg) -> None:
    req = {"cmd": "make", "scenario": "t-junction-left", "overrides": overrides}
    expect_error(client.request(req), "bad_override")


def test_overrides_with_aliases(client: Client) -> None:
    client.make(overrides={"density": 0, "reward": "margin", "z": -5, "margin": 1.5})
    client.make(overrides={"traffic.idm.tau": 1.2, "shield.enabled": False})


def test_bad_override_at_reset_changes_nothing(client: Client) -> None:
    handle, _ = client.make(num_envs=2, seed=4)
    reference, _ = client.make(num_envs=2, seed=4)
    client.reset(handle)
    client.reset(reference)
    for options in ({"densty": 1}, {"density": 99}, {"observation.bins": 5}):
        req = {"cmd": "reset", "handle": handle, "options": options}
        expect_error(client.request(req), "bad_override")
    assert client.step(handle, [0, 0]).content() == client.step(reference, [0, 0]).content()


def test_bad_action_changes_nothing(client: Client) -> None:
    handle, made = client.make(num_envs=2, seed=8)
    reference, _ = client.make(num_envs=2, seed=8)
    n_actions = made["spec"]["n_actions"]
    client.reset(handle)
    client.reset(reference)
    bad: list[Msg] = [
        step_msg(handle, [0]),
        step_msg(handle, [0, 0, 0]),
        step_msg(handle, []),
        step_msg(handle, [0, -1]),
        step_msg(handle, [n_actions, 0]),
        {"cmd": "step", "handle": handle, "actions": [0, 2**40]},
        {"cmd": "step", "handle": handle, "actions": b"\x00\x00\x00"},
        {"cmd": "step", "handle": handle, "actions": b"\x00" * 9},
    ]
    for msg in bad:
        expect_error(client.request(msg), "bad_action")
    assert client.step(handle, [1, 0]).content() == client.step(reference, [1, 0]).content()


def test_bad_action_names_the_env_and_agent(client: Client) -> None:
    handle, _ = client.make(num_envs=3)
    client.reset(handle)
    msg = expect_error(client.request(step_msg(handle, [0, 0, 7])), "bad_action")
    assert "env 2" in msg and "7" in msg


def test_not_offered_action_in_strict_scenario(client: Client) -> None:
    handle, _ = client.make(num_envs=1, seed=2, overrides={"env.invalid_action": "error"})
    b = client.reset(handle)
    for _ in range(100):
        if not b.mask[0, 0].all():
            break
        b = client.step(handle, [0])
    refused = int(np.flatnonzero(b.mask[0, 0] == 0)[0])
    msg = expect_error(client.request(step_msg(handle, [refused])), "bad_action")
    assert "not offered" in msg
    client.step(handle, [0])


def test_not_offered_action_is_replaced_by_wait(client: Client) -> None:
    handle, _ = client.make(num_envs=1, seed=2)
    b = client.reset(handle)
    for _ in range(100):
        if not b.mask[0, 0].all():
            break
        b = client.step(handle, [0])
    refused = int(np.flatnonzero(b.mask[0, 0] == 0)[0])
    b = client.step(handle, [refused])
    assert b.infos[0]["agents"][0]["replaced"] is True


def test_episode_over_before_reset(client: Client) -> None:
    handle, _ = client.make(num_envs=2)
    msg = expect_error(client.request({**step_msg(handle, [0, 0]), "id": 77}), "episode_over", 77)
    assert "reset" in msg


def test_limits(limited: str, connect: Callable[..., Client]) -> None:
    a, b = connect(limited), connect(limited)
    expect_error(
        a.request({"cmd": "make", "scenario": "t-junction-left", "num_envs": 5}), "limit_exceeded"
    )
    h1, _ = a.make(num_envs=4)
    # max_envs_total (6) is shared by all clients.
    msg = expect_error(
        b.request({"cmd": "make", "scenario": "t-junction-left", "num_envs": 4}), "limit_exceeded"
    )
    assert "6" in msg
    h2, _ = a.make(num_envs=1)
    # max_handles_per_client (2).
    expect_error(a.request({"cmd": "make", "scenario": "t-junction-left"}), "limit_exceeded")
    b.make(num_envs=1)
    a.close_handle(h1)
    a.make(num_envs=2)
    a.close_handle(h2)


def test_disconnected_client_handles_are_freed(
    start_server: Callable[..., Server], connect: Callable[..., Client]
) -> None:
    endpoint = start_server("--max-envs", "2").endpoint
    gone = connect(endpoint)
    gone.make(num_envs=2)
    gone.handles.clear()  # leave without closing
    gone.sock.close()
    time.sleep(0.5)
    connect(endpoint).make(num_envs=1)


def test_every_error_code_is_known(client: Client) -> None:
    """The codes this module provokes are the spec's (§8)."""
    text = SPEC.read_text()
    for code in ERROR_CODES:
        assert f"| `{code}` |" in text


# ------------------------------------------------------------------------------------------------
# Transport (§1).


def test_req_socket_works(server: str, connect: Callable[..., Client]) -> None:
    req = connect(server, kind=zmq.REQ)
    assert req.ok({"cmd": "hello", "v": 1})["protocol"] == 1
    handle, _ = req.make(num_envs=2)
    req.reset(handle)
    b = req.step(handle, [0, 0])
    assert b.obs.shape[0] == 2
    expect_error(req.raw(b"\xc1"), "malformed")
    req.close_handle(handle)


def test_dealer_with_empty_delimiter_gets_a_delimited_reply(client: Client) -> None:
    client.sock.send_multipart([b"", pack({"cmd": "hello", "id": 3})])
    frames = client.sock.recv_multipart()
    assert len(frames) == 2 and frames[0] == b""
    assert unpack(frames[1])["id"] == 3
    client.sock.send(pack({"cmd": "hello", "id": 4}))
    frames = client.sock.recv_multipart()
    assert len(frames) == 1 and unpack(frames[0])["id"] == 4


def test_pipelined_requests_come_back_in_order(client: Client) -> None:
    handle, _ = client.make(num_envs=2)
    client.send({"cmd": "reset", "handle": handle, "id": 0})
    for i in range(1, 30):
        if i % 3 == 0:
            client.send({"cmd": "hello", "id": i})
        else:
            client.send({**step_msg(handle, [0, 0]), "id": i})
    assert [client.recv()["id"] for _ in range(30)] == list(range(30))


GARBAGE: list[bytes | list[bytes]] = [
    b"\xc1",
    b"",
    random.Random(0).randbytes(200),
    pack([1, 2, 3]),
    pack({"cmd": "make", "scenario": "nope"}),
    pack({"cmd": "hello", "v": 99}),
    pack({"cmd": "step", "handle": "x"}),
    b"\x91" * 5000 + b"\x00",
    b"\xdd\xff\xff\xff\xff",
    pack({"cmd": "make", "toml": "[[[["}),
    [b"a", b"b", b"c"],
    random.Random(1).randbytes(100_000),
]


def test_garbage_client_does_not_disturb_a_working_one(
    server: str, connect: Callable[..., Client]
) -> None:
    """The good client's episode is bit-identical to a run without the garbage next to it."""

    def good_run(good: Client, between: Callable[[int], None]) -> list[Msg]:
        handle, _ = good.make(num_envs=3, seed=17)
        b = good.reset(handle)
        out = [b.content()]
        rng = np.random.default_rng(5)
        for _ in range(60):
            between(handle)
            b = good.step(handle, random_offered(b, rng))
            out.append(b.content())
        good.close_handle(handle)
        return out

    reference = good_run(connect(server), lambda handle: None)
    noisy = connect(server)
    bad = connect(server)
    bad_handle, _ = bad.make(num_envs=1)
    replies: list[Msg] = []
    counter = iter(range(10**6))

    def garbage(good_handle: int) -> None:
        i = next(counter)
        g = GARBAGE[i % len(GARBAGE)]
        if isinstance(g, list):
            bad.sock.send_multipart(g)
        else:
            bad.sock.send(g)
        # Requests on the good client's handle, and a bad step on its own.
        for msg in (
            step_msg(good_handle, [0, 0, 0]),
            {"cmd": "reset", "handle": good_handle},
            {"cmd": "close", "handle": good_handle},
            step_msg(bad_handle, [99]),
        ):
            bad.send(msg)
        replies.extend(bad.recv() for _ in range(5))

    assert good_run(noisy, garbage) == reference
    assert len(replies) == 5 * 60 and all(r["ok"] is False for r in replies)
    assert {r["error"]["code"] for r in replies} >= {"malformed", "unknown_handle", "episode_over"}


def test_many_clients_at_once(server: str, connect: Callable[..., Client]) -> None:
    """16 DEALER sockets with a request each in flight at once, 200 steps each."""
    clients = [connect(server) for _ in range(16)]
    handles = []
    for i, c in enumerate(clients):
        h, _ = c.make(num_envs=1, seed=1000 + i)
        c.reset(h)
        handles.append(h)
    poller = zmq.Poller()
    for c in clients:
        poller.register(c.sock, zmq.POLLIN)
    seen = 0
    for step in range(200):
        for c, h in zip(clients, handles, strict=True):
            c.send({**step_msg(h, [0]), "id": step})
        pending = set(range(len(clients)))
        deadline = time.monotonic() + 30
        while pending and time.monotonic() < deadline:
            ready = dict(poller.poll(1000))
            for i in list(pending):
                if clients[i].sock in ready:
                    r = clients[i].recv()
                    assert r["ok"] and r["id"] == step and r["handle"] == handles[i]
                    assert Batch.of(r).obs.shape == (1, 1, 160)
                    pending.discard(i)
                    seen += 1
        assert not pending, f"step {step}: no reply for clients {sorted(pending)}"
    assert seen == 16 * 200


def test_a_peer_that_never_reads_delays_nobody(
    start_server: Callable[..., Server],
    ctx: zmq.Context[zmq.Socket[bytes]],
    connect: Callable[..., Client],
) -> None:
    """§1.5: a peer that floods requests and never reads fills its queue (--peer-queue
    messages); after --send-timeout its replies are dropped at once, its handles are freed and
    one warning is logged, while a working client's steps keep coming back undelayed. Once the
    peer reads again it is answered again."""
    srv = start_server("--threads", "1", "--send-timeout", "0.2")
    good = connect(srv.endpoint)
    good.sock.setsockopt(zmq.RCVTIMEO, 3000)
    handle, _ = good.make(num_envs=1, seed=3)
    good.reset(handle)
    deaf = ctx.socket(zmq.DEALER)
    deaf.setsockopt(zmq.LINGER, 0)
    deaf.setsockopt(zmq.RCVHWM, 1)
    deaf.setsockopt(zmq.RCVBUF, 4096)
    deaf.setsockopt(zmq.SNDHWM, 0)
    deaf.setsockopt(zmq.RCVTIMEO, 5000)
    deaf.connect(srv.endpoint)
    try:
        deaf.send(pack({"cmd": "make", "v": 1, "scenario": "t-junction-left"}))
        deaf_handle = unpack(deaf.recv())["handle"]
        # Malformed: each gets a small error reply it never reads. Enough of them to fill the
        # kernel's socket buffers (MBs) as well as the server's queue for the peer.
        for _ in range(200_000):
            deaf.send(b"\xc1")
        for _ in range(30):
            t0 = time.monotonic()
            b = Batch.of(good.request(step_msg(handle, [0])))
            assert time.monotonic() - t0 < 1.0, "a working client waited on the deaf one"
            assert b.obs.shape == (1, 1, 160)
            if b.terminated.any() or b.truncated.any():
                good.reset(handle)
            for _ in range(400):
                deaf.send(b"\xc1")
        deadline = time.monotonic() + 20
        while "not reading its replies" not in srv.output() and time.monotonic() < deadline:
            b = Batch.of(good.request(step_msg(handle, [0])))  # still served meanwhile
            if b.terminated.any() or b.truncated.any():
                good.reset(handle)
            time.sleep(0.05)
        time.sleep(0.5)
        assert srv.output().count("not reading its replies") == 1, srv.output()[-2000:]
        # The peer reads its backlog, then is answered again; its handle was freed.
        with contextlib.suppress(zmq.Again):
            deaf.setsockopt(zmq.RCVTIMEO, 500)
            while True:
                deaf.recv()
        deaf.setsockopt(zmq.RCVTIMEO, 5000)
        deaf.send(pack(step_msg(deaf_handle, [0])))
        reply = unpack(deaf.recv())
        assert reply["ok"] is False and reply["error"]["code"] == "unknown_handle", reply
    finally:
        deaf.close(linger=0)


# ------------------------------------------------------------------------------------------------
# The process (§1.1, §1.6).


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_stops_the_server_cleanly(
    start_server: Callable[..., Server], connect: Callable[..., Client], sig: int
) -> None:
    srv = start_server()
    c = connect(srv.endpoint)
    handle, _ = c.make(num_envs=2)
    c.reset(handle)
    c.handles.clear()
    t0 = time.monotonic()
    code = srv.stop(sig, timeout=10)
    elapsed = time.monotonic() - t0
    assert code == 0, srv.output()
    assert elapsed < 5, f"took {elapsed:.1f} s to stop"
    assert "panicked" not in srv.output()


def test_ipc_endpoint_replaces_a_stale_socket_file(
    start_server: Callable[..., Server],
    connect: Callable[..., Client],
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    path = tmp_path_factory.mktemp("ipc") / "j.sock"
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(str(path))
    stale.close()  # leaves the file behind, as a killed server would
    assert path.is_socket()
    srv = start_server(endpoint=f"ipc://{path}")
    c = connect(srv.endpoint)
    handle, _ = c.make(num_envs=2)
    c.reset(handle)
    c.step(handle, [0, 0])
    c.close()
    assert srv.stop() == 0, srv.output()
    assert not path.exists(), "the server removes its socket file when it stops"


def test_ipc_endpoint_refuses_to_remove_other_files(
    start_server: Callable[..., Server], tmp_path_factory: pytest.TempPathFactory
) -> None:
    path = tmp_path_factory.mktemp("ipc") / "not-a-socket"
    path.write_text("keep me")
    srv = start_server(endpoint=f"ipc://{path}", ready=False)
    code = srv.proc.wait(timeout=20)
    srv.stop()
    assert code != 0 and code != 101, srv.output()
    assert "not a socket" in srv.output()
    assert path.read_text() == "keep me"


# ------------------------------------------------------------------------------------------------
# The spec's worked example (§11) against the live server.


def spec_examples() -> list[tuple[str, bytes]]:
    blocks = re.findall(
        r"^```msgpack-hex name=(\S+) type=\S+\n(.*?)^```",
        SPEC.read_text(),
        re.MULTILINE | re.DOTALL,
    )
    return [(name, bytes.fromhex(body)) for name, body in blocks]


def skeleton(v: Any) -> Any:
    """The structure of a message: key sets, types, list lengths and bin lengths; nil matches
    anything."""
    if isinstance(v, dict):
        return {k: skeleton(x) for k, x in v.items()}
    if isinstance(v, list):
        return [skeleton(x) for x in v]
    if isinstance(v, bytes):
        return ("bin", len(v))
    if v is None:
        return None
    if isinstance(v, str):
        return "str"
    return type(v).__name__


def same_shape(got: Any, want: Any, where: str = "") -> list[str]:
    if want is None or got is None:
        return []
    if isinstance(want, dict) and isinstance(got, dict):
        diffs = [f"{where}: keys {sorted(got)} != {sorted(want)}"] if set(got) != set(want) else []
        for k in set(got) & set(want):
            diffs += same_shape(got[k], want[k], f"{where}.{k}")
        return diffs
    if isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            return [f"{where}: {len(got)} elements, the spec shows {len(want)}"]
        return [
            d
            for i, (g, w) in enumerate(zip(got, want, strict=True))
            for d in same_shape(g, w, f"{where}[{i}]")
        ]
    return [] if got == want else [f"{where}: {got} != {want}"]


def test_spec_example_exchange_is_replayed_byte_for_byte(
    start_server: Callable[..., Server], connect: Callable[..., Client]
) -> None:
    """§11 was written by tests/gen_protocol_examples.py from a server started as this one is
    (fresh, --threads 2, default limits): its request bytes, sent as they are, get exactly its
    reply bytes back."""
    examples = spec_examples()
    names = [n for n, _ in examples]
    assert names[:2] == ["hello-request", "hello-reply"] and len(examples) % 2 == 0, names
    srv = start_server("--threads", "2")
    c = connect(srv.endpoint)
    for (req_name, req_bytes), (rep_name, rep_bytes) in zip(
        examples[::2], examples[1::2], strict=True
    ):
        assert req_name.removesuffix("-request") == rep_name.removesuffix("-reply")
        c.sock.send(req_bytes)
        got = c.sock.recv()
        assert got == rep_bytes, (
            f"{rep_name}: the live server's reply differs from docs/protocol.md §11 "
            f"({len(got)} vs {len(rep_bytes)} bytes): {unpack(got)!r:.600}\nif the change is "
            "intended, rerun `.venv/bin/python tests/gen_protocol_examples.py --write`"
        )
