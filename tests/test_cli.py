"""End-to-end tests of the `junction` command line, run as a subprocess."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

SUBCOMMANDS = ["scenarios", "simulate", "validate-car-following", "bench", "render", "replay"]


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
    trajectory = repo_root / "tests" / "data" / "sumo" / "idm_follow_brake8.csv"
    assert trajectory.is_file(), (
        f"the SUMO fixture {trajectory} is missing (tests/data/sumo/README.md)"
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


def test_render_writes_a_png_and_a_gif(junction_bin: Path, tmp_path: Path) -> None:
    png, gif = tmp_path / "frame.png", tmp_path / "episode.gif"
    args = ("--scenario", "t-junction-left", "--seed", "3", "--policy", "go-when-safe")
    result = run_junction(junction_bin, "render", *args, "--out", str(png))
    assert result.returncode == 0, describe(result)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(png.read_bytes()[16:20]), int.from_bytes(png.read_bytes()[20:24])
    assert (width, height) == (600, 400)
    result = run_junction(
        junction_bin,
        "render",
        *args,
        "--out",
        str(gif),
        "--every-step",
        "--width",
        "200",
        "--height",
        "120",
    )
    assert result.returncode == 0, describe(result)
    data = gif.read_bytes()
    assert data[:6] == b"GIF89a" and int.from_bytes(data[6:8], "little") == 200
    frames = int(re.search(r"(\d+) frame", result.stdout).group(1))  # type: ignore[union-attr]
    assert frames > 10, "every simulation step of the fast-forwarded go"


def test_render_refuses_what_it_cannot_write(junction_bin: Path, tmp_path: Path) -> None:
    for extra in (
        ["--out", str(tmp_path / "x.jpg")],
        ["--out", str(tmp_path / "x.png"), "--episodes", "2"],
        ["--out", str(tmp_path / "x.gif"), "--width", "0"],
    ):
        assert_clean_failure(run_junction(junction_bin, "render", *extra))


def test_recorded_episodes_replay_and_tampering_fails(junction_bin: Path, tmp_path: Path) -> None:
    folder = tmp_path / "episodes"
    result = run_junction(
        junction_bin,
        "simulate",
        "--episodes",
        "3",
        "--seed",
        "5",
        "--policy",
        "random",
        "--record",
        str(folder),
        "--json",
    )
    assert result.returncode == 0, describe(result)
    files = sorted(folder.glob("episode-*.json"))
    assert [f.name for f in files] == ["episode-5.json", "episode-6.json", "episode-7.json"]
    for f in files:
        replayed = run_junction(junction_bin, "replay", str(f))
        assert replayed.returncode == 0, describe(replayed)
        assert "every hash equal" in replayed.stdout
    text = files[0].read_text()
    assert '"seed": 5' in text
    bad = tmp_path / "bad.json"
    bad.write_text(text.replace('"seed": 5', '"seed": 6', 1))
    replayed = run_junction(junction_bin, "replay", str(bad))
    assert replayed.returncode == 1, describe(replayed)
    assert "the reset differs" in replayed.stderr
    (tmp_path / "junk.json").write_text("{}")
    assert_clean_failure(run_junction(junction_bin, "replay", str(tmp_path / "junk.json")))


def test_a_closed_pipe_ends_the_output_quietly(junction_bin: Path, tmp_path: Path) -> None:
    """`junction scenarios | head -1`: once the reader has gone, the command stops writing and
    exits 0 without a panic or a message, whichever command was printing."""
    commands = [
        ["scenarios"],
        ["scenarios", "--show", "t-junction-left"],
        ["keygen", str(tmp_path / "k")],
    ]
    for args in commands:
        read, write = os.pipe()
        os.close(read)  # a reader that is gone before the first line
        try:
            result = subprocess.run(
                [str(junction_bin), *args],
                stdout=write,
                stderr=subprocess.PIPE,
                stdin=subprocess.DEVNULL,
                text=True,
                timeout=60,
                check=False,
            )
        finally:
            os.close(write)
        assert result.returncode == 0 and result.stderr == "", (args, result)
