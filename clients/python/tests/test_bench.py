"""clients/python/bench.py runs and ends with its JSON summary."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench.py"


def test_bench_prints_a_table_and_json(junction_bin: Path) -> None:
    done = subprocess.run(
        [sys.executable, str(BENCH), "--seconds", "0.3", "--envs", "2,4"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env={"JUNCTION_BIN": str(junction_bin), "PATH": "/usr/bin:/bin"},
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert "env-steps/s" in lines[1]
    summary = json.loads(lines[-1])
    rows = summary["results"]
    assert [(r["env"], r["num_envs"]) for r in rows] == [
        ("single", 1),
        ("vector", 2),
        ("vector", 4),
    ]
    assert all(r["env_steps_per_second"] > 0 for r in rows)
