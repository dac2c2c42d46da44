"""Tests for junction_gym.find_binary: where the `junction` executable is looked for."""

from __future__ import annotations

import os
import stat
import subprocess
from pathlib import Path

import pytest

import junction_gym
from junction_gym import BinaryNotFoundError, find_binary

REPO_ROOT = Path(__file__).resolve().parents[3]


def _make_executable(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#!/bin/sh\nexit 0\n")
    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return path


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """No JUNCTION_BIN, no CARGO_TARGET_DIR, and a PATH holding only an empty folder."""
    monkeypatch.delenv("JUNCTION_BIN", raising=False)
    monkeypatch.delenv("CARGO_TARGET_DIR", raising=False)
    empty = tmp_path / "empty-path"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    return empty


def test_package_exports() -> None:
    assert junction_gym.find_binary is find_binary
    assert issubclass(BinaryNotFoundError, RuntimeError)


def test_env_var_pointing_at_executable_is_returned(
    clean_env: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    exe = _make_executable(tmp_path / "bin" / "my-junction")
    monkeypatch.setenv("JUNCTION_BIN", str(exe))
    assert find_binary() == exe.resolve()
    # JUNCTION_BIN wins over a workspace build too.
    assert find_binary(search_from=REPO_ROOT) == exe.resolve()


def test_env_var_pointing_at_missing_path_raises(
    clean_env: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = tmp_path / "nope" / "junction"
    monkeypatch.setenv("JUNCTION_BIN", str(missing))
    with pytest.raises(BinaryNotFoundError) as info:
        find_binary()
    message = str(info.value)
    assert "JUNCTION_BIN" in message
    assert str(missing) in message
    assert "does not exist" in message


def test_env_var_pointing_at_non_executable_file_raises(
    clean_env: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plain = tmp_path / "junction"
    plain.write_text("not a program\n")
    plain.chmod(0o644)
    monkeypatch.setenv("JUNCTION_BIN", str(plain))
    if os.access(plain, os.X_OK):  # pragma: no cover - e.g. odd filesystems
        pytest.fail("test set-up: a 0o644 file reports executable on this filesystem")
    with pytest.raises(BinaryNotFoundError, match="JUNCTION_BIN"):
        find_binary()


def test_nothing_found_says_how_to_build(clean_env: Path, tmp_path: Path) -> None:
    outside = tmp_path / "not-a-workspace"
    outside.mkdir()
    with pytest.raises(BinaryNotFoundError) as info:
        find_binary(search_from=outside)
    message = str(info.value)
    assert "cargo build --release -p junction" in message
    # All four places, in the order they are searched.
    places = [
        "1. $JUNCTION_BIN",
        "2. the binary bundled",
        "3. a cargo workspace",
        "4. `junction` on PATH",
    ]
    at = [message.find(p) for p in places]
    assert -1 not in at and at == sorted(at), message
    assert str(outside) in message


def test_workspace_search_prefers_release_then_debug(clean_env: Path, tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    (ws / "crate" / "src").mkdir(parents=True)
    (ws / "Cargo.toml").write_text('[workspace]\nmembers = ["crate"]\n')
    (ws / "crate" / "Cargo.toml").write_text('[package]\nname = "crate"\n')
    start = ws / "crate" / "src"

    debug = _make_executable(ws / "target" / "debug" / "junction")
    assert find_binary(search_from=start) == debug.resolve()

    release = _make_executable(ws / "target" / "release" / "junction")
    assert find_binary(search_from=start) == release.resolve()


def test_member_manifest_without_workspace_table_is_skipped(
    clean_env: Path, tmp_path: Path
) -> None:
    # A crate's own Cargo.toml (no [workspace]) must not stop the walk up.
    ws = tmp_path / "ws"
    member = ws / "member"
    member.mkdir(parents=True)
    (ws / "Cargo.toml").write_text("[workspace]\nmembers = ['member']\n")
    (member / "Cargo.toml").write_text("[package]\nname = 'member'\n")
    _make_executable(member / "target" / "release" / "junction")  # wrong place: ignored
    release = _make_executable(ws / "target" / "release" / "junction")
    assert find_binary(search_from=member) == release.resolve()


def test_path_is_used_last(
    clean_env: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bindir = tmp_path / "pathbin"
    exe = _make_executable(bindir / "junction")
    monkeypatch.setenv("PATH", str(bindir))
    outside = tmp_path / "not-a-workspace"
    outside.mkdir()
    assert find_binary(search_from=outside) == exe.resolve()


def test_real_repo_binary_is_found_and_runs(clean_env: Path) -> None:
    expected = REPO_ROOT / "target" / "release" / "junction"
    if not expected.is_file():
        pytest.fail(f"{expected} does not exist: run `make setup` (it builds the workspace) first")
    found = find_binary()
    assert found == expected.resolve()
    result = subprocess.run(
        [str(found), "--help"], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stderr
    assert "junction" in result.stdout.lower()
