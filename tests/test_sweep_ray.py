"""scripts/sweep_ray.py: a sweep whose cells run as Ray tasks on a local Ray cluster
(ray.init(num_cpus=2)) gives byte for byte the summary of the same sweep run locally."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is the optional extra `make setup` installs")

# A small sweep (as baselines/tests/sweep.rs): 2 densities × (baselines, Net B, one Net M).
SPEC = ["--densities", "0.1,0.2", "--z", "-5", "--margins", "0,4", "--episodes", "40"]
SPEC += ["--eval-episodes", "12", "--seeds", "3"]


def _load(repo_root: Path):  # noqa: ANN202 (a module)
    spec = importlib.util.spec_from_file_location(
        "sweep_ray", repo_root / "scripts" / "sweep_ray.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def baselines(baselines_bin: Path) -> Path:
    return baselines_bin


def test_ray_sweep_equals_the_local_sweep(repo_root: Path, baselines: Path, tmp_path: Path) -> None:
    local = tmp_path / "local"
    subprocess.run(
        [str(baselines), "sweep", *SPEC, "--out", str(local), "--jobs", "2", "--quiet"],
        check=True,
        timeout=900,
    )
    on_ray = tmp_path / "ray"
    mod = _load(repo_root)
    rc = mod.main(
        ["--num-cpus", "2", "--baselines", str(baselines), "--", *SPEC, "--out", str(on_ray)]
    )
    assert rc == 0
    assert (on_ray / "summary.csv").read_bytes() == (local / "summary.csv").read_bytes()
    cells = sorted(p.name for p in (on_ray / "cells").iterdir())
    assert len(cells) == 6 and all((on_ray / "cells" / c / "cell.json").is_file() for c in cells)


def test_a_refused_sweep_stops_before_any_cell(
    repo_root: Path, baselines: Path, tmp_path: Path
) -> None:
    # A DQN config that does not exist is refused before any cell runs; nothing is merged.
    out = tmp_path / "bad"
    args = ["--densities", "0.1", "--z", "-5", "--episodes", "4", "--eval-episodes", "2"]
    bad_config = tmp_path / "missing.toml"
    mod = _load(repo_root)
    rc = mod.main(
        ["--num-cpus", "2", "--baselines", str(baselines), "--"]
        + [*args, "--config", str(bad_config), "--out", str(out)]
    )
    assert rc != 0
    assert not (out / "summary.csv").exists()


def test_without_sweep_arguments_it_says_what_to_give(repo_root: Path) -> None:
    done = subprocess.run(
        [sys.executable, str(repo_root / "scripts" / "sweep_ray.py")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 2 and "after --" in done.stderr
