"""Server step round trips from Python beside a bare ZeroMQ + MessagePack echo of the same sizes.

    .venv/bin/python bench/transport.py [--seconds 3] [--envs 1,16,64,256] [--set K=V]
        [--pipelined 256] [--json]

Starts `junction serve` and `junction echo` on free loopback ports and steps each batch size with
uniformly random offered actions for a few seconds. Each timed step is followed by a timed echo
of exactly that reply's size, and by the same step through the `junction_gym` client on a second
handle, so all three see the same machine load. Prints a table (median and p99 latency,
env-steps/s, ratios to the echo) and, with --json, one JSON object on the last line. With
--pipelined N it also measures two N-env handles kept in flight (double buffering: the actions
for one batch are chosen while the server steps the other), as a trainer with two vector envs
does (JunctionVectorEnv.step_async / step_wait).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import time
from pathlib import Path
from typing import Any, cast

import msgpack
import numpy as np
import zmq

from junction_gym.client import Client
from junction_gym.server import free_tcp_port as free_port

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "junction"


class Conn:
    def __init__(self, endpoint: str) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)

    def call(self, msg: dict[str, object]) -> dict[str, object]:
        self.sock.send(msgpack.packb(msg, use_bin_type=True))
        if not self.sock.poll(10_000):
            raise TimeoutError(f"no reply to {msg.get('cmd')}")
        reply: dict[str, object] = msgpack.unpackb(self.sock.recv(), raw=False)
        return reply

    def call_raw(self, msg: bytes) -> bytes:
        self.sock.send(msg)
        if not self.sock.poll(10_000):
            raise TimeoutError("no reply")
        return bytes(self.sock.recv())


def wait_ready(conn: Conn, cmd: dict[str, object]) -> None:
    for _ in range(100):
        conn.sock.send(msgpack.packb(cmd, use_bin_type=True))
        if conn.sock.poll(100):
            conn.sock.recv()
            # Answers to earlier tries may still arrive: drain them.
            while conn.sock.poll(300):
                conn.sock.recv()
            return
    raise RuntimeError("server did not answer")


def offered(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Uniform over the offered actions, vectorised: argmax of random keys on offered slots."""
    keys = rng.random(mask.shape) * mask
    return keys.argmax(axis=1)


def make_raw(conn: Conn, n: int, seed: int, overrides: dict[str, object]) -> int:
    """A handle of n envs of t-junction-left, made with plain pyzmq + msgpack."""
    made = conn.call(
        {
            "cmd": "make",
            "scenario": "t-junction-left",
            "num_envs": n,
            "seed": seed,
            "overrides": overrides,
        }
    )
    return int(cast(int, made["handle"]))


def bench_steps(
    conn: Conn,
    echo: Conn,
    client: Client,
    n: int,
    seconds: float,
    rng: np.random.Generator,
    overrides: dict[str, object],
) -> dict[str, float]:
    handle = make_raw(conn, n, 1, overrides)
    reply = conn.call({"cmd": "reset", "handle": handle})
    other = client.make("t-junction-left", overrides=overrides, num_envs=n, seed=1).handle
    batch = client.reset(other)
    lat: list[float] = []
    echo_lat: list[float] = []
    client_lat: list[float] = []
    sizes: list[int] = []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        mask = np.frombuffer(reply["mask"], dtype=np.uint8).reshape(reply["mask_shape"])[:, 0, :]
        actions = offered(mask, rng).astype("<i4").tobytes()
        req = msgpack.packb(
            {"cmd": "step", "handle": handle, "actions": actions}, use_bin_type=True
        )
        t0 = time.perf_counter()
        raw = conn.call_raw(req)
        reply = msgpack.unpackb(raw, raw=False)
        np.frombuffer(reply["obs"], dtype="<f4")  # what a client does with it: a view
        lat.append(time.perf_counter() - t0)
        sizes.append(len(raw))
        # The transport's floor for exactly this reply size, under the same load.
        ereq = msgpack.packb({"cmd": "echo", "size": len(raw)}, use_bin_type=True)
        t0 = time.perf_counter()
        msgpack.unpackb(echo.call_raw(ereq), raw=False)
        echo_lat.append(time.perf_counter() - t0)
        # The same step through junction_gym's client (its Batch: numpy views, infos).
        acts = offered(batch.mask[:, 0, :], rng)[:, None]
        t0 = time.perf_counter()
        batch = client.step(other, acts)
        client_lat.append(time.perf_counter() - t0)
    conn.call({"cmd": "close", "handle": handle})
    client.close_handle(other)
    arr, echo_arr, client_arr = np.array(lat), np.array(echo_lat), np.array(client_lat)
    median = float(np.median(arr) * 1e6)
    echo_median = float(np.median(echo_arr) * 1e6)
    client_median = float(np.median(client_arr) * 1e6)
    return {
        "envs": n,
        "requests": len(lat),
        "reply_bytes": float(np.median(sizes)),
        "median_us": median,
        "p99_us": float(np.percentile(arr, 99) * 1e6),
        "env_steps_per_second": n * len(lat) / float(arr.sum()),
        "echo_median_us": echo_median,
        "echo_p99_us": float(np.percentile(echo_arr, 99) * 1e6),
        "ratio_to_echo": median / echo_median,
        "client_median_us": client_median,
        "client_ratio_to_echo": client_median / echo_median,
        "client_env_steps_per_second": n * len(client_lat) / float(client_arr.sum()),
    }


def bench_pipelined(
    conn: Conn,
    client: Client,
    n: int,
    seconds: float,
    rng: np.random.Generator,
    overrides: dict[str, object],
) -> dict[str, float]:
    """Two n-env handles with a step always in flight (double buffering): the actions for one
    batch are chosen while the server steps the other. Throughput over the loop's wall time,
    action choice included; once with plain pyzmq + msgpack, once through junction_gym."""

    def make_two(make: Any) -> list[int]:
        return [make(seed) for seed in (1, 2)]

    handles = make_two(lambda seed: make_raw(conn, n, seed, overrides))
    masks = []
    for h in handles:
        reply = conn.call({"cmd": "reset", "handle": h})
        masks.append(np.frombuffer(cast(bytes, reply["mask"]), np.uint8).reshape(n, -1))

    def send(h: int, mask: np.ndarray) -> None:
        actions = offered(mask, rng).astype("<i4").tobytes()
        conn.sock.send(
            msgpack.packb({"cmd": "step", "handle": h, "actions": actions}, use_bin_type=True)
        )

    def recv() -> np.ndarray:
        reply = msgpack.unpackb(conn.sock.recv(), raw=False)
        np.frombuffer(reply["obs"], dtype="<f4")
        return np.frombuffer(reply["mask"], np.uint8).reshape(n, -1)

    for h, m in zip(handles, masks, strict=True):
        send(h, m)
    steps, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        for h in handles:  # replies come in request order: handle 0's, then handle 1's
            send(h, recv())
            steps += 1
    raw_rate = n * steps / elapsed
    for _ in handles:
        recv()
    for h in handles:
        conn.call({"cmd": "close", "handle": h})

    ours = make_two(
        lambda seed: (
            client.make("t-junction-left", overrides=overrides, num_envs=n, seed=seed).handle
        )
    )
    pending = []
    for h in ours:
        batch = client.reset(h)
        pending.append(client.step_async(h, offered(batch.mask[:, 0, :], rng)[:, None]))
    steps, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        for k, h in enumerate(ours):
            batch = client.step_wait(pending[k])
            pending[k] = client.step_async(h, offered(batch.mask[:, 0, :], rng)[:, None])
            steps += 1
    client_rate = n * steps / elapsed
    for k, h in enumerate(ours):
        client.step_wait(pending[k])
        client.close_handle(h)
    return {
        "envs": n,
        "in_flight": 2,
        "env_steps_per_second": raw_rate,
        "client_env_steps_per_second": client_rate,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--envs", default="1,16,64,256")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="scenario override, e.g. env.traffic=continue or env.fast_forward=false",
    )
    ap.add_argument(
        "--pipelined",
        type=int,
        default=0,
        metavar="N",
        help="also measure two N-env batches kept in flight (double buffering)",
    )
    ap.add_argument(
        "--threads", type=int, default=0, help="the server's --threads (default: all cores)"
    )
    ap.add_argument(
        "--bin",
        action="append",
        default=[],
        metavar="PATH",
        help="the junction binary to measure (default: this checkout's release build); give it "
        "twice or more to measure several builds one after the other in the same run",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    sizes = [int(x) for x in args.envs.split(",")]
    overrides: dict[str, object] = {}
    for kv in args.set:
        key, _, raw = kv.partition("=")
        value: object = {"true": True, "false": False}.get(raw, raw)
        if isinstance(value, str):
            with contextlib.suppress(ValueError):
                value = float(raw)
        overrides[key] = value
    binaries = [Path(b) for b in args.bin] or [BIN]
    runs = [measure(b, args, sizes, overrides) for b in binaries]
    for binary, (rows, pipelined) in zip(binaries, runs, strict=True):
        if len(binaries) > 1:
            print(f"{binary}:")
        report(rows, pipelined)
    if args.json:
        if len(binaries) == 1:
            print(json.dumps({"rows": runs[0][0], "pipelined": runs[0][1]}))
        else:
            print(
                json.dumps(
                    [
                        {"bin": str(b), "rows": r, "pipelined": p}
                        for b, (r, p) in zip(binaries, runs, strict=True)
                    ]
                )
            )


def measure(
    binary: Path, args: argparse.Namespace, sizes: list[int], overrides: dict[str, object]
) -> tuple[list[dict[str, float]], dict[str, float] | None]:
    sp, ep = free_port(), free_port()
    serve = subprocess.Popen(
        [str(binary), "serve", "--endpoint", f"tcp://127.0.0.1:{sp}", "--log-level", "warn"]
        + (["--threads", str(args.threads)] if args.threads else [])
    )
    echo = subprocess.Popen([str(binary), "echo", "--endpoint", f"tcp://127.0.0.1:{ep}"])
    rows = []
    try:
        srv, ech = Conn(f"tcp://127.0.0.1:{sp}"), Conn(f"tcp://127.0.0.1:{ep}")
        wait_ready(srv, {"cmd": "hello"})
        wait_ready(ech, {"cmd": "echo", "size": 1})
        client = Client(f"tcp://127.0.0.1:{sp}", timeout=60.0)
        rng = np.random.default_rng(0)
        for n in sizes:
            rows.append(bench_steps(srv, ech, client, n, args.seconds, rng, overrides))
        pipelined = (
            bench_pipelined(srv, client, args.pipelined, args.seconds, rng, overrides)
            if args.pipelined
            else None
        )
        client.close()
    finally:
        for p in (serve, echo):
            p.terminate()
            p.wait(timeout=10)
    return rows, pipelined


def report(rows: list[dict[str, float]], pipelined: dict[str, float] | None) -> None:
    cols = [
        ("envs", "envs", 5, ".0f"),
        ("reply B", "reply_bytes", 9, ".0f"),
        ("median µs", "median_us", 10, ".1f"),
        ("p99 µs", "p99_us", 9, ".1f"),
        ("echo med", "echo_median_us", 9, ".1f"),
        ("echo p99", "echo_p99_us", 9, ".1f"),
        ("ratio", "ratio_to_echo", 6, ".2f"),
        ("env-steps/s", "env_steps_per_second", 12, ".0f"),
        ("gym med", "client_median_us", 9, ".1f"),
        ("ratio", "client_ratio_to_echo", 6, ".2f"),
        ("gym steps/s", "client_env_steps_per_second", 12, ".0f"),
    ]
    print(" ".join(f"{title:>{w}}" for title, _, w, _ in cols))
    for r in rows:
        print(" ".join(f"{float(r[key]):>{w}{fmt}}" for _, key, w, fmt in cols))
    if pipelined is not None:
        print(
            f"two {pipelined['envs']:.0f}-env batches in flight: "
            f"{pipelined['env_steps_per_second']:,.0f} env-steps/s (pyzmq + msgpack), "
            f"{pipelined['client_env_steps_per_second']:,.0f} (junction_gym)"
        )


if __name__ == "__main__":
    main()
