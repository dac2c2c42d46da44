"""The benchmark suite behind `make bench`: measures, then (re)writes docs/benchmarks.md.

    .venv/bin/python bench/suite.py                 # the full run (~15 min on 2 cores)
    .venv/bin/python bench/suite.py --quick         # a smoke run (~2 min), 1,000-trial training
    .venv/bin/python bench/suite.py --skip-train --skip-peers --repeats 5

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
               T-junction, installed into .venv-peers (bench/peers/)
  memory       RSS of `junction serve` with 1, 1,000 and 10,000 envs made
  training     junction-baselines train --reward braking --episodes 20000
  profile      valgrind --tool=callgrind of the env step, summarised with callgrind_annotate
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import string
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import fresh_goals

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sb3 as sb3_bench  # noqa: E402  (bench/sb3.py, beside this file)
from harness import (  # noqa: E402
    BATCHES,
    BENCH,
    DENSITIES,
    JUNCTION,
    ROOT,
    STAGES,
    Json,
    build,
    busy_fraction,
    loadavg,
    log,
    machine,
    stats,
)
from measure import inprocess, memory, peers, profile, train, transport  # noqa: E402

# First key of bench/results/latest.json: where the file comes from.
GENERATED_BY = (
    "bench/suite.py (make bench): raw results of one run; docs/benchmarks.md is rendered from "
    "them (bench/suite.py --render-only)"
)

# --------------------------------------------------------------------------------------------
# Rendering


def fmt_int(x: float) -> str:
    return f"{x:,.0f}"


def fmt_sig(x: float) -> str:
    """Three significant figures, thousands separated."""
    if x == 0:
        return "0"
    digits = max(0, 2 - int(f"{abs(x):e}".split("e")[1]))
    return f"{x:,.{digits}f}" if digits else f"{round(x, digits):,.0f}"


def spread(values: Sequence[float], f: Callable[[float], str] = fmt_sig) -> str:
    s = stats(values)
    if s["n"] == 1:
        return f(s["median"])
    return f"{f(s['median'])} ({f(s['min'])}–{f(s['max'])})"


def row_values(runs: list[Json], density: float, key: str) -> list[float]:
    out = []
    for r in runs:
        for row in r["rows"]:
            if abs(row["density"] - density) < 1e-9:
                out.append(float(row[key]))
    return out


def md_table(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    align = align or "l" + "r" * (len(header) - 1)
    sep = ["---" if a == "l" else "---:" for a in align]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def render(res: Json, args: argparse.Namespace) -> str:
    """docs/benchmarks.md from one run's results: each section fills its template variables."""
    ip = res.get("inprocess", {})
    tr = res.get("transport")
    mem = res.get("memory")
    trn = res.get("train")
    nproc = res["machine"]["nproc"]
    v = page_header(res, args)
    if ip:
        v |= page_inprocess(ip, nproc)
    if tr:
        v |= page_transport(tr)
    if mem:
        v |= page_memory(mem)
    v |= page_peers(res.get("peers"), ip)
    v |= page_train(trn)
    v |= page_profile(res.get("profile"))
    sumo = (res.get("peers") or {}).get("sumo")
    v["goals_table"] = page_goals(ip, tr, mem, trn, nproc, res.get("fresh"), sumo)
    v["sb3_section"] = sb3_bench.markdown(res.get("sb3"))

    text = (BENCH / "benchmarks.template.md").read_text()
    for key in re.findall(r"\$([a-z_]+)", text):
        v.setdefault(key, "_Not measured in this run._")
    return string.Template(text).substitute(v)


def page_header(res: Json, args: argparse.Namespace) -> dict[str, str]:
    """The run: date, machine, load, mode."""
    m = res["machine"]
    nproc = m["nproc"]
    v: dict[str, str] = {}
    v["date"] = m["date"]
    v["machine"] = (
        f"{m['cpu']} ({m['cpu_mhz']} MHz), `nproc` = {nproc}, {m['memory_gib']} GiB, Linux "
        f"{m['kernel']}, {m['rustc']}, Python {m['python']}; commit {m['git']}"
        + (" with local changes" if m["git_dirty"] else "")
    )
    loads = res["load"]
    v["load"] = (
        f"load average (1/5/15 min) {' '.join(map(str, loads['start']))} at the start, "
        f"{' '.join(map(str, loads['end']))} at the end"
    )
    busy = res.get("busy_at_start")
    loaded = args.loaded or (loads["start"][0] > 0.5 if busy is None else busy > 0.15)
    busy_text = "" if busy is None else f" ({100 * busy:.0f} % of the cores busy at the start)."
    v["loaded_note"] = (
        "**Figures from a loaded machine**: other work shared the cores during this run"
        f"{busy_text or '.'} Treat them as lower bounds with wide spread."
        if loaded
        else f"The machine was otherwise idle at the start ({100 * busy:.0f} % of the cores busy)."
        if busy is not None
        else ""
    )
    mode = []
    if args.quick:
        mode.append("`--quick` (a smoke run: short measurements, one repeat, a short training)")
    v["run_mode"] = (
        f"{args.repeats} repeat{'s' if args.repeats > 1 else ''} of {args.seconds} s per figure"
        + (", " + ", ".join(mode) if mode else "")
        + f"; command `{res['command']}`"
    )
    return v


def page_inprocess(ip: Json, nproc: int) -> dict[str, str]:
    """In-process throughput per stage, with continued traffic, and by vehicles in range."""
    v: dict[str, str] = {}

    def stage_table(stage: str) -> str:
        rows = []
        for d in DENSITIES:
            r = [str(d)]
            for t in sorted({1, nproc}):
                runs = ip[f"{stage}-t{t}"]
                r.append(spread(row_values(runs, d, "steps_per_second")))
                if stage == "env":
                    r.append(spread(row_values(runs, d, "steps_per_second_excluding_resets")))
            r.append(f"{statistics.median(row_values(ip[f'{stage}-t1'], d, 'mean_vehicles')):.1f}")
            rows.append(r)
        head = ["density"]
        for t in sorted({1, nproc}):
            where = "one core" if t == 1 else f"{t} threads"
            if stage == "env":
                head += [f"steps/s, {where} (restarts included)", f"steps/s, {where} (steps only)"]
            else:
                head += [f"steps/s, {where}"]
        head.append("vehicles on the road")
        return md_table(head, rows)

    v["world_table"] = stage_table("world")
    v["shield_table"] = stage_table("shield")
    v["env_table"] = stage_table("env")
    rows = []
    for d in DENSITIES:
        runs = ip["env-continue-t1"]
        rows.append(
            [
                str(d),
                spread(row_values(runs, d, "steps_per_second")),
                spread(row_values(runs, d, "steps_per_second_excluding_resets")),
            ]
        )
    v["continue_table"] = md_table(
        ["density", "env steps/s, one core (restarts included)", "steps only"], rows
    )
    # by vehicles in range: merge the densities, per stage
    bins: dict[str, dict[int, tuple[int, float]]] = {}
    dens_rows = []
    for stage in STAGES:
        b: dict[int, tuple[int, float]] = {}
        for row in ip[f"{stage}-by-vehicles"]["rows"]:
            for x in row["by_vehicles_in_range"]:
                n, us = b.get(x["vehicles_in_range"], (0, 0.0))
                b[x["vehicles_in_range"]] = (n + x["steps"], us + x["steps"] * x["mean_us"])
        bins[stage] = b
    excl = "steps_per_second_excluding_resets"
    for i, row in enumerate(ip["env-by-vehicles"]["rows"]):
        dens_rows.append(
            [str(row["density"]), f"{row['mean_vehicles_in_range']:.1f}"]
            + [f"{1e6 / ip[f'{s}-by-vehicles']['rows'][i][excl]:.2f}" for s in STAGES]
        )
    v["density_vehicles_table"] = md_table(
        ["density", "vehicles in sensing range (mean)", "world µs/step", "world+shield µs/step"]
        + ["env µs/step (steps only)"],
        dens_rows,
    )
    total = sum(n for n, _ in bins["env"].values())
    rows = []
    for k in sorted(bins["env"]):
        n, _ = bins["env"][k]
        if n < max(50, total // 2000):
            continue
        cells = [str(k)]
        for s in STAGES:
            bn, bus = bins[s].get(k, (0, 0.0))
            cells.append(f"{bus / bn:.2f}" if bn >= 50 else "–")
        cells.append(fmt_int(n))
        rows.append(cells)
    v["bins_table"] = md_table(
        ["vehicles in range", "world µs", "world+shield µs", "env µs", "env steps binned"], rows
    )
    xs = [k for k in sorted(bins["env"]) if bins["env"][k][0] >= 50]
    ys = [bins["env"][k][1] / bins["env"][k][0] for k in xs]
    if len(xs) >= 2:
        slope, icpt = statistics.linear_regression(xs, ys, proportional=False)
        v["bins_fit"] = (
            f"A least-squares line through the env rows: **{icpt:.2f} µs + {slope:.3f} µs per "
            f"vehicle in range** (per step, restarts excluded)."
        )
    else:
        v["bins_fit"] = ""
    return v


def py_vals(tr: Json, n: int, key: str) -> list[float]:
    """One figure of the Python transport runs at `n` envs, over the repeats."""
    return [float(r[key]) for run_ in tr["python"] for r in run_["rows"] if r["envs"] == n]


def rust_step_and_echo(tr: Json) -> tuple[float, float]:
    """Median one-env `step` round trip from Rust, and the echo of a reply of its size, µs."""
    rs_step = statistics.median([float(r["step_latency"]["median_us"]) for r in tr["rust"]])
    echo1 = statistics.median([float(e["rows"][0]["median_us"]) for e in tr["rust_echo"]])
    return rs_step, echo1


def page_transport(tr: Json) -> dict[str, str]:
    """ZeroMQ: the Python batch table, two batches in flight, the Rust latency and throughput."""
    v: dict[str, str] = {}
    py_runs, rs_runs, re_runs = tr["python"], tr["rust"], tr["rust_echo"]
    rows = []
    for n in BATCHES:
        rows.append(
            [
                str(n),
                fmt_int(statistics.median(py_vals(tr, n, "reply_bytes"))),
                spread(py_vals(tr, n, "median_us")),
                spread(py_vals(tr, n, "p99_us")),
                spread(py_vals(tr, n, "echo_median_us")),
                spread(py_vals(tr, n, "ratio_to_echo"), lambda x: f"{x:.2f}"),
                spread(py_vals(tr, n, "env_steps_per_second")),
            ]
        )
    piped = [r["pipelined"] for r in py_runs if r.get("pipelined")]
    piped_c = [r["pipelined"] for r in tr.get("python_continue", []) if r.get("pipelined")]

    def rates(runs: list[Json], key: str) -> str:
        return spread([float(p[key]) for p in runs])

    v["pipelined"] = ""
    if piped:
        v["pipelined"] = (
            "**Two batches in flight** (`--pipelined 256`: two 256-env handles, the actions "
            "for one chosen while the server steps the other, as `JunctionVectorEnv."
            "step_async` / `step_wait` on two vector envs; throughput over the loop's wall "
            "time, action choice included): "
            f"{rates(piped, 'env_steps_per_second')} env steps/s with pyzmq + msgpack, "
            f"{rates(piped, 'client_env_steps_per_second')} through `junction_gym`"
        )
        if piped_c:
            v["pipelined"] += (
                f"; with `env.traffic = continue` {rates(piped_c, 'env_steps_per_second')} "
                f"and {rates(piped_c, 'client_env_steps_per_second')}"
            )
        v["pipelined"] += "."
    v["python_table"] = md_table(
        ["envs", "reply bytes", "step median µs", "step p99 µs", "echo median µs"]
        + ["step / echo", "env steps/s"],
        rows,
    )
    lat = [
        ("`hello`", "hello_latency"),
        ("`step` (wait)", "step_latency"),
        ("`step` that autoresets", "autoreset_step_latency"),
    ]
    rows = []
    for name, key in lat:
        rows.append(
            [name]
            + [
                spread([float(r[key][q]) for r in rs_runs])
                for q in ("median_us", "p99_us", "mean_us")
            ]
        )
    rows.append(
        [f"echo of a 1-env step reply ({int(re_runs[0]['rows'][0]['size'])} B)"]
        + [
            spread([float(e["rows"][0][q]) for e in re_runs])
            for q in ("median_us", "p99_us", "mean_us")
        ]
    )
    v["rust_latency_table"] = md_table(
        ["round trip, 1 env", "median µs", "p99 µs", "mean µs"], rows
    )
    rows = []
    for i, n in enumerate(BATCHES):
        rps = [
            float(t["requests_per_second"])
            for r in rs_runs
            for t in r["throughput"]
            if t["envs"] == n
        ]
        eps = [
            float(t["env_steps_per_second"])
            for r in rs_runs
            for t in r["throughput"]
            if t["envs"] == n
        ]
        echo = [float(e["rows"][i]["mean_us"]) for e in re_runs]
        mean_rt = [1e6 / x for x in rps]
        rows.append(
            [
                str(n),
                spread(mean_rt),
                spread(echo),
                f"{statistics.median(mean_rt) / statistics.median(echo):.2f}",
                spread(eps),
            ]
        )
    v["rust_throughput_table"] = md_table(
        [
            "envs",
            "mean round trip µs",
            "echo mean µs (same size)",
            "step / echo",
            "env steps/s",
        ],
        rows,
    )
    return v


def page_memory(mem: list[Json]) -> dict[str, str]:
    """Server RSS by envs made."""
    rows = [
        [
            fmt_int(r["envs"]),
            f"{r['idle_rss_kib'] / 1024:.1f}",
            f"{r['rss_kib'] / 1024:.1f}",
            f"{r['hwm_kib'] / 1024:.1f}",
            f"{r['per_env_kib']:.1f}",
        ]
        for r in mem
    ]
    return {
        "memory_table": md_table(
            ["envs made", "idle RSS MB", "RSS MB", "peak RSS (VmHWM) MB", "KiB per env"], rows
        )
    }


def page_peers(pe: Json | None, ip: Json) -> dict[str, str]:
    """The peers beside junction's in-process figures."""
    v: dict[str, str] = {}
    peer_rows = []
    env1 = statistics.median(row_values(ip["env-t1"], 0.1, "steps_per_second")) if ip else 0.0
    if pe:
        for impl, title in (
            ("highway-env", "highway-env `intersection-v0` (Python)"),
            ("envpool", "EnvPool `Intersection-v0` (C++ port)"),
        ):
            runs = pe.get(impl)
            if isinstance(runs, dict) or not runs:
                err = runs.get("error", "not run") if isinstance(runs, dict) else "not run"
                peer_rows.append([title, "–", "full env step", "–", f"not measured: {err}"])
                continue
            sps = [float(r["steps_per_second"]) for r in runs]
            sim = float(runs[0]["simulated_seconds_per_step"])
            med = statistics.median(sps)
            subs = runs[0]["simulation_frequency"]
            per_sim = env1 * 0.2 / (med * sim)
            peer_rows.append(
                [
                    f"{title} {runs[0]['version']}",
                    spread(sps),
                    f"full env step ({sim:g} s simulated, {subs} sub-steps)",
                    f"{fmt_sig(env1)} (env, one core)",
                    f"**{env1 / med:,.0f}×** per step, {per_sim:,.0f}× per simulated second",
                ]
            )
        su = pe.get("sumo")
        if isinstance(su, dict) or not su:
            err = su.get("error", "not run") if isinstance(su, dict) else "not run"
            peer_rows.append(["SUMO libsumo", "–", "traffic step", "–", f"not measured: {err}"])
        elif ip:
            for d in DENSITIES:
                sps = [
                    float(r["steps_per_second"]) for x in su for r in x["rows"] if r["density"] == d
                ]
                veh = [
                    float(r["mean_vehicles"]) for x in su for r in x["rows"] if r["density"] == d
                ]
                w = statistics.median(row_values(ip["world-t1"], d, "steps_per_second"))
                peer_rows.append(
                    [
                        f"SUMO {su[0]['version']} libsumo, T-junction, density {d} "
                        f"({statistics.median(veh):.1f} vehicles)",
                        spread(sps),
                        "traffic step, 0.2 s (IDM)",
                        f"{fmt_sig(w)} (world, one core)",
                        f"**{w / statistics.median(sps):,.0f}×**",
                    ]
                )
        inst = pe.get("install", {})
        v["peers_install"] = ", ".join(f"{k}: {s}" for k, s in inst.items())
    v["peers_table"] = (
        md_table(
            [
                "peer",
                "its steps/s",
                "what a step is",
                "junction steps/s (density 0.1 unless said)",
                "junction's lead",
            ],
            peer_rows,
            "lrlrl",
        )
        if peer_rows
        else "_Not measured in this run (`--skip-peers`)._"
    )
    v.setdefault("peers_install", "not installed in this run")
    return v


def page_train(trn: Json | None) -> dict[str, str]:
    """The DQN training run."""
    if trn and "wall_seconds" in trn:
        s = trn["summary"]
        table = md_table(
            ["run", "trials", "transitions", "gradient steps", "wall time", "load before → after"],
            [
                [
                    "Net B (`--reward braking`)",
                    fmt_int(trn["episodes"]),
                    fmt_int(float(s.get("transitions", s.get("env_steps", 0)) or 0)),
                    fmt_int(float(s.get("gradient_steps", s.get("updates", 0)) or 0)),
                    f"**{trn['wall_seconds']:.0f} s**",
                    " ".join(map(str, trn["load_before"]))
                    + " → "
                    + " ".join(map(str, trn["load_after"])),
                ]
            ],
            "lrrrrl",
        )
    else:
        table = "_Not run in this run_ (" + (trn or {}).get("skipped", "skipped") + ")."
    return {"train_table": table}


def page_profile(pr: Json | None) -> dict[str, str]:
    """The callgrind profile of the env step."""
    v: dict[str, str] = {}
    if pr and "whole" in pr:
        n = pr["steps"]
        whole, step = pr["whole"], pr["step"]
        inc = whole.get("inclusive", {})
        reset_ir = inc.get("junction::env::Env::next_episode", 0)
        v["profile_summary"] = (
            f"{fmt_int(n)} env steps at density 0.1 (restarts included, as in the tables): "
            f"{fmt_int(whole['total_ir'] / n)} instructions per step in all; "
            f"`Env::step` {fmt_int(inc.get('junction::env::Env::step', 0) / n)} per step, "
            f"`Env::next_episode` (the restarts: warm-up of a fresh road, wait for the first "
            f"offered go) {fmt_int(reset_ir / n)} per step "
            f"({100 * reset_ir / max(whole['total_ir'], 1):.0f} %)."
        )

        def top_table(part: Json) -> str:
            rows = [
                [f"`{fn[:110]}`", fmt_int(ir / n), f"{100 * ir / max(part['total_ir'], 1):.1f} %"]
                for fn, ir in part["top"]
            ]
            return md_table(
                [
                    "function (exclusive: its own instructions, inlined code included)",
                    "Ir per step",
                    "share",
                ],
                rows,
            )

        v["profile_whole_table"] = top_table(whole)
        v["profile_step_table"] = top_table(step)
        v["profile_step_total"] = fmt_int(step["total_ir"] / n)
    else:
        msg = (pr or {}).get("error", "skipped")
        v["profile_summary"] = f"_Not profiled in this run ({msg})._"
        v["profile_whole_table"] = v["profile_step_table"] = ""
        v["profile_step_total"] = "–"
    return v


def page_goals(
    ip: Json,
    tr: Json | None,
    mem: list[Json] | None,
    trn: Json | None,
    nproc: int,
    fresh: Json | None,
    sumo: Json | None,
) -> str:
    """The goals table: each goal met, not met, or not judged, with its figure."""
    goals = []

    def goal(name: str, ok: bool | None, figure: str) -> None:
        mark = "–" if ok is None else ("**met**" if ok else "**not met**")
        goals.append([name, mark, figure])

    if ip:
        e01 = row_values(ip["env-t1"], 0.1, "steps_per_second_excluding_resets")
        with_restarts = spread(row_values(ip["env-t1"], 0.1, "steps_per_second"))
        goal(
            "full env step ≥ 250,000/s per core at density 0.1",
            statistics.median(e01) >= 250_000,
            f"{spread(e01)} steps only; {with_restarts} "
            "with episode restarts (fresh traffic, env.start = placed) included",
        )
    if tr:
        r1 = py_vals(tr, 1, "ratio_to_echo")
        goal(
            "one-env round trip ≤ 1.5× the echo (Python)",
            statistics.median(r1) <= 1.5,
            f"{spread(r1, lambda x: f'{x:.2f}')}× "
            f"({fmt_sig(statistics.median(py_vals(tr, 1, 'median_us')))} µs vs "
            f"{fmt_sig(statistics.median(py_vals(tr, 1, 'echo_median_us')))} µs)",
        )
        rs_step, echo1 = rust_step_and_echo(tr)
        rs_ratio = rs_step / echo1
        goal(
            "one-env round trip ≤ 1.5× the echo (Rust)",
            rs_ratio <= 1.5,
            f"{rs_ratio:.2f}× ({fmt_sig(rs_step)} µs vs {fmt_sig(echo1)} µs)",
        )

        def batch_goals(
            runs: list[Json],
            inproc_runs: list[Json],
            label: str,
            threads: int = nproc,
            absolute: bool = True,
        ) -> None:
            """The 256-env goals of one workload, each repeat against the in-process run
            measured just before it: one request in flight, and two."""
            pairs = [
                (next(r for r in run_["rows"] if r["envs"] == 256), run_, ref)
                for run_, ref in zip(runs, inproc_runs, strict=False)
                if any(r["envs"] == 256 for r in run_["rows"])
            ]
            if not pairs:
                return
            refs = [float(ref["rows"][0]["steps_per_second"]) for _, _, ref in pairs]
            sync = [float(row["env_steps_per_second"]) for row, _, _ in pairs]
            shares = [x / y for x, y in zip(sync, refs, strict=True)]
            on = f"{threads} thread{'s' if threads > 1 else ''}"
            same = f"in-process, 256 envs on {on}, same work, measured just before"
            if absolute:
                goal(
                    f"256-env batch from Python ≥ 200,000 env steps/s{label}",
                    statistics.median(sync) >= 200_000,
                    f"{spread(sync)} env steps/s",
                )
            # With one request in flight the cores idle for the echo's round trip of the reply
            # at every step: the most any server could reach.
            ceilings = [
                (256e6 / ref) / (256e6 / ref + float(row["echo_median_us"]))
                for (row, _, _), ref in zip(pairs, refs, strict=True)
            ]
            echo_us = statistics.median([float(row["echo_median_us"]) for row, _, _ in pairs])
            reply_bytes = statistics.median([float(row["reply_bytes"]) for row, _, _ in pairs])

            def pct(x: float) -> str:
                return f"{100 * x:.1f}"

            goal(
                f"{'… and' if absolute else '256-env batch from Python'} ≥ 80 % of in-process, "
                f"one request in flight{label}",
                statistics.median(shares) >= 0.8,
                f"{spread(shares, pct)} % of {spread(refs)} ({same}); the echo of its "
                f"{fmt_int(reply_bytes)} B reply alone ({fmt_sig(echo_us)} µs) caps this at "
                f"{spread(ceilings, pct)} %",
            )
            piped = [
                (float(run_["pipelined"]["env_steps_per_second"]), ref)
                for (_, run_, _), ref in zip(pairs, refs, strict=True)
                if run_.get("pipelined")
            ]
            if piped:
                goal(
                    f"… and ≥ 80 % of in-process, two batches in flight{label}",
                    statistics.median([x / y for x, y in piped]) >= 0.8,
                    f"{spread([x / y for x, y in piped], pct)} % "
                    f"({spread([x for x, _ in piped])} env steps/s, actions chosen while the "
                    "other batch steps)",
                )

        batch_goals(tr["python"], tr.get("inprocess_256", []), "")
        batch_goals(
            tr.get("python_continue", []),
            tr.get("inprocess_256_continue", []),
            ", `env.traffic = continue`",
        )
        batch_goals(
            tr.get("python_own_core", []),
            tr.get("inprocess_256_own_core", []),
            f", server `--threads {nproc - 1}`, the client on a core of its own",
            nproc - 1,
            absolute=False,
        )
    if mem:
        big = mem[-1]
        goal(
            f"≤ 200 MB RSS at {big['envs']:,} envs",
            big["rss_kib"] / 1024 <= 200,
            f"{big['rss_kib'] / 1024:.0f} MB ({big['per_env_kib']:.1f} KiB per env)",
        )
    if trn and "wall_seconds" in trn:
        full = trn["episodes"] >= 20_000
        goal(
            "20,000-episode DQN training ≤ 10 minutes",
            (trn["wall_seconds"] <= 600) if full else None,
            f"{trn['wall_seconds']:.0f} s for {trn['episodes']:,} episodes"
            + ("" if full else " (smoke run, not judged)"),
        )
    else:
        goal(
            "20,000-episode DQN training ≤ 10 minutes",
            None,
            "not run (" + (trn or {}).get("skipped", "skipped") + ")",
        )
    # The fresh-traffic goals (bench/fresh_goals.py); the Python 256-env one is above.
    goals += fresh_goals.goal_rows(fresh, sumo, [])
    return md_table(["goal", "", "figure (median, range over repeats)"], goals, "lll")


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

    def section(name: str, f: Callable[[], Any]) -> None:
        t = time.perf_counter()
        start = loadavg()
        try:
            res[name] = f()
        except Exception as e:  # a failed section is reported, the rest still runs
            log(f"{name} FAILED: {e}")
            res[name] = {"error": str(e)[:2000]}
        res["load"][name] = {"start": start, "end": loadavg(), "seconds": time.perf_counter() - t}

    section("inprocess", lambda: inprocess(args, nproc))
    section("fresh", lambda: fresh_goals.measure(args.seconds, args.repeats, JUNCTION))
    section("transport", lambda: transport(args, nproc))
    section("memory", memory)
    if args.skip_peers:
        res["peers"] = None
    else:
        section("peers", lambda: peers(args))
    if args.skip_profile:
        res["profile"] = {"error": "--skip-profile"}
    else:
        section("profile", lambda: profile(args))
    section("sb3", lambda: sb3_bench.measure(args.seconds))  # bench/sb3.py
    if args.skip_train:
        res["train"] = {"skipped": "--skip-train"}
    else:
        section("train", lambda: train(args))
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
