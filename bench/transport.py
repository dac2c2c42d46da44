"""Server step round trips from Python beside a bare ZeroMQ + MessagePack echo of the same sizes.

    .venv/bin/python bench/transport.py [--seconds 3] [--envs 1,16,64,256] [--set K=V] [--json]

Starts `junction serve` and `junction echo` on free loopback ports, steps each batch size with
uniformly random offered actions for a few seconds, then times echo replies of exactly the
measured step-reply size. Prints a table (median and p99 latency, env-steps/s, ratio to the echo)
and, with --json, one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "junction"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


def bench_steps(
    conn: Conn, n: int, seconds: float, rng: np.random.Generator, overrides: dict[str, object]
) -> dict[str, float]:
    made = conn.call(
        {
            "cmd": "make",
            "scenario": "t-junction-left",
            "num_envs": n,
            "seed": 1,
            "overrides": overrides,
        }
    )
    handle = made["handle"]
    reply = conn.call({"cmd": "reset", "handle": handle})
    lat: list[float] = []
    sizes: list[int] = []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        mask = np.frombuffer(reply["mask"], dtype=np.uint8).reshape(reply["mask_shape"])[:, 0, :]
        # Uniform over the offered actions, vectorised: argmax of random keys on offered slots.
        keys = rng.random(mask.shape) * mask
        actions = keys.argmax(axis=1).astype("<i4").tobytes()
        req = msgpack.packb(
            {"cmd": "step", "handle": handle, "actions": actions}, use_bin_type=True
        )
        t0 = time.perf_counter()
        raw = conn.call_raw(req)
        reply = msgpack.unpackb(raw, raw=False)
        np.frombuffer(reply["obs"], dtype="<f4")  # what a client does with it: a view
        lat.append(time.perf_counter() - t0)
        sizes.append(len(raw))
    conn.call({"cmd": "close", "handle": handle})
    arr = np.array(lat)
    return {
        "envs": n,
        "requests": len(lat),
        "reply_bytes": float(np.median(sizes)),
        "median_us": float(np.median(arr) * 1e6),
        "p99_us": float(np.percentile(arr, 99) * 1e6),
        "env_steps_per_second": n * len(lat) / float(arr.sum()),
    }


def bench_echo(conn: Conn, size: int, count: int) -> dict[str, float]:
    req = msgpack.packb({"cmd": "echo", "size": size}, use_bin_type=True)
    lat = []
    for _ in range(count):
        t0 = time.perf_counter()
        raw = conn.call_raw(req)
        msgpack.unpackb(raw, raw=False)
        lat.append(time.perf_counter() - t0)
    arr = np.array(lat)
    return {"median_us": float(np.median(arr) * 1e6), "p99_us": float(np.percentile(arr, 99) * 1e6)}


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
    sp, ep = free_port(), free_port()
    serve = subprocess.Popen(
        [str(BIN), "serve", "--endpoint", f"tcp://127.0.0.1:{sp}", "--log-level", "warn"]
    )
    echo = subprocess.Popen([str(BIN), "echo", "--endpoint", f"tcp://127.0.0.1:{ep}"])
    rows = []
    try:
        srv, ech = Conn(f"tcp://127.0.0.1:{sp}"), Conn(f"tcp://127.0.0.1:{ep}")
        wait_ready(srv, {"cmd": "hello"})
        wait_ready(ech, {"cmd": "echo", "size": 1})
        rng = np.random.default_rng(0)
        for n in sizes:
            s = bench_steps(srv, n, args.seconds, rng, overrides)
            e = bench_echo(ech, int(s["reply_bytes"]), max(200, min(int(s["requests"]), 5000)))
            s["echo_median_us"] = e["median_us"]
            s["echo_p99_us"] = e["p99_us"]
            s["ratio_to_echo"] = s["median_us"] / e["median_us"]
            rows.append(s)
    finally:
        for p in (serve, echo):
            p.terminate()
            p.wait(timeout=10)
    cols = [
        ("envs", "envs", 5, ".0f"),
        ("reply B", "reply_bytes", 9, ".0f"),
        ("median µs", "median_us", 10, ".1f"),
        ("p99 µs", "p99_us", 9, ".1f"),
        ("echo med", "echo_median_us", 9, ".1f"),
        ("echo p99", "echo_p99_us", 9, ".1f"),
        ("ratio", "ratio_to_echo", 6, ".2f"),
        ("env-steps/s", "env_steps_per_second", 12, ".0f"),
    ]
    print(" ".join(f"{title:>{w}}" for title, _, w, _ in cols))
    for r in rows:
        print(" ".join(f"{float(r[key]):>{w}{fmt}}" for _, key, w, fmt in cols))
    if args.json:
        print(json.dumps({"rows": rows}))


if __name__ == "__main__":
    main()
