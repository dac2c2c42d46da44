"""scripts/stress_nets.py: its pooled table and exact intervals from records, and one real run of
its eval command (the evaluations themselves are junction-baselines eval's, tested in
baselines/tests/cli.rs)."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import stress_nets  # noqa: E402


def record(policy: str, seed: int | None, knob: str, mode: str, k: int, t: int) -> dict[str, Any]:
    value = next(v for (kn, v, _) in stress_nets.POINTS if kn == knob)
    return {
        "policy": policy,
        "seed": seed,
        "density": 0.1,
        "knob": knob,
        "value": value,
        "mode": mode,
        "episodes": 100,
        "command": "eval",
        "wall_s": 0.0,
        "summary": {"episodes": 100, "successes": 100 - k - t, "collisions": k, "timeouts": t},
    }


def test_clopper_pearson_at_its_closed_forms() -> None:
    n = 1000
    lo, hi = stress_nets.clopper_pearson(0, n)
    assert lo == 0.0 and math.isclose(hi, 1 - 0.025 ** (1 / n), rel_tol=1e-9)
    lo, hi = stress_nets.clopper_pearson(n, n)
    assert hi == 1.0 and math.isclose(lo, 0.025 ** (1 / n), rel_tol=1e-9)
    lo, hi = stress_nets.clopper_pearson(30, n)
    assert lo < 0.03 < hi and hi - lo < 0.03


def test_nets_are_pooled_over_seeds_and_values_and_modes_kept_apart() -> None:
    records = [
        # Another value of a knob is another row, never pooled with the first.
        {**record("random", None, "sensing.p_detect", "mask", 9, 0), "value": "0.8"},
        record("random", None, "none", "mask", 0, 1),
        record("random", None, "none", "off", 20, 0),
        record("net-m-5", 1, "none", "mask", 0, 3),
        record("net-m-5", 2, "none", "mask", 0, 5),
        record("net-m-5", 1, "none", "off", 6, 0),
        record("net-m-5", 2, "none", "off", 10, 0),
    ]
    g = stress_nets.pooled(records, "net-m-5", "none", "", "off")
    assert (g["n"], g["k"], g["seeds"]) == (200, 16, 2)
    text = stress_nets.table(records)
    rows = [line for line in text.splitlines() if line.startswith("| none |")]
    collisions, timeouts = rows
    # random shield / none, then net-m-5 shield / none: collisions per 1,000 trials.
    cells = [c.strip() for c in collisions.split("|")[2:-1]]
    assert cells[0].startswith("0.0 [0.0, ") and cells[1].startswith("200.0 [")
    assert cells[3].startswith("80.0 [")
    assert [c.strip() for c in timeouts.split("|")[2:-1]] == ["10.0", "0.0", "40.0", "0.0"]
    assert "pooled over training seeds 1, 2" in text
    p99 = next(line for line in text.splitlines() if line.startswith("| p_detect 0.99 |"))
    assert p99.split("|")[2].strip() == "—"  # only 0.8 was run
    p80 = next(line for line in text.splitlines() if line.startswith("| p_detect 0.8 |"))
    assert p80.split("|")[2].strip().startswith("**90.0**")


def test_one_eval_under_a_knob_without_the_shield(repo_root: Path, tmp_path: Path) -> None:
    b = repo_root / "target" / "release" / "junction-baselines"
    if not b.is_file():
        pytest.fail(f"{b} not built: cargo build --release -p junction-baselines", pytrace=False)
    job = ("random", None, 0.1, "sensing.p_detect", "0.9", "off")
    r = stress_nets.run(b, tmp_path, job, 30)
    assert r["summary"]["episodes"] == 30 and r["summary"]["collisions"] > 0
    assert "--set shield.mode=off" in r["command"]
    assert "--set sensing.p_detect=0.9" in r["command"]
