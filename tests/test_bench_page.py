"""docs/benchmarks.md's renderer (bench/page.py) on the repository's own raw results
(bench/results/latest.json): MetaDrive's row in the peers table, and a section measured alone
(`bench/suite.py --only peers`) shown in place of the full run's, with what it was measured
beside."""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
sys.path.insert(0, str(BENCH))

from figures import fmt_sig, row_values  # noqa: E402
from page import render  # noqa: E402

Json = dict[str, Any]


@pytest.fixture
def full_run() -> Json:
    """The stored results as a full run left them (without any section rerun alone)."""
    res: Json = json.loads((BENCH / "results" / "latest.json").read_text())
    res.pop("reruns", None)
    return res


def page(res: Json) -> str:
    return render(res, argparse.Namespace(**res["args"]))


def metadrive_runs(rates: list[float]) -> list[Json]:
    """Records in bench/peers/metadrive_safe.py's format, one per repeat."""
    return [
        {
            "impl": "metadrive",
            "version": "0.4.3",
            "env": "SafeMetaDriveEnv",
            "steps": int(3 * r),
            "episodes": 1,
            "seconds": 3.0,
            "steps_per_second": r,
            "steps_per_second_excluding_resets": 1.5 * r,
            "reset_seconds": 1.0,
            "first_reset_seconds": 2.0,
            "simulated_seconds_per_step": 0.1,
            "decision_repeat": 5,
            "physics_world_step_size": 0.02,
            "observation_shape": [259],
            "lidar": {"num_lasers": 240, "distance": 50},
            "action_shape": [2],
            "cost_per_step": 0.25,
            "steps_with_cost": int(0.75 * r),
            "cost_weights": {
                "crash_vehicle_cost": 1.0,
                "crash_object_cost": 1.0,
                "out_of_road_cost": 1.0,
            },
            "config": {
                "use_render": False,
                "num_scenarios": 100,
                "traffic_density": 0.05,
                "accident_prob": 0.8,
                "horizon": None,
                "crash_vehicle_done": False,
                "crash_object_done": False,
                "out_of_road_done": True,
            },
            "assets": "installed",
        }
        for r in rates
    ]


def table_row(text: str, start: str) -> list[str]:
    rows = [line for line in text.splitlines() if line.startswith(f"| {start}")]
    assert len(rows) == 1, f"one row starting {start!r} expected, found {rows}"
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


def junction_env_rate(peers: Json, inprocess: Json) -> float:
    ref = peers.get("junction")
    runs = ref if isinstance(ref, dict) and "error" not in ref else inprocess
    return statistics.median(row_values(runs["env-t1"], 0.1, "steps_per_second"))


def test_metadrive_row_says_what_a_step_is_and_its_lead(full_run: Json) -> None:
    full_run["peers"]["metadrive"] = metadrive_runs([80.0, 100.0, 90.0])
    text = page(full_run)
    row = table_row(text, "MetaDrive")
    assert row[1] == "90.0 (80.0–100)"
    assert "0.1 s simulated, 5 physics sub-steps of 0.02 s" in row[2]
    env1 = junction_env_rate(full_run["peers"], full_run["inprocess"])
    assert row[3].startswith(fmt_sig(env1))
    # per step, and per simulated second (junction's step is 0.2 s, MetaDrive's 0.1 s)
    assert f"**{env1 / 90:,.0f}×** per step, {env1 * 0.2 / (90 * 0.1):,.0f}×" in row[4]
    assert 'every step\'s `info["cost"]`' in text
    assert (
        "leaving the road ends its episode; a crash into a vehicle or a crash into an object "
        "does not" in text
    )
    assert "135 (120–150) steps/s" in text  # its steps-only rate, from the records


def test_metadrive_that_failed_is_a_row_with_its_error(full_run: Json) -> None:
    full_run["peers"]["metadrive"] = {"error": "ImportError: no module named panda3d"}
    row = table_row(page(full_run), "MetaDrive")
    assert row[1] == "–"
    assert "not measured: ImportError: no module named panda3d" in row[4]


def test_a_rerun_of_the_peers_replaces_them_and_says_when(full_run: Json) -> None:
    peers = copy.deepcopy(full_run["peers"])
    for r, rate in zip(peers["highway-env"], [3.0, 4.0, 5.0], strict=False):
        r["steps_per_second"] = rate
    peers["metadrive"] = metadrive_runs([60.0, 70.0])
    machine = dict(full_run["machine"], date="2030-01-02 03:04 UTC", git="abc1234")
    full_run["reruns"] = {
        "peers": {
            "command": "bench/suite.py --only peers",
            "machine": machine,
            "busy_at_start": 0.9,
            "load": {"start": [6.5, 5.0, 4.0], "end": [7.5, 6.0, 4.5], "seconds": 200.0},
            "result": peers,
        }
    }
    text = page(full_run)
    assert table_row(text, "highway-env")[1].startswith("4.00")
    assert table_row(text, "MetaDrive")[1] == "65.0 (60.0–70.0)"
    assert "`peers` rerun alone on 2030-01-02 03:04 UTC (commit abc1234" in text
    assert "load average went from 6.5 5.0 4.0 to 7.5 6.0 4.5" in text
    assert "noisy" in text
    # The SUMO goal compares with the fresh-traffic figures of the same run: the full run's SUMO.
    sumo01 = [
        float(r["steps_per_second"])
        for x in full_run["peers"]["sumo"]
        for r in x["rows"]
        if r["density"] == 0.1
    ]
    if full_run.get("fresh"):
        assert f"{statistics.median(sumo01):,.0f} SUMO steps/s" in text


def test_a_failed_rerun_keeps_the_full_runs_section(full_run: Json) -> None:
    before = page(full_run)
    full_run["reruns"] = {
        "peers": {
            "command": "bench/suite.py --only peers",
            "machine": full_run["machine"],
            "busy_at_start": 0.0,
            "load": {"start": [0.1, 0.1, 0.1], "end": [0.2, 0.1, 0.1], "seconds": 1.0},
            "result": {"error": "pip could not reach the index"},
        }
    }
    text = page(full_run)
    assert "it failed (pip could not reach the index), so the full run's is shown" in text
    assert table_row(text, "highway-env") == table_row(before, "highway-env")


def test_only_names_an_unknown_section() -> None:
    done = subprocess.run(
        [sys.executable, str(BENCH / "suite.py"), "--only", "peers,nosuch"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode != 0
    assert "--only: unknown section nosuch" in done.stderr


def test_ci_records_are_rows_in_their_order_with_pytests_summary() -> None:
    from page import page_ci

    def record(label: str, exit_code: int, summary: str) -> Json:
        return {
            "label": label,
            "commit": label[:3],
            "date": "2026-12-22 10:00 UTC",
            "exit": exit_code,
            "wall_s": 600.0,
            "cpu_s": 900.0,
            "load": {"start": [1.234, 1.0, 0.5], "end": [2.0, 1.5, 1.0]},
            "log_tail": ["...", f"===== {summary} in 146.84s (0:02:26) ====="],
        }

    table = page_ci([record("before", 2, "1 failed, 302 passed"), record("after", 0, "378 passed")])
    rows = [
        line
        for line in table.splitlines()
        if line.startswith("| before") or line.startswith("| after")
    ]
    assert [r.split(" | ")[0] for r in rows] == ["| before", "| after"]
    assert "**failed** (exit 2) | 1 failed, 302 passed | **10.0 min** | 15.0 min" in rows[0]
    assert "passed | 378 passed |" in rows[1] and "1.23 1.00 0.50 → 2.00 1.50 1.00" in rows[1]
    assert "Not measured yet" in page_ci([])
