#!/usr/bin/env python3
"""Copies a finished sweep's files that every number of its report rests on into a folder small
enough to commit (bench/results/sweep10/ holds the ten-seed reference sweep's).

    .venv/bin/python scripts/sweep_artefacts.py --from out/full10 --to bench/results/sweep10
    target/release/junction-baselines report --from bench/results/sweep10 --out /tmp/rebuilt

What is kept, per cell: `cell.json` (results, training totals, timings), every evaluation trial
(`eval-*.csv.gz`, one row per trial with its seed), and for a net its training trials
(`train/train.csv.gz`) with the columns the report and the figures read (outcome, min_gap,
braking_steps, decision_steps; a trial's seed and ε follow from the net's seed and the schedule,
the per-trial loss is left out), its final weights (`train/online.ot`, the net
`junction-baselines eval --policy DIR` plays) and its `checkpoint.json`, `config.toml` and
`scenario.toml`. The trial logs are gzipped (`report` reads `X.csv.gz` where `X.csv` is absent).
Left out: the target net and RMSProp state (only a resumed training needs
them). `report --from` rebuilds summary.csv, summary.json, report.md and the figures from these
alone; tests/test_artefacts.py checks that the committed report.md is what they rebuild.
"""

from __future__ import annotations

import argparse
import gzip
import shutil
import sys
from pathlib import Path

TRAIN_COLUMNS = ["outcome", "min_gap", "braking_steps", "decision_steps"]
NET_FILES = ["online.ot", "checkpoint.json", "config.toml", "scenario.toml"]


def gz(dst: Path, text: str) -> None:
    # mtime 0 and no file name in the header: the same text gives the same bytes.
    with dst.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as f:
        f.write(text.encode())


def trim(src: Path, dst: Path, columns: list[str]) -> None:
    lines = src.read_text().splitlines()
    header = lines[0].split(",")
    idx = [header.index(c) for c in columns]
    out = [",".join(columns)]
    out += [",".join(f[i] for i in idx) for f in (line.split(",") for line in lines[1:])]
    gz(dst, "\n".join(out) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--from", dest="src", type=Path, required=True, help="a finished sweep's --out")
    ap.add_argument("--to", type=Path, required=True)
    a = ap.parse_args()
    if not (a.src / "sweep.toml").is_file():
        ap.error(f"{a.src} holds no sweep.toml: not a sweep's output folder")
    if a.to.exists():
        shutil.rmtree(a.to)
    (a.to / "cells").mkdir(parents=True)
    for f in ["sweep.toml", "summary.csv", "summary.json", "report.md"]:
        if (a.src / f).is_file():
            shutil.copy2(a.src / f, a.to / f)
    for cell in sorted((a.src / "cells").iterdir()):
        if not (cell / "cell.json").is_file():
            sys.exit(f"{cell} is not finished (no cell.json): finish the sweep first")
        dst = a.to / "cells" / cell.name
        dst.mkdir()
        shutil.copy2(cell / "cell.json", dst / "cell.json")
        for e in sorted(cell.glob("eval-*.csv")):
            gz(dst / f"{e.name}.gz", e.read_text())
        train = cell / "train"
        if train.is_dir():
            (dst / "train").mkdir()
            trim(train / "train.csv", dst / "train" / "train.csv.gz", TRAIN_COLUMNS)
            for f in NET_FILES:
                shutil.copy2(train / f, dst / "train" / f)
    size = sum(p.stat().st_size for p in a.to.rglob("*") if p.is_file())
    print(f"{a.to}: {sum(1 for _ in a.to.rglob('*') if _.is_file())} files, {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
