"""The packaging: the wheel with the server inside installs into a fresh venv outside the
repository and works there with no environment variable and no Rust toolchain; the sdist holds
what a build from source needs; the pure package builds without writing into the tree; the two
pyproject files declare the same package."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tarfile
import venv
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[1]
MATURIN = Path(sys.executable).with_name("maturin")


def _run(cmd: list[str | Path], **kwargs: object) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        [str(c) for c in cmd], capture_output=True, text=True, check=False, **kwargs
    )  # type: ignore[call-overload]
    assert result.returncode == 0, f"{cmd}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def readme_quick_start() -> str:
    """The README's Python block (the quick start)."""
    blocks = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S)
    assert blocks, "README.md has a Python block"
    return blocks[0]


def test_both_pyprojects_declare_the_same_package() -> None:
    wheel = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    pure = tomllib.loads((REPO / "clients/python/pyproject.toml").read_text())["project"]
    for key in ("name", "version", "requires-python", "dependencies", "optional-dependencies"):
        assert wheel[key] == pure[key], key
    assert wheel["entry-points"] == pure["entry-points"]
    init = (REPO / "clients/python/src/junction_gym/__init__.py").read_text()
    assert f'__version__ = "{pure["version"]}"' in init


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``maturin build --release`` as ``make wheel`` runs it (reusing target/release), while a
    ``junction serve`` runs from target/release/junction (as a test or a notebook may): the
    build must neither fail on the busy file nor disturb the server, and leaves the
    workspace's binary as it was."""
    from junction_gym import Server

    out = tmp_path_factory.mktemp("dist")
    assert MATURIN.is_file(), f"{MATURIN} is missing: run `make setup` (maturin is a dev tool)"
    binary = REPO / "target" / "release" / "junction"
    # The build wheel.sh starts with, first, so that the server below runs the very file
    # (cargo's hard link of deps/junction-<hash>) that the script then finds up to date.
    _run(
        ["cargo", "build", "--release", "-p", "junction", "--bin", "junction"],
        cwd=REPO,
        timeout=900,
    )
    # scripts/wheel.sh, as `make wheel` runs it: maturin with the patchelf beside it.
    env = {**os.environ, "VENV": str(MATURIN.parent.parent)}
    with Server(binary=binary, threads=1) as running:
        _run([REPO / "scripts" / "wheel.sh", out], cwd=REPO, timeout=900, env=env)
        with running.client() as client:
            assert client.request("hello", {})["protocol"] >= 1, "the running server still answers"
    # target/release/junction is left unpatched: it still finds the system's libraries.
    _run([binary, "--version"])
    (found,) = out.glob("junction_gym-*.whl")
    return found


def test_the_wheel_is_tagged_manylinux_and_holds_the_server(wheel: Path) -> None:
    import zipfile

    if sys.platform == "linux":
        assert re.search(r"-py3-none-manylinux_2_\d+_x86_64\.whl$", wheel.name), wheel.name
    names = zipfile.ZipFile(wheel).namelist()
    # The server itself: in the scripts, or (when it links shared libraries the wheel carries)
    # beside them, with a launcher in the scripts.
    assert "junction_gym-0.1.0.data/scripts/junction" in names
    if any(n.startswith("junction_gym.libs/") for n in names):
        assert "junction_gym.scripts/junction" in names
        assert any(n.startswith("junction_gym.libs/libzmq") for n in names), names
    assert "junction_gym/__init__.py" in names and "junction_gym/py.typed" in names


def test_the_wheel_works_in_a_fresh_venv_outside_the_repository(
    wheel: Path, tmp_path: Path
) -> None:
    assert REPO not in tmp_path.parents
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    # No JUNCTION_BIN, no cargo on PATH; the dependencies come from the package index (or
    # pip's cache).
    env = {k: v for k, v in os.environ.items() if k not in ("JUNCTION_BIN", "CARGO_TARGET_DIR")}
    env["PATH"] = f"{env_dir / 'bin'}:/usr/bin:/bin"
    env.pop("VIRTUAL_ENV", None)
    _run([py, "-m", "pip", "install", "--quiet", wheel], env=env, cwd=tmp_path, timeout=600)
    assert (env_dir / "bin" / "junction").is_file()
    script = tmp_path / "quick_start.py"
    script.write_text(
        readme_quick_start()
        + """
from pathlib import Path
import sys
from gymnasium.utils.env_checker import check_env
from junction_gym import JunctionEnv, find_binary

# The bundled server: in the venv's bin/, or beside the libraries the wheel carries.
bundled = {
    (Path(sys.prefix) / "bin" / "junction").resolve(),
    *(p.resolve() for p in Path(sys.prefix).glob("lib/*/site-packages/junction_gym.scripts/*")),
}
assert find_binary() in bundled, find_binary()
checked = JunctionEnv()
check_env(checked, skip_render_check=True)
checked.close()
print("quick start and check_env passed")
"""
    )
    result = _run([py, "-W", "error::UserWarning", script], env=env, cwd=tmp_path, timeout=300)
    assert "quick start and check_env passed" in result.stdout


def test_the_sdist_holds_the_workspace_the_server_needs(tmp_path: Path) -> None:
    _run([MATURIN, "sdist", "--out", tmp_path], cwd=REPO, timeout=300)
    (sdist,) = tmp_path.glob("junction_gym-*.tar.gz")
    with tarfile.open(sdist) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
        manifest = tar.extractfile(f"{sdist.name.removesuffix('.tar.gz')}/Cargo.toml")
        assert manifest is not None
        members = tomllib.loads(manifest.read().decode())["workspace"]["members"]
    for needed in (
        "pyproject.toml",
        "Cargo.lock",
        "server/Cargo.toml",
        "server/src/main.rs",
        "protocol/src/lib.rs",
        "scenarios/t-junction-left.toml",
        "clients/python/src/junction_gym/__init__.py",
    ):
        assert needed in names, needed
    assert "baselines" not in members, "the sdist's workspace is the server's crates only"


def test_the_pure_package_builds_without_writing_into_the_tree(tmp_path: Path) -> None:
    def untracked() -> set[str]:
        out = _run(
            [
                "git",
                "status",
                "--porcelain",
                "--ignored",
                "--untracked-files=all",
                "clients/python",
            ],
            cwd=REPO,
        ).stdout
        return {
            line for line in out.splitlines() if "__pycache__" not in line and "_cache/" not in line
        }

    before = untracked()
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "-w",
            tmp_path,
            "clients/python",
        ],
        cwd=REPO,
        timeout=300,
    )
    assert list(tmp_path.glob("junction_gym-0.1.0-py3-none-any.whl"))
    assert untracked() == before


def _cargo() -> str:
    cargo = shutil.which("cargo")
    assert cargo is not None, "cargo is not on PATH (the Rust side of make setup needs it)"
    return cargo


def test_cargo_install_gives_a_working_junction(tmp_path: Path) -> None:
    # The workspace's target dir: after `make build` this links nothing new.
    env = {**os.environ, "CARGO_TARGET_DIR": str(REPO / "target")}
    _run(
        [_cargo(), "install", "--locked", "--path", "server", "--root", tmp_path],
        cwd=REPO,
        env=env,
        timeout=900,
    )
    junction = tmp_path / "bin" / "junction"
    listed = _run([junction, "scenarios"], timeout=60).stdout
    assert "t-junction-left" in listed
    from junction_gym import JunctionEnv, Server

    with Server(binary=junction, threads=1) as server:
        env_ = JunctionEnv(server=server)
        obs, _ = env_.reset(seed=0)
        assert obs.shape == env_.observation_space.shape
        env_.close()


def test_the_client_crates_package(tmp_path: Path) -> None:
    # Packing only (path dependencies carry versions, the files are there); the verifying
    # build of both is `cargo package -p junction-protocol -p junction-client` (minutes).
    env = {**os.environ, "CARGO_TARGET_DIR": str(tmp_path)}
    result = _run(
        [_cargo(), "package", "-p", "junction-protocol", "-p", "junction-client"]
        + ["--no-verify", "--allow-dirty"],
        cwd=REPO,
        env=env,
        timeout=300,
    )
    crates = sorted(p.name for p in (tmp_path / "package").glob("*.crate"))
    assert crates == ["junction-client-0.1.0.crate", "junction-protocol-0.1.0.crate"], result.stderr
