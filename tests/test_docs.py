"""Every Python block of README.md, clients/python/README.md and docs/python.md runs, as
written except for a few sizes made small here (each substitution must still match, so a
changed snippet cannot silently escape); and every documented keyword works on every id."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import re
import shlex
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import pytest

import junction_gym
from junction_gym import GENERIC_ID, GYMNASIUM_IDS, Client, Server
from junction_gym.server import free_tcp_port as free_port

REPO = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "clients/python/README.md", "docs/python.md"]

SMALL: dict[str, list[tuple[str, str]]] = {
    "docs/python.md": [
        ("JunctionVectorEnv(256", "JunctionVectorEnv(8"),
        ("range(1000)", "range(20)"),
        ("total_timesteps=100_000", "total_timesteps=64"),
        ("n_steps=256, batch_size=256", "n_steps=8, batch_size=32"),
        # The PPO-Lagrangian sketch: two epochs of one small rollout.
        ("range(20)", "range(2)"),
        ("total_timesteps=8192", "total_timesteps=64"),
        ("n_steps=128, batch_size=512", "n_steps=4, batch_size=32"),
    ],
}
"""Per file: (as documented, as run). Each must occur in some block of its file."""

NEEDS_TORCH = ("stable_baselines3", "sb3_contrib")

REMOTE_ENDPOINTS = '["tcp://10.0.0.2:5555", "tcp://10.0.0.3:5555"]'
"""The multi-server snippet's hosts. The test never contacts them: it runs the snippet against
two local servers on loopback instead (and at a small size), started by docs/python.md's own
bash block (keygen, then `junction serve` with CURVE) with the endpoint made a loopback one."""

REMOTE_SERVE = "junction serve --endpoint tcp://0.0.0.0:5555"
"""How that bash block starts each server host's server (it must still say so)."""


def _bash_blocks(doc: str) -> list[str]:
    text = (REPO / doc).read_text(encoding="utf-8")
    return re.findall(r"^```bash\n(.*?)^```", text, re.S | re.M)


@contextlib.contextmanager
def documented_remote_servers(junction_bin: Path, cwd: Path) -> Iterator[list[str]]:
    """Runs docs/python.md's bash block for the server hosts in ``cwd`` as written: its setup
    lines (keygen, ...) once, then its `junction serve` command twice, each on a loopback port
    instead of 0.0.0.0:5555 (every flag kept, --allow-remote and CURVE included, --threads 1).
    Yields the two endpoints once both answer a CURVE client with the documented keys."""
    (block,) = [b for b in _bash_blocks("docs/python.md") if REMOTE_SERVE in b]
    joined = block.replace("\\\n", " ")
    setup = [ln for ln in joined.splitlines() if not ln.lstrip().startswith("junction serve")]
    (serve,) = [ln.split("#")[0] for ln in joined.splitlines() if REMOTE_SERVE in ln]
    env = {**os.environ, "PATH": f"{junction_bin.parent}:{os.environ['PATH']}"}
    subprocess.run(["bash", "-euc", "\n".join(setup)], cwd=cwd, env=env, check=True, timeout=60)
    endpoints = [f"tcp://127.0.0.1:{free_port()}" for _ in range(2)]
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for endpoint in endpoints:
            args = shlex.split(serve.replace("tcp://0.0.0.0:5555", endpoint))
            assert args[0] == "junction" and "--curve-secret" in args and "--allow-remote" in args
            args[args.index("--threads") + 1] = "1"
            procs.append(subprocess.Popen([str(junction_bin), *args[1:]], cwd=cwd, env=env))
        keys = (cwd / "server.key", cwd / "trainer.key_secret")
        for endpoint in endpoints:
            with Client(endpoint, timeout=30, curve=keys) as client:
                assert client.request("hello", {})["auth"] == "curve"
        yield endpoints
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(timeout=30)


def _blocks(doc: str) -> list[tuple[int, str]]:
    text = (REPO / doc).read_text(encoding="utf-8")
    return [
        (text.count("\n", 0, m.start()) + 1, m.group(1))
        for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M)
    ]


CASES = [(doc, line, code) for doc in DOCS for line, code in _blocks(doc)]


def test_the_docs_have_python_blocks_and_every_substitution_applies() -> None:
    assert len(CASES) >= 10
    for doc, pairs in SMALL.items():
        text = "".join(code for d, _, code in CASES if d == doc)
        for documented, _ in pairs:
            assert documented in text, f"{doc}: {documented!r} is no longer in a block"


@pytest.mark.parametrize(("doc", "line", "code"), CASES, ids=[f"{d}:{n}" for d, n, _ in CASES])
def test_python_block_runs(
    doc: str, line: int, code: str, tmp_path: Path, junction_bin: Path
) -> None:
    if any(name in code for name in NEEDS_TORCH) and importlib.util.find_spec("torch") is None:
        pytest.skip("PyTorch is not set up (make setup: scripts/torch-py.sh)")
    for documented, small in SMALL.get(doc, []):
        code = code.replace(documented, small)
    env = {**os.environ, "JUNCTION_BIN": str(junction_bin)}
    with contextlib.ExitStack() as stack:
        if REMOTE_ENDPOINTS in code:
            local = stack.enter_context(documented_remote_servers(junction_bin, tmp_path))
            code = code.replace(REMOTE_ENDPOINTS, repr(local))
            code = code.replace("JunctionVectorEnv(\n    1024,", "JunctionVectorEnv(\n    16,")
        assert "10.0.0." not in code, "a snippet would reach beyond loopback"
        result = _run(code, tmp_path, env)
    assert result.returncode == 0, (
        f"{doc}:{line}\n{code}\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}"
    )


def _run(code: str, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code],
        cwd=cwd,  # what the snippets write (videos, episodes, models) stays there
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


KEYWORDS = {
    "density": 0.2,
    "reward": "margin",
    "z": -5.0,
    "margin": 0.5,
    "overrides": {"traffic.idm.tau": 1.2},
    "timeout": 30.0,
    "render_mode": "rgb_array",
    "render_size": (120, 80),
}
TOML = 'extends = "t-junction-left"\n[traffic]\ndensity = 0.3\n'


@pytest.mark.parametrize("env_id", [*GYMNASIUM_IDS, GENERIC_ID])
def test_every_documented_keyword_works_on_every_id(env_id: str, junction_bin: Path) -> None:
    gym.register_envs(junction_gym)
    with Server(binary=junction_bin, threads=1) as server:
        env = gym.make(env_id, server=server, **KEYWORDS)
        env.reset(seed=1)
        assert env.render().shape == (80, 120, 3)
        env.close()
        venv = gym.make_vec(
            env_id, num_envs=2, server=server, autoreset_mode="same-step", **KEYWORDS
        )
        venv.reset(seed=1)
        venv.close()
        if env_id == GENERIC_ID:
            for source in ({"toml": TOML}, {"scenario": "t-junction-right"}):
                made = gym.make(env_id, server=server, **source)
                made.reset(seed=1)
                made.close()
        else:
            with pytest.raises(ValueError, match="junction/Junction-v0"):
                gym.make(env_id, server=server, toml=TOML)
