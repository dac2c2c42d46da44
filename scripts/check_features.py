#!/usr/bin/env python3
"""Checks that every cargo invocation of CI and of the wheel resolves the same features.

Cargo unifies a dependency's features over the packages and targets one invocation builds, so
`cargo build --workspace --bins` (make setup), `cargo test --workspace` (dev-dependencies on) and
maturin's build of the `junction` crate alone can each pick other features of a shared
dependency, and then each compiles that dependency and everything above it again. server/Cargo.toml
names the missing features (its "workspace hack" block); this script fails, naming the crate and
the features to add there, when a dependency change makes the three disagree again.

    python3 scripts/check_features.py
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# What each build selects: (cargo tree arguments, what runs it).
BUILDS = {
    "make setup (cargo build --workspace --bins)": ["--workspace", "-e", "normal,build"],
    "cargo test --workspace": ["--workspace", "-e", "normal,build,dev"],
    "the wheel (maturin: the junction crate alone)": ["-p", "junction", "-e", "normal,build"],
}


def features(args: list[str]) -> dict[str, set[str]]:
    """Each package of the build and the features it is compiled with."""
    # Not --offline: on a fresh clone the dev-dependencies' sources are not fetched yet.
    run = subprocess.run(
        ["cargo", "tree", "--prefix", "none", "-f", "{p}|{f}", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if run.returncode != 0:
        sys.exit(f"check_features: cargo tree {' '.join(args)} failed:\n{run.stderr}")
    out = run.stdout
    found: dict[str, set[str]] = {}
    for line in out.splitlines():
        line = line.removesuffix(" (*)").strip()
        if "|" not in line:
            continue
        package, feats = line.split("|", 1)
        found.setdefault(package.split(" (")[0], set()).update(f for f in feats.split(",") if f)
    return found


def main() -> int:
    resolved = {name: features(args) for name, args in BUILDS.items()}
    union: dict[str, set[str]] = {}
    for found in resolved.values():
        for package, feats in found.items():
            union.setdefault(package, set()).update(feats)
    problems = []
    for name, found in resolved.items():
        for package, feats in sorted(found.items()):
            missing = union[package] - feats
            if missing:
                problems.append(f"{package}: {name} lacks {', '.join(sorted(missing))}")
    if problems:
        print("check_features: builds resolve different features, so each compiles these again:")
        print("\n".join(f"  {p}" for p in problems))
        print(
            "name the features in server/Cargo.toml's workspace-hack block"
            " (or [workspace.dependencies])"
        )
        return 1
    n = len(BUILDS)
    print(f"check_features: {n} builds resolve the same features for every shared package")
    return 0


if __name__ == "__main__":
    sys.exit(main())
