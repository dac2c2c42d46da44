"""Determinism: the same seeds and actions give bit-identical trajectories
whatever the server's thread count, the batch size, the autoreset mode, and the client (the
Python client here, the Rust client in ``clients/rust/examples/trajectory.rs``).

Every test plays the same fixed, mask-driven action sequence (:func:`policy`) and compares the
raw bytes of each env's slice of every reply (observation, mask, reward, flags).
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from junction_gym import Batch, Client, Server

STEPS = 40
SEED = 1234
DENSITY = 0.2
FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3
U64 = (1 << 64) - 1

# One reply, per env: the bytes of its slice of every block, and its info (or None).
Record = list[tuple[bytes, dict[str, Any] | None]]


def policy(batch: Batch, k: int, env_offset: int = 0) -> npt.NDArray[np.int32]:
    """Step k (1-based): agent a of env e takes offered action number (k + 3e + a) mod count.

    ``env_offset`` is the env's index in the reference batch, for a handle holding one env of
    it. The Rust example implements the same rule.
    """
    n, na = batch.mask.shape[:2]
    actions = np.zeros((n, na), dtype=np.int32)
    for e in range(n):
        for a in range(na):
            offered = np.flatnonzero(batch.mask[e, a])
            if batch.active[e, a] and offered.size:
                actions[e, a] = offered[(k + 3 * (e + env_offset) + a) % offered.size]
    return actions


def env_bytes(batch: Batch, e: int) -> bytes:
    """Env e's slice of every block of a reply, as on the wire (little-endian)."""
    return b"".join(
        [
            batch.obs[e].astype("<f4").tobytes(),
            batch.mask[e].astype(np.uint8).tobytes(),
            batch.reward[e].astype("<f4").tobytes(),
            batch.terminated[e].astype(np.uint8).tobytes(),
            batch.truncated[e].astype(np.uint8).tobytes(),
            batch.active[e].astype(np.uint8).tobytes(),
        ]
    )


def record(batch: Batch) -> Record:
    infos = {int(i["env"]): dict(i) for i in batch.infos}
    for info in infos.values():
        info.pop("env")
    return [(env_bytes(batch, e), infos.get(e)) for e in range(batch.num_envs)]


def fnv1a(data: bytes) -> int:
    h = FNV_OFFSET
    for b in data:
        h = ((h ^ b) * FNV_PRIME) & U64
    return h


def env_done(batch: Batch, e: int) -> bool:
    return bool(batch.terminated[e].all() or batch.truncated[e].all())


def play(
    client: Client,
    scenario: str,
    num_envs: int,
    seed: int,
    *,
    autoreset: str = "next-step",
    env_offset: int = 0,
    steps: int = STEPS,
) -> list[Record]:
    """The reset reply and `steps` step replies. With autoreset "disabled", envs that are over
    are reset (continuing their seed sequence) before the next step, so the others go on."""
    made = client.make(
        scenario, overrides={"density": DENSITY}, num_envs=num_envs, seed=seed, autoreset=autoreset
    )
    batch = client.reset(made.handle)
    out = [record(batch)]
    for k in range(1, steps + 1):
        if autoreset == "disabled":
            over = [e for e in range(num_envs) if env_done(batch, e)]
            if over:
                batch = client.reset(made.handle, envs=over)
        batch = client.step(made.handle, policy(batch, k, env_offset))
        out.append(record(batch))
    client.close_handle(made.handle)
    return out


@pytest.fixture(scope="module")
def servers(junction_bin: Path) -> Iterator[dict[int, Server]]:
    """Two servers that differ only in their worker thread count."""
    started = {
        t: Server(binary=junction_bin, transport="tcp", threads=t, log_level="warn") for t in (1, 2)
    }
    try:
        yield started
    finally:
        for s in started.values():
            s.close()


@pytest.fixture
def client(servers: dict[int, Server]) -> Iterator[Client]:
    c = servers[2].client()
    try:
        yield c
    finally:
        c.close()


def assert_same(a: list[Record], b: list[Record], what: str) -> None:
    assert len(a) == len(b), what
    for k, (ra, rb) in enumerate(zip(a, b, strict=True)):
        for e, (xa, xb) in enumerate(zip(ra, rb, strict=True)):
            assert xa[0] == xb[0], f"{what}: step {k} env {e}: the replies' bytes differ"
            assert xa[1] == xb[1], f"{what}: step {k} env {e}: infos differ: {xa[1]} vs {xb[1]}"


def ended(run: list[Record]) -> int:
    """How many episodes ended in a run (the trajectories are not vacuous)."""
    return sum(
        1
        for r in run
        for _, info in r
        if info is not None and any(a.get("episode") for a in info.get("agents", []))
    )


# Two-ego episodes last longer: the second agent's trial starts at its own first offered go.
@pytest.mark.parametrize(
    ("scenario", "num_envs", "steps"),
    [("t-junction-left", 16, STEPS), ("t-junction-two-egos", 8, 3 * STEPS)],
)
def test_thread_counts_give_identical_trajectories(
    servers: dict[int, Server], scenario: str, num_envs: int, steps: int
) -> None:
    runs = {}
    for threads, server in servers.items():
        with server.client() as c:
            runs[threads] = play(c, scenario, num_envs, SEED, steps=steps)
    assert_same(runs[1], runs[2], f"{scenario}: --threads 1 vs 2")
    assert ended(runs[1]) >= num_envs, "few episodes ended: the comparison would be weak"


@pytest.mark.parametrize("scenario", ["t-junction-left", "t-junction-two-egos"])
def test_env_of_a_batch_equals_the_env_alone(client: Client, scenario: str) -> None:
    """Env i of a 16-env handle made with seed S is the 1-env handle made with seed S + i."""
    n = 16
    batched = play(client, scenario, n, SEED)
    for i in range(n):
        alone = play(client, scenario, 1, SEED + i, env_offset=i)
        column = [[r[i]] for r in batched]
        assert_same(column, alone, f"{scenario}: env {i} of {n} vs alone with seed {SEED + i}")


def test_seeds_wrap_around_like_single_envs(client: Client) -> None:
    """Seed + i is taken mod 2⁶⁴: a batch that starts at 2⁶⁴ − 2 equals single envs."""
    top = U64 - 1
    batched = play(client, "t-junction-left", 4, top, steps=10)
    for i in range(4):
        alone = play(client, "t-junction-left", 1, (top + i) & U64, env_offset=i, steps=10)
        assert_same([[r[i]] for r in batched], alone, f"env {i} of a batch seeded {top}")


def test_autoreset_modes_agree_until_each_episode_ends(client: Client) -> None:
    n = 12
    runs = {
        m: play(client, "t-junction-left", n, SEED, autoreset=m)
        for m in ("next-step", "same-step", "disabled")
    }
    nxt, same, dis = runs["next-step"], runs["same-step"], runs["disabled"]
    compared = 0
    for e in range(n):
        # The step on which env e's first episode ends (next-step: all agents terminated).
        end = next(
            (
                k
                for k in range(1, len(nxt))
                if nxt[k][e][1] and any(a.get("episode") for a in nxt[k][e][1]["agents"])
            ),
            None,
        )
        last = end if end is not None else len(nxt)
        for k in range(last):
            assert nxt[k][e] == same[k][e] == dis[k][e], (
                f"env {e} step {k}: modes differ before the end"
            )
        if end is None:
            continue
        compared += 1
        # The finishing step: same reward and flags everywhere, and same-step's final_obs is the
        # observation the other modes end with.
        assert nxt[end][e] == dis[end][e], f"env {e}: next-step and disabled differ at the end"
        info = same[end][e][1]
        assert info is not None and info["reset"] and info["final_obs"] is not None
        obs_len = len(info["final_obs"])
        assert info["final_obs"] == nxt[end][e][0][:obs_len], f"env {e}: final_obs differs"
        assert info["agents"] == nxt[end][e][1]["agents"], f"env {e}: episode metrics differ"
        # The new episode: same-step shows it at once, next-step one step later.
        if end + 1 < len(nxt):
            assert same[end][e][0][:obs_len] == nxt[end + 1][e][0][:obs_len], (
                f"env {e}: next episode differs"
            )
            assert info["seed"] == nxt[end + 1][e][1]["seed"]
    assert compared >= n // 2, f"only {compared} of {n} envs finished an episode in {STEPS} steps"


def rust_example(repo_root: Path) -> Path:
    """The Rust client's trajectory example (built by `cargo test --workspace`, else here)."""
    exe = repo_root / "target" / "release" / "examples" / "trajectory"
    if not exe.exists():
        subprocess.run(
            ["cargo", "build", "--release", "-p", "junction-client", "--example", "trajectory"],
            cwd=repo_root,
            check=True,
            timeout=1200,
        )
    return exe


@pytest.mark.parametrize(
    ("scenario", "num_envs", "autoreset"),
    [("t-junction-left", 4, "next-step"), ("t-junction-two-egos", 3, "same-step")],
)
def test_rust_and_python_clients_see_the_same_trajectories(
    servers: dict[int, Server],
    client: Client,
    repo_root: Path,
    scenario: str,
    num_envs: int,
    autoreset: str,
) -> None:
    exe = rust_example(repo_root)
    server = servers[2]
    result = subprocess.run(
        [
            str(exe),
            "--endpoint",
            server.endpoint,
            "--scenario",
            scenario,
            "--envs",
            str(num_envs),
            "--seed",
            str(SEED),
            "--steps",
            str(STEPS),
            "--density",
            str(DENSITY),
            "--autoreset",
            autoreset,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    rust = [line.split() for line in result.stdout.splitlines()]
    run = play(client, scenario, num_envs, SEED, autoreset=autoreset)
    python = [
        [str(k), str(e), f"{fnv1a(r[e][0]):016x}"]
        for k, r in enumerate(run)
        for e in range(num_envs)
    ]
    assert len(rust) == len(python) == (STEPS + 1) * num_envs
    for r, p in zip(rust, python, strict=True):
        assert r == p, f"step {p[0]} env {p[1]}: Rust client hash {r[2]}, Python client hash {p[2]}"
    assert ended(run) >= 1
