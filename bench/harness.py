"""What every part of the benchmark suite (bench/suite.py) shares: its paths and workloads,
progress lines, subprocesses that print JSON, load and busy readings, and the machine's
description.

Imported by bench/suite.py and the modules beside it, with bench/ on sys.path.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
JUNCTION = ROOT / "target" / "release" / "junction"
RUST_BENCH = ROOT / "target" / "release" / "examples" / "bench"
RUST_ECHO = ROOT / "target" / "release" / "examples" / "echo"
BASELINES = ROOT / "target" / "release" / "junction-baselines"
PEERS_VENV = ROOT / ".venv-peers"
PEERS_PY = PEERS_VENV / "bin" / "python"
OUT = ROOT / "out" / "bench"
DENSITIES = [0.05, 0.1, 0.2, 0.3]
BATCHES = [1, 16, 64, 256]
MEMORY_ENVS = [1, 1000, 10_000]
STAGES = ["world", "shield", "env"]
LIBTORCH = Path.home() / ".cache" / "junction" / "libtorch" / "torch"

Json = dict[str, Any]
T0 = time.monotonic()


def log(msg: str) -> None:
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    print(f"[bench {time.monotonic() - T0:6.0f} s, load {load}] {msg}", file=sys.stderr, flush=True)


def loadavg() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def busy_fraction(seconds: float = 3.0) -> float:
    """Share of all cores busy over `seconds` while the suite itself idles (from /proc/stat).

    The load average cannot tell: its 1-minute figure still carries the build that `make bench`
    runs just before, long after the build has ended."""

    def sample() -> tuple[int, int]:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
        idle = fields[3] + fields[4]  # idle + iowait
        return idle, sum(fields[:8])

    idle0, total0 = sample()
    time.sleep(seconds)
    idle1, total1 = sample()
    return 1.0 - (idle1 - idle0) / max(1, total1 - total0)


def run(
    cmd: Sequence[str | Path],
    *,
    timeout: float = 900,
    env: dict[str, str] | None = None,
    check: bool = True,
) -> subprocess.CompletedProcess[str]:
    args = [str(c) for c in cmd]
    done = subprocess.run(
        args,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
        env={**os.environ, **(env or {})},
        check=False,
    )
    if check and done.returncode != 0:
        raise RuntimeError(
            f"{' '.join(args)}: exit {done.returncode}\n"
            f"{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
        )
    return done


def last_json(out: str) -> Json:
    for line in reversed(out.strip().splitlines()):
        if line.startswith("{"):
            value: Json = json.loads(line)
            return value
    raise ValueError(f"no JSON line in output:\n{out[-2000:]}")


def run_json(cmd: Sequence[str | Path], **kw: Any) -> Json:
    return last_json(run(cmd, **kw).stdout)


def stats(values: Sequence[float]) -> Json:
    return {
        "median": statistics.median(values),
        "min": min(values),
        "max": max(values),
        "n": len(values),
    }


# --------------------------------------------------------------------------------------------
# Set-up


def machine() -> Json:
    cpu = "unknown"
    mhz = ""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name") and cpu == "unknown":
            cpu = line.split(":", 1)[1].strip()
        if line.startswith("cpu MHz") and not mhz:
            mhz = line.split(":", 1)[1].strip()
    mem_kb = int(Path("/proc/meminfo").read_text().split()[1])

    def version(cmd: list[str]) -> str:
        try:
            return run(cmd, check=False).stdout.strip().splitlines()[0]
        except (OSError, IndexError):
            return "unknown"

    return {
        "cpu": cpu,
        "cpu_mhz": mhz,
        "nproc": os.cpu_count() or 1,
        "memory_gib": round(mem_kb / 2**20, 1),
        "kernel": platform.release(),
        "rustc": version(["rustc", "--version"]),
        "python": platform.python_version(),
        "git": version(["git", "rev-parse", "--short", "HEAD"]),
        "git_dirty": bool(run(["git", "status", "--porcelain"], check=False).stdout.strip()),
        "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }


def build() -> None:
    log("building: cargo build --release -p junction, junction-client examples")
    run(["cargo", "build", "--release", "-p", "junction"], timeout=3600)
    run(["cargo", "build", "--release", "-p", "junction-client", "--examples"], timeout=3600)
