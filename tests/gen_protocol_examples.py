"""Regenerate the worked example exchange of docs/protocol.md from a real server.

    .venv/bin/python tests/gen_protocol_examples.py          # print the section
    .venv/bin/python tests/gen_protocol_examples.py --write  # replace it in docs/protocol.md

The section between the BEGIN/END GENERATED EXAMPLES markers is rewritten: each message is
shown in JSON-like notation and as the hex of its MessagePack bytes (requests as Python msgpack
encodes them, replies exactly as the server sent them). `protocol/tests/spec_examples.rs`
decodes every `msgpack-hex` block into the protocol crate's types, and tests/test_server.py
replays the requests against a live server and compares the replies' structure, so rerun this
script whenever the simulation or the messages change.
"""

from __future__ import annotations

import argparse
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import zmq

from junction_gym import find_binary
from junction_gym.server import free_tcp_port as free_port

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "protocol.md"
BEGIN = "<!-- BEGIN GENERATED EXAMPLES (tests/gen_protocol_examples.py) -->"
END = "<!-- END GENERATED EXAMPLES -->"

#: Bins up to this many bytes are shown in full in the JSON-like notation.
SHOW_BIN = 16
#: Messages up to this many bytes have their hex shown inline; longer ones in a <details> block.
INLINE_HEX = 160

# (name, protocol type of the request, protocol type of the reply, title, request)
EXCHANGE: list[tuple[str, str, str, str, dict[str, Any]]] = [
    (
        "hello",
        "Hello",
        "HelloReply",
        "`hello`: versions and limits",
        {"cmd": "hello", "v": 1, "id": 1, "client": "example"},
    ),
    (
        "scenarios",
        "Bare",
        "ScenariosReply",
        "`scenarios`: the built-in scenarios",
        {"cmd": "scenarios", "v": 1, "id": 2},
    ),
    (
        "make",
        "Make",
        "MakeReply",
        "`make`: two envs of `t-junction-left`",
        {
            "cmd": "make",
            "v": 1,
            "id": 3,
            "scenario": "t-junction-left",
            "overrides": {"density": 0.2},
            "num_envs": 2,
            "seed": 42,
            "autoreset": "next-step",
        },
    ),
    (
        "reset",
        "Reset",
        "BatchReply",
        "`reset`: start both envs (seeds 42 and 43)",
        {"cmd": "reset", "v": 1, "id": 4, "handle": 1},
    ),
    (
        "step",
        "Step",
        "BatchReply",
        "`step`: env 0 goes with action 3, env 1 waits (actions as `bin` int32)",
        {"cmd": "step", "v": 1, "id": 5, "handle": 1, "actions": struct.pack("<2i", 3, 0)},
    ),
    (
        "error",
        "Step",
        "ErrorReply",
        "An error: `step` with one action for two envs",
        {"cmd": "step", "v": 1, "id": 6, "handle": 1, "actions": [0]},
    ),
    (
        "render",
        "RenderRequest",
        "RenderReply",
        "`render`: env 1 as a tiny 8 × 4 RGB frame",
        {"cmd": "render", "v": 1, "id": 7, "handle": 1, "env": 1, "width": 8, "height": 4},
    ),
    (
        "close",
        "Close",
        "OkReply",
        "`close`: free the handle",
        {"cmd": "close", "v": 1, "id": 8, "handle": 1},
    ),
]


def fmt_bin(b: bytes) -> str:
    shown = " ".join(f"{x:02x}" for x in b[:SHOW_BIN])
    more = " …" if len(b) > SHOW_BIN else ""
    return f"<bin {len(b)}: {shown}{more}>"


def fmt(v: Any, indent: int = 0, width: int = 96) -> str:
    """JSON-like notation: maps and arrays as in JSON, `bin` as <bin LENGTH: bytes>."""
    flat = fmt_flat(v)
    if len(flat) + indent <= width or not isinstance(v, dict | list):
        return flat
    pad = " " * (indent + 2)
    if isinstance(v, dict):
        items = [f"{pad}{fmt_flat(k)}: {fmt(x, indent + 2, width)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + " " * indent + "}"
    items = [f"{pad}{fmt(x, indent + 2, width)}" for x in v]
    return "[\n" + ",\n".join(items) + "\n" + " " * indent + "]"


def fmt_flat(v: Any) -> str:
    if v is None:
        return "null"
    if v is True:
        return "true"
    if v is False:
        return "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, bytes):
        return fmt_bin(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{fmt_flat(k)}: {fmt_flat(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(fmt_flat(x) for x in v) + "]"
    return repr(v)


def hex_lines(b: bytes, per_line: int = 32) -> str:
    return "\n".join(
        " ".join(f"{x:02x}" for x in b[i : i + per_line]) for i in range(0, len(b), per_line)
    )


def decoded_batch(r: dict[str, Any]) -> list[str]:
    """A few decoded arrays of a batch reply, for the reader."""
    n, na, obs_len = r["obs_shape"]
    n_actions = r["mask_shape"][2]
    mask = [list(r["mask"][i * n_actions : (i + 1) * n_actions]) for i in range(n * na)]
    reward = list(struct.unpack(f"<{n * na}f", r["reward"]))
    ego = []
    for i in range(n * na):
        start = (i * obs_len + obs_len - 4) * 4
        ego.append([round(x, 4) for x in struct.unpack("<4f", r["obs"][start : start + 16])])
    return [
        f"mask       = {mask}   (per [env, agent]: wait, go 0.5, go 1.0, go 1.5)",
        f"reward     = {[round(x, 6) for x in reward]}",
        f"terminated = {list(r['terminated'])}, truncated = {list(r['truncated'])}, "
        f"active = {list(r['active'])}",
        f"obs[e, a, 156:160] (the ego vector: speed, progress, steps_left, committed) = {ego}",
    ]


def block(name: str, kind: str, typ: str, title: str, raw: bytes, decoded: dict[str, Any]) -> str:
    out = [f"{title} ({len(raw)} bytes):", "", "```text", fmt(decoded), "```", ""]
    if kind == "reply" and "obs_shape" in decoded:
        out += ["Decoded:", "", "```text", *decoded_batch(decoded), "```", ""]
    fence = f"```msgpack-hex name={name}-{kind} type={typ}"
    if len(raw) <= INLINE_HEX:
        out += [fence, hex_lines(raw), "```", ""]
    else:
        out += [
            "```text",
            hex_lines(raw[:64]) + f"\n… ({len(raw) - 64} more bytes)",
            "```",
            "",
            f"<details><summary>All {len(raw)} bytes of <code>{name}-{kind}</code></summary>",
            "",
            fence,
            hex_lines(raw),
            "```",
            "",
            "</details>",
            "",
        ]
    return "\n".join(out)


def generate(binary: Path) -> str:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [str(binary), "serve", "--endpoint", endpoint, "--threads", "2", "--log-level", "warn"],
        stdin=subprocess.DEVNULL,
    )
    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 10_000)
    sock.connect(endpoint)
    sections = []
    try:
        time.sleep(0.3)
        for i, (name, req_type, rep_type, title, msg) in enumerate(EXCHANGE, start=1):
            raw_req = msgpack.packb(msg)
            sock.send(raw_req)
            raw_rep = sock.recv()
            rep = msgpack.unpackb(raw_rep)
            sections.append(
                "\n".join(
                    [
                        f"#### {i}. {title}",
                        "",
                        block(name, "request", req_type, "Request", raw_req, msg),
                        block(name, "reply", rep_type, "Reply", raw_rep, rep),
                    ]
                )
            )
    finally:
        sock.close()
        ctx.term()
        proc.terminate()
        proc.wait(timeout=10)
    return "\n".join(sections).rstrip() + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="replace the section in docs/protocol.md")
    args = ap.parse_args()
    text = generate(find_binary(search_from=REPO))
    if not args.write:
        sys.stdout.write(text)
        return 0
    doc = DOC.read_text(encoding="utf-8")
    head, sep, rest = doc.partition(BEGIN)
    _, sep2, tail = rest.partition(END)
    if not sep or not sep2:
        sys.exit(f"{DOC}: the {BEGIN!r} … {END!r} markers are missing")
    DOC.write_text(head + BEGIN + "\n\n" + text + "\n" + END + tail, encoding="utf-8")
    print(f"rewrote the examples in {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
