"""The fresh-traffic goals of `make bench`: what episode restarts cost, per start method.

    .venv/bin/python bench/fresh_goals.py --seconds 3 --repeats 3    # measure alone, print JSON

Measured (in-process, one core, density 0.1, random offered actions, fast-forward off, as the
suite's env stage): env steps per second with episode restarts included and steps only, for
`env.start = "placed"` (the default), `"warm-up"` and `env.traffic = continue`. The goals
(docs/benchmarks.md) are judged by `goal_rows` from these and from the suite's own SUMO and
Python 256-env runs:

* restarts included ≥ 50 % of the steps-only rate at density 0.1 (default start);
* the full env step with restarts ≥ 10× SUMO libsumo stepping the T-junction (same run);
* 256 envs from Python with fresh traffic ≥ 200,000 env steps/s (the suite's transport run).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from harness import JUNCTION, Json, run_json

STARTS: dict[str, list[str]] = {
    "placed": ["--set", "env.start=placed"],
    "warm-up": ["--set", "env.start=warm-up"],
    "continue": ["--set", "env.traffic=continue"],
}


def measure(seconds: float, repeats: int, junction: Path = JUNCTION) -> Json:
    """Every start method's in-process env rates at density 0.1, `repeats` times each."""
    out: Json = {name: [] for name in STARTS}
    for _ in range(repeats):
        for name, extra in STARTS.items():
            cmd = [junction, "bench", "--stage", "env", "--densities", "0.1"]
            cmd += ["--seconds", str(seconds), "--json", *extra]
            row = run_json(cmd, timeout=600)["rows"][0]
            out[name].append(
                {
                    "with_restarts": float(row["steps_per_second"]),
                    "steps_only": float(row["steps_per_second_excluding_resets"]),
                    "episodes": int(row["episodes"]),
                }
            )
    return out


def _median(runs: list[Json], key: str) -> float:
    return statistics.median(float(r[key]) for r in runs)


def goal_rows(fresh: Json | None, sumo: Any, python_256: list[float]) -> list[list[str]]:
    """[goal, mark, figure] rows; `sumo` is the suite's peers["sumo"] (a list of runs), and
    `python_256` the fresh-traffic 256-env rates from Python of each repeat."""

    def mark(ok: bool | None) -> str:
        return "–" if ok is None else ("**met**" if ok else "**not met**")

    rows: list[list[str]] = []
    if fresh:
        p = fresh["placed"]
        share = [r["with_restarts"] / r["steps_only"] for r in p]
        figure = (
            f"{statistics.median(share):.0%} ({_median(p, 'with_restarts'):,.0f} with restarts, "
            f"{_median(p, 'steps_only'):,.0f} steps only); "
        )
        for other in ("warm-up", "continue"):
            o = fresh[other]
            s = statistics.median(r["with_restarts"] / r["steps_only"] for r in o)
            figure += f"`{other}` {s:.0%} ({_median(o, 'with_restarts'):,.0f}); "
        rows.append(
            [
                "env steps with restarts ≥ 50 % of steps only, density 0.1 (placed start)",
                mark(statistics.median(share) >= 0.5),
                figure.rstrip("; "),
            ]
        )
        if isinstance(sumo, list) and sumo:
            s01 = [
                float(r["steps_per_second"]) for x in sumo for r in x["rows"] if r["density"] == 0.1
            ]
            if s01:
                ratio = _median(p, "with_restarts") / statistics.median(s01)
                rows.append(
                    [
                        "full env step with restarts ≥ 10× SUMO libsumo (T-junction, density 0.1)",
                        mark(ratio >= 10),
                        f"{ratio:.1f}× ({_median(p, 'with_restarts'):,.0f} vs "
                        f"{statistics.median(s01):,.0f} SUMO steps/s)",
                    ]
                )
        else:
            rows.append(
                [
                    "full env step with restarts ≥ 10× SUMO libsumo",
                    mark(None),
                    "SUMO not measured in this run",
                ]
            )
    if python_256:
        med = statistics.median(python_256)
        rows.append(
            [
                "256 envs from Python, fresh traffic ≥ 200,000 env steps/s",
                mark(med >= 200_000),
                f"{med:,.0f} ({min(python_256):,.0f}–{max(python_256):,.0f})",
            ]
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    res = measure(args.seconds, args.repeats)
    for row in goal_rows(res, None, []):
        print(" | ".join(row), file=sys.stderr)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
