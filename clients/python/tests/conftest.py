"""Fixtures for the client tests: a real `junction serve`, started with junction_gym.Server."""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from junction_gym import BinaryNotFoundError, Server, find_binary

REPO_ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="session")
def junction_bin() -> Path:
    """The `junction` executable under test (JUNCTION_BIN, else this repo's cargo build)."""
    try:
        return find_binary(search_from=REPO_ROOT)
    except BinaryNotFoundError as err:
        pytest.fail(str(err), pytrace=False)


@pytest.fixture(scope="session")
def server(junction_bin: Path) -> Iterator[Server]:
    """One server for the whole session (tests that break a server start their own)."""
    with Server(binary=junction_bin, threads=2) as srv:
        yield srv


@pytest.fixture
def own_server(junction_bin: Path) -> Iterator[Server]:
    """A server for one test, which it may stop, pause or kill."""
    srv = Server(binary=junction_bin, threads=1)
    try:
        yield srv
    finally:
        if srv.pid is not None and srv.running:
            # A test may have left it stopped (SIGSTOP): let it run so that it can terminate.
            with contextlib.suppress(ProcessLookupError):
                os.kill(srv.pid, signal.SIGCONT)
        srv.close()
