"""Shared fixtures for the repository-level end-to-end tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from junction_gym import BinaryNotFoundError, find_binary

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the folder holding the workspace Cargo.toml)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def junction_bin() -> Path:
    """The `junction` executable under test (JUNCTION_BIN, else this repo's cargo build)."""
    try:
        return find_binary(search_from=REPO_ROOT)
    except BinaryNotFoundError as err:
        pytest.fail(str(err), pytrace=False)


@pytest.fixture(scope="session")
def baselines_bin() -> Path:
    """This repo's `junction-baselines` release build (the sweeps', eval's and report's tests)."""
    b = REPO_ROOT / "target" / "release" / "junction-baselines"
    if not b.is_file():
        pytest.fail(f"{b} not built: cargo build --release -p junction-baselines", pytrace=False)
    return b
