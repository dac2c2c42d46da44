"""The benchmark suite behind `make bench`: measures, then (re)writes docs/benchmarks.md.

    .venv/bin/python bench/suite.py                 # the full run (~15 min on 2 cores)
    .venv/bin/python bench/suite.py --quick         # a smoke run (~2 min), 1,000-trial training
    .venv/bin/python bench/suite.py --skip-train --skip-peers --repeats 5
    .venv/bin/python bench/suite.py --only peers    # one section again, beside the last full run

Every measurement runs as a subprocess that prints one JSON object on its last line; the suite
gathers them into bench/results/latest.json (raw, with every repeat) and renders
docs/benchmarks.md from bench/benchmarks.template.md. Figures are medians over --repeats, with the
smallest and largest repeat beside them. Progress lines go to stderr.

Measurements (see the rendered page for what each one times):
  in-process   target/release/junction bench --stage world|shield|env, 1 thread and all cores
  by vehicles  the same with --by-vehicles: per-step µs binned by vehicles in sensing range
  ZeroMQ       clients/rust/examples/bench.rs, bench/transport.py, each beside `junction echo`
               (from Rust: clients/rust/examples/echo.rs; from Python: transport.py's own echo)
  peers        highway-env intersection-v0, EnvPool Intersection-v0, SUMO (libsumo) on a
               T-junction, MetaDrive SafeMetaDriveEnv, installed into .venv-peers (bench/peers/)
  memory       RSS of `junction serve` with 1, 1,000 and 10,000 envs made
  training     junction-baselines train --reward braking --episodes 20000
  profile      valgrind --tool=callgrind of the env step, summarised with callgrind_annotate
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# The suite's modules lie beside this file (bench/), found whichever directory it is run from:
# harness.py (what all parts share), measure.py (the measurements), page.py with goals.py and
# figures.py (docs/benchmarks.md), fresh_goals.py and sb3.py (a measurement and its page each).
sys.path.insert(0, str(Path(__file__).resolve().parent))
import fresh_goals  # noqa: E402
import sb3 as sb3_bench  # noqa: E402
from harness import (  # noqa: E402
    BENCH,
    JUNCTION,
    ROOT,
    Json,
    build,
    busy_fraction,
    loadavg,
    log,
    machine,
)
from measure import inprocess, learner, memory, peers, profile, train, transport  # noqa: E402
from page import render  # noqa: E402

# First key of bench/results/latest.json: where the file comes from.
GENERATED_BY = (
    "bench/suite.py (make bench): raw results of one run; docs/benchmarks.md is rendered from "
    "them (bench/suite.py --render-only)"
)


# The sections in the order a full run measures them (the keys of bench/results/latest.json).
SECTIONS = [
    "inprocess",
    "fresh",
    "transport",
    "memory",
    "peers",
    "profile",
    "sb3",
    "train",
    "learner",
]


def sections(args: argparse.Namespace, nproc: int) -> dict[str, Callable[[], Any]]:
    """Each section's measurement, by name."""
    return {
        "inprocess": lambda: inprocess(args, nproc),
        "fresh": lambda: fresh_goals.measure(args.seconds, args.repeats, JUNCTION),
        "transport": lambda: transport(args, nproc),
        "memory": memory,
        "peers": lambda: peers(args),
        "profile": lambda: profile(args),
        "sb3": lambda: sb3_bench.measure(args.seconds),  # bench/sb3.py
        "train": lambda: train(args),
        "learner": lambda: learner(args),
    }


def section(name: str, f: Callable[[], Any]) -> tuple[Any, Json]:
    """One section's result (or {"error": …}: a failed section is reported, the rest still
    runs) and the load average at its start and end."""
    t = time.perf_counter()
    start = loadavg()
    try:
        out = f()
    except Exception as e:
        log(f"{name} FAILED: {e}")
        out = {"error": str(e)[:2000]}
    return out, {"start": start, "end": loadavg(), "seconds": time.perf_counter() - t}


def rerun(args: argparse.Namespace) -> None:
    """`--only`: measures the named sections and keeps each in --results under `reruns`, with
    its own command, machine, date and load; the full run's sections stay as they were, and the
    page (bench/page.py) shows a rerun in place of its section and says so."""
    unknown = [n for n in args.only if n not in SECTIONS]
    if unknown:
        sys.exit(f"--only: unknown section {', '.join(unknown)} (known: {', '.join(SECTIONS)})")
    if not args.results.exists():
        sys.exit(f"--only needs a full run's results in {args.results}: run make bench first")
    res = json.loads(args.results.read_text())
    if not args.skip_build:
        build()
    busy = busy_fraction()
    m = machine()
    measurers = sections(args, m["nproc"])
    reruns = res.setdefault("reruns", {})
    for name in args.only:
        out, load = section(name, measurers[name])
        reruns[name] = {
            "command": "bench/suite.py " + " ".join(sys.argv[1:]),
            "args": {k: (str(x) if isinstance(x, Path) else x) for k, x in vars(args).items()},
            "machine": m,
            "busy_at_start": busy,
            "load": load,
            "result": out,
        }
    args.results.write_text(json.dumps(res, indent=1))
    log(f"wrote {args.results} (reruns: {', '.join(args.only)})")
    args.doc.write_text(render(res, argparse.Namespace(**res["args"])))
    log(f"wrote {args.doc}")
    failed = [
        n
        for n in args.only
        if isinstance(reruns[n]["result"], dict) and "error" in reruns[n]["result"]
    ]
    if failed:
        log(f"sections that failed: {', '.join(failed)}")
        sys.exit(1)


# --------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--quick", action="store_true", help="smoke run: 0.5 s, 1 repeat, 1000-episode training"
    )
    ap.add_argument("--repeats", type=int, default=None, help="repeats of each figure (default 3)")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per figure (default 3)")
    ap.add_argument(
        "--latency-steps", type=int, default=None, help="timed round trips (default 5000)"
    )
    ap.add_argument(
        "--train-episodes", type=int, default=None, help="default 20000 (--quick: 1000, not judged)"
    )
    ap.add_argument("--profile-steps", type=int, default=None, help="env steps under callgrind")
    ap.add_argument("--skip-build", action="store_true")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-peers", action="store_true")
    ap.add_argument("--skip-profile", action="store_true")
    ap.add_argument(
        "--loaded", action="store_true", help="mark the figures as from a loaded machine"
    )
    ap.add_argument("--results", type=Path, default=BENCH / "results" / "latest.json")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "benchmarks.md")
    ap.add_argument(
        "--render-only", action="store_true", help="re-render --doc from --results, measure nothing"
    )
    ap.add_argument(
        "--only",
        type=lambda s: s.split(","),
        default=None,
        metavar="SECTION[,SECTION]",
        help=f"measure only these sections ({', '.join(SECTIONS)}) and keep them in --results "
        "under `reruns`, beside the last full run, which the page uses for the rest",
    )
    args = ap.parse_args()
    q = args.quick
    args.repeats = args.repeats or (1 if q else 3)
    args.seconds = args.seconds or (0.5 if q else 3.0)
    args.latency_steps = args.latency_steps or (1000 if q else 5000)
    args.profile_steps = args.profile_steps or (5000 if q else 20_000)
    args.train_episodes = args.train_episodes or (1000 if q else 20_000)
    if args.render_only:
        res = json.loads(args.results.read_text())
        args.doc.write_text(render(res, argparse.Namespace(**res["args"])))
        log(f"wrote {args.doc}")
        return
    if args.only:
        rerun(args)
        return

    res: Json = {
        "generated_by": GENERATED_BY,
        "command": "make bench"
        + (f" BENCH_ARGS='{' '.join(sys.argv[1:])}'" if sys.argv[1:] else ""),
        "args": {k: (str(x) if isinstance(x, Path) else x) for k, x in vars(args).items()},
        "load": {"start": loadavg()},
    }
    if not args.skip_build:
        build()
    res["machine"] = machine()
    res["busy_at_start"] = busy_fraction()
    nproc = res["machine"]["nproc"]
    log(f"machine: {res['machine']['cpu']}, {nproc} cores")

    measurers = sections(args, nproc)
    for name in SECTIONS:
        if name == "peers" and args.skip_peers:
            res["peers"] = None
        elif name == "profile" and args.skip_profile:
            res["profile"] = {"error": "--skip-profile"}
        elif name in ("train", "learner") and args.skip_train:
            res[name] = {"skipped": "--skip-train"}
        else:
            res[name], res["load"][name] = section(name, measurers[name])
    res["load"]["end"] = loadavg()
    failed = [k for k, x in res.items() if isinstance(x, dict) and "error" in x and k != "profile"]
    res["errors"] = {k: res[k]["error"] for k in failed}
    for k in failed:
        res[k] = None
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=1))
    log(f"wrote {args.results}")
    args.doc.write_text(render(res, args))
    log(f"wrote {args.doc}")
    if failed:
        log(f"sections that failed (left out of the page): {', '.join(failed)}")
        sys.exit(1)


if __name__ == "__main__":
    main()
