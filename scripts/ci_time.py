#!/usr/bin/env python3
"""Times CI from nothing: a clean clone of one commit, then `bash .ci/run` (what CI runs).

    python3 scripts/ci_time.py --ref HEAD --label after     # appends to bench/results/ci.json

The clone gets no target/, .venv or build output; the machine's download caches stay as they
are (cargo's registry, ~/.cache/junction's libtorch and PyTorch wheels, pip's cache), so the time
is set-up, builds and tests, not downloads. Wall time depends on what else runs on the machine,
so the record keeps the CPU time of the whole run (every child process: compilers, linkers,
tests) and the load average at its start and end beside it. bench/page.py puts the records in
docs/benchmarks.md's CI section.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "bench" / "results" / "ci.json"


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(
        ["git", *args], cwd=cwd, check=True, capture_output=True, text=True
    ).stdout.strip()


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--ref", default="HEAD", help="the commit to clone and test (default HEAD)")
    ap.add_argument("--label", required=True, help="what the record is, e.g. before / after")
    ap.add_argument("--records", type=Path, default=RECORDS)
    ap.add_argument("--keep", action="store_true", help="keep the clone (its log is ci.log)")
    args = ap.parse_args()

    commit = git("rev-parse", args.ref)
    work = Path(tempfile.mkdtemp(prefix="junction-ci-"))
    clone = work / "junction"
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)], check=True)
    git("checkout", "-q", commit, cwd=clone)
    log = work / "ci.log"
    load_start = list(os.getloadavg())
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    with log.open("w") as out:
        rc = subprocess.run(
            ["bash", ".ci/run"], cwd=clone, stdout=out, stderr=subprocess.STDOUT
        ).returncode
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    tail = log.read_text(errors="replace").splitlines()[-5:]
    record = {
        "label": args.label,
        "commit": commit[:7],
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": "bash .ci/run (make test) on a clean clone",
        "exit": rc,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "nproc": os.cpu_count(),
        "load": {"start": load_start, "end": list(os.getloadavg())},
        "log_tail": tail,
    }
    records = json.loads(args.records.read_text()) if args.records.exists() else []
    records.append(record)
    args.records.write_text(json.dumps(records, indent=1) + "\n")
    print(json.dumps(record, indent=1))
    if args.keep:
        print(f"clone and log kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
