"""End-to-end tests of the `junction` command line, run as a subprocess (DESIGN.md section 6)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

SUBCOMMANDS = ["scenarios", "simulate", "validate-car-following", "bench"]


def run_junction(
    binary: Path, *args: str, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(binary), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
        check=False,
    )


def describe(result: subprocess.CompletedProcess[str]) -> str:
    return (
        f"exit {result.returncode}\n--- stdout ---\n{result.stdout}\n--- stderr ---\n"
        f"{result.stderr}"
    )


def assert_clean_failure(result: subprocess.CompletedProcess[str]) -> None:
    """Non-zero exit, and an error message rather than a Rust panic (exit 101)."""
    assert result.returncode != 0, describe(result)
    assert result.returncode != 101 and "panicked at" not in result.stderr, describe(result)


def test_help_lists_subcommands(junction_bin: Path) -> None:
    result = run_junction(junction_bin, "--help")
    assert result.returncode == 0, describe(result)
    for name in SUBCOMMANDS:
        assert re.search(rf"^\s+{re.escape(name)}\b", result.stdout, re.MULTILINE), (
            f"`junction --help` does not list the subcommand {name!r}\n{describe(result)}"
        )


def test_scenarios_lists_t_junction_left(junction_bin: Path) -> None:
    result = run_junction(junction_bin, "scenarios")
    assert result.returncode == 0, describe(result)
    lines = result.stdout.splitlines()
    assert any(line.startswith("t-junction-left") for line in lines), describe(result)


def test_validate_car_following_against_sumo_reference(junction_bin: Path, repo_root: Path) -> None:
    trajectory = repo_root.parent / "shared" / "reference" / "sumo" / "idm_follow_brake8.csv"
    if not trajectory.is_file():
        pytest.fail(
            f"reference trajectory {trajectory} is missing: this test needs the project's "
            "shared/ folder beside the repository (shared/reference/sumo/idm_follow_brake8.csv)",
            pytrace=False,
        )
    result = run_junction(junction_bin, "validate-car-following", "--trajectory", str(trajectory))
    assert result.returncode == 0, describe(result)


def test_unknown_flag_is_rejected(junction_bin: Path) -> None:
    result = run_junction(junction_bin, "simulate", "--bogus")
    assert_clean_failure(result)
    assert "--bogus" in result.stderr, describe(result)


def test_unknown_scenario_is_rejected(junction_bin: Path) -> None:
    # --policy is passed so that the only thing wrong with the command is the scenario name.
    result = run_junction(
        junction_bin,
        "simulate",
        "--scenario",
        "no-such-scenario",
        "--episodes",
        "1",
        "--policy",
        "random",
    )
    assert_clean_failure(result)
    assert "no-such-scenario" in result.stderr, describe(result)
