"""The committed ten-seed reference sweep (bench/results/sweep10/, scripts/sweep_artefacts.py):
its files rebuild its report and docs/results.md's tables byte for byte, stay within their size
budget, and its committed nets replay their committed evaluation trials."""

from __future__ import annotations

import csv
import gzip
import json
import subprocess
import sys
from pathlib import Path

import pytest

BUDGET_MB = 25.0


@pytest.fixture(scope="module")
def artefacts(repo_root: Path) -> Path:
    d = repo_root / "bench" / "results" / "sweep10"
    if not (d / "sweep.toml").is_file():
        pytest.fail(f"{d} holds no sweep: see scripts/sweep_artefacts.py", pytrace=False)
    return d


@pytest.fixture(scope="module")
def baselines(baselines_bin: Path) -> Path:
    return baselines_bin


def test_the_committed_files_rebuild_the_committed_report(
    artefacts: Path, baselines: Path, tmp_path: Path
) -> None:
    out = tmp_path / "rebuilt"
    subprocess.run(
        [str(baselines), "report", "--from", str(artefacts), "--out", str(out)],
        check=True,
        timeout=600,
        capture_output=True,
    )
    for f in ["report.md", "summary.csv"]:
        assert (out / f).read_bytes() == (artefacts / f).read_bytes(), f
    rebuilt = json.loads((out / "summary.json").read_text())
    committed = json.loads((artefacts / "summary.json").read_text())
    assert rebuilt["rows"] == committed["rows"]
    assert len(list((out / "figures").glob("*.png"))) == 6


def test_the_results_page_is_what_the_committed_files_rebuild(
    repo_root: Path, baselines: Path
) -> None:
    done = subprocess.run(
        [sys.executable, str(repo_root / "scripts" / "results_page.py"), "--check"]
        + ["--binary", str(baselines)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_artefacts_stay_within_their_budget(artefacts: Path) -> None:
    files = [p for p in artefacts.rglob("*") if p.is_file()]
    size = sum(p.stat().st_size for p in files) / 1e6
    assert size <= BUDGET_MB, f"{size:.1f} MB in {len(files)} files"
    spec = (artefacts / "sweep.toml").read_text()
    nets = [c for c in (artefacts / "cells").iterdir() if (c / "train" / "online.ot").is_file()]
    # Every net of the spec has its weights: 3 densities × 4 nets × 10 seeds.
    assert "seeds = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]" in spec
    assert len(nets) == 120


def test_a_committed_net_replays_its_committed_evaluation(
    artefacts: Path, baselines: Path, tmp_path: Path
) -> None:
    cell = artefacts / "cells" / "d0.1-net-m-5-s7"
    n = 40
    trials = tmp_path / "trials.csv"
    subprocess.run(
        [str(baselines), "eval", "--policy", str(cell / "train"), "--episodes", str(n)]
        + ["--seed", "0", "--trials", str(trials), "--json"],
        check=True,
        timeout=300,
        capture_output=True,
    )
    with trials.open() as f:
        again = list(csv.DictReader(f))
    with gzip.open(cell / "eval-net-m-5.csv.gz", "rt") as f:
        committed = list(csv.DictReader(f))[:n]
    assert again == committed
