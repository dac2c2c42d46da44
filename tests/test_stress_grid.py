"""scripts/stress_grid.py's table and figures from records (the audits themselves are
junction audit's, tested in server/tests/stress.rs)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import stress_grid  # noqa: E402


def record(knob: str, value: str, policy: str, collisions: int) -> dict[str, Any]:
    gos = 1000
    rate = collisions / gos * 1e6
    return {
        "knob": knob,
        "value": value,
        "policy": policy,
        "density": 0.1,
        "episodes": gos,
        "row": {
            "collisions": collisions,
            "collisions_per_million_gos": rate,
            "collisions_per_million_gos_ci95": [rate * 0.8, rate * 1.2 + 3000],
            "timeouts": 7,
            "go_decisions": gos,
            "toward_rate_per_decision": 2e-3,
            "mean_delta": 1.7e-2,
        },
    }


def test_the_table_orders_points_as_the_grid_and_bolds_no_collision() -> None:
    records = [
        record("sensing.p_detect", "0.9", "random", 120),
        record("none", "", "random", 0),
        record("sensing.latency", "0.2", "random", 0),
    ]
    rows = [line for line in stress_grid.table(records).splitlines() if line.startswith("| random")]
    assert [r.split(" | ")[2] for r in rows] == ["—", "`sensing.p_detect`", "`sensing.latency`"]
    assert "| **0** | 0 [0, 3,000] |" in rows[0]
    assert "| — | 1,000 | 120 | 120,000 [96,000, 147,000] | 7 | 1,000 | 0 |" in rows[1]
    assert "| 0.2 s |" in rows[2]
    fixed = record("sensing.p_detect", "0.9", "random", 0) | {"fix": "sensing.coast_steps=5"}
    rows = [line for line in stress_grid.table([fixed]).splitlines() if line.startswith("| random")]
    assert "| 0.9 | `sensing.coast_steps=5` | 1,000 | **0** |" in rows[0]


def test_figures_are_drawn_for_every_knob_even_with_points_missing() -> None:
    records = [record("none", "", p, 0) for p in ("random", "go-when-safe")]
    records.append(record("sensing.occluders", stress_grid.OCCLUDED_CORNERS, "random", 200))
    figs = stress_grid.figures(records)
    assert set(figs) == {"collisions", "envelope"}
    for img in figs.values():
        assert img.size[0] > 900 and img.size[1] > 500
        # Something beyond white was drawn in every panel's box.
        colours = img.getcolors(1 << 20)
        assert colours is not None and len(colours) > 10


def test_a_fixed_point_stands_beside_the_same_point_without_its_fix() -> None:
    plain = record("sensing.p_detect", "0.9", "random", 120)
    fixed = record("sensing.p_detect", "0.9", "random", 0) | {"fix": "sensing.coast_steps=5"}
    lonely = record("sensing.latency", "0.2", "random", 0) | {
        "fix": "sensing.compensate_latency=true"
    }
    rows = stress_grid.fixes_table([plain, fixed, lonely]).splitlines()[2:]
    assert len(rows) == 2  # fixed points only
    assert "| `sensing.coast_steps=5` | 120 → **0** | 0 [0, 3,000] | 7 → 7 | 1,000 |" in rows[0]
    assert "| — → **0** |" in rows[1]  # no unfixed twin: said, not invented


def test_the_measured_delta_twin_is_set_beside_the_stated_and_bold_when_exceeded() -> None:
    plain = record("sensing.latency", "0.4", "random", 0)
    plain["row"]["toward_rate_per_decision"] = 2e-2
    twin = record("sensing.latency", "0.4", "random", 0) | {"delta": "measured"}
    twin["row"]["toward_rate_per_decision"] = 2e-2
    twin["row"]["mean_delta"] = 5e-2
    measured = {stress_grid.twin(twin): twin}
    row = stress_grid.table([plain], measured).splitlines()[2]
    assert row.endswith("| 2.00e-02 | 1.70e-02 | 5.00e-02 |")  # exits above stated, not measured
    twin["row"]["mean_delta"] = 1e-2
    assert stress_grid.table([plain], measured).splitlines()[2].endswith("| **1.00e-02** |")
    figs = stress_grid.figures([plain], measured)
    assert (44, 160, 44) in {c for _, c in figs["envelope"].getcolors(1 << 20)}
    # A twin that played other episodes is refused, not drawn.
    twin["row"]["timeouts"] = 8
    try:
        stress_grid.table([plain], measured)
    except SystemExit as e:
        assert "other episodes" in str(e)
    else:
        raise AssertionError("a twin with other counts was accepted")


def test_the_fix_table_sets_decision_steps_beside_where_recorded() -> None:
    plain = record("traffic.speeders.share", "0.1", "random", 1)
    plain["row"]["mean_decision_steps"] = 16.2
    fixed = record("traffic.speeders.share", "0.1", "random", 0) | {
        "fix": "shield.unseen_speed_factor=2.0"
    }
    fixed["row"]["mean_decision_steps"] = 19.5
    plain["row"]["env_steps"] = 198_000
    rows = stress_grid.fixes_table([plain, fixed]).splitlines()[2:]
    assert rows[0].endswith("| 16.2 → 19.5 | 198.0 → — |")
    del plain["row"]["mean_decision_steps"]
    assert "| — → 19.5 |" in stress_grid.fixes_table([plain, fixed]).splitlines()[2]
