#!/usr/bin/env python3
"""Runs a `junction-baselines sweep` on a Ray cluster: one Ray task per sweep task, then the merge.

    scripts/sweep_ray.py [--address ray://head:10001 | --num-cpus 8] -- \\
        --densities 0.05,0.1,0.2,0.3 --z -1,-5,-10 --out /shared/sweep

Everything after ``--`` is passed to ``junction-baselines sweep`` unchanged (docs/sweeps.md):
``--list-cells --json`` first (which also writes ``OUT/sweep.toml`` and names each cell's task: a
density's baselines, or a population of nets that learn together), then every task as
``--task T --quiet`` in its own Ray task (one CPU each, any order, on any node that sees ``OUT``
and has the binary at the same path), then ``--merge`` here. The result is the local sweep's:
every number in ``summary.csv`` depends only on the spec. A failed task leaves the others
finished; the merge is not run, the failed tasks and the end of their output are printed, and
running the same command again resumes (finished cells are skipped).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BASELINES = ROOT / "target" / "release" / "junction-baselines"


def sweep(binary: Path, args: list[str], *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(binary), "sweep", *args, *extra], capture_output=True, text=True, check=False
    )


def run_task(binary: str, args: list[str], index: int) -> tuple[int, int, str]:
    """One sweep task (a Ray task's body): (index, exit status, the end of its stderr)."""
    done = sweep(Path(binary), args, "--task", str(index), "--quiet")
    return index, done.returncode, done.stderr[-2000:]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ours, sweep_args = (
        (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, [])
    )
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--address", help="a running Ray cluster (default: start a local one)")
    ap.add_argument("--num-cpus", type=int, help="CPUs of the local Ray cluster (default: all)")
    ap.add_argument("--baselines", type=Path, default=BASELINES, help="junction-baselines binary")
    a = ap.parse_args(ours)
    if not sweep_args:
        ap.error("give the sweep's arguments after --, at least --out DIR")
    if not a.baselines.is_file():
        ap.error(f"{a.baselines} not found: cargo build --release -p junction-baselines")
    listed = sweep(a.baselines, sweep_args, "--list-cells", "--json")
    if listed.returncode != 0:
        print(listed.stderr, file=sys.stderr, end="")
        return listed.returncode
    cells: list[dict[str, Any]] = json.loads(listed.stdout)
    tasks: dict[int, str] = {int(c["task"]): str(c["task_id"]) for c in cells}

    import ray  # an optional extra: pip install 'junction-gym[ray]'

    ray.init(address=a.address, num_cpus=a.num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(run_task)
        binary = str(a.baselines.resolve())
        results = ray.get([task.remote(binary, sweep_args, t) for t in sorted(tasks)])
    finally:
        ray.shutdown()
    failed = [(i, rc, err) for i, rc, err in results if rc != 0]
    for i, rc, err in failed:
        print(f"task {i} ({tasks[i]}) failed with status {rc}:\n{err}", file=sys.stderr)
    if failed:
        return 1
    merged = sweep(a.baselines, sweep_args, "--merge")
    print(merged.stdout, end="")
    print(merged.stderr, file=sys.stderr, end="")
    return merged.returncode


if __name__ == "__main__":
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    sys.exit(main())
