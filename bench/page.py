"""docs/benchmarks.md from one run's raw results: `render` fills bench/benchmarks.template.md,
each `page_*` function one part of it (the goals table is bench/goals.py, the SB3 section
bench/sb3.py).
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import string

import sb3 as sb3_bench
from figures import fmt_int, fmt_sig, md_table, py_vals, row_values, spread
from goals import page_goals
from harness import BATCHES, BENCH, DENSITIES, STAGES, Json


def render(res: Json, args: argparse.Namespace) -> str:
    """docs/benchmarks.md from one run's results: each section fills its template variables."""
    full = res
    res, v = with_reruns(res)
    ip = res.get("inprocess", {})
    tr = res.get("transport")
    mem = res.get("memory")
    trn = res.get("train")
    nproc = res["machine"]["nproc"]
    v |= page_header(res, args)
    if ip:
        v |= page_inprocess(ip, nproc)
    if tr:
        v |= page_transport(tr)
    if mem:
        v |= page_memory(mem)
    rerun = full.get("reruns", {}).get("peers")
    if rerun and isinstance(rerun["result"], dict) and "error" in rerun["result"]:
        rerun = None  # a failed rerun: the page shows the full run's peers (with_reruns says so)
    v |= page_peers(res.get("peers"), ip, full["machine"]["date"], rerun)
    v |= page_train(trn)
    v |= page_learner(res.get("learner"))
    v |= page_profile(res.get("profile"))
    # The SUMO goal compares with the fresh-traffic figures of the same run: the full run's SUMO.
    sumo = (full.get("peers") or {}).get("sumo")
    v["goals_table"] = page_goals(ip, tr, mem, trn, nproc, res.get("fresh"), sumo)
    v["sb3_section"] = sb3_bench.markdown(res.get("sb3"))
    v["ci_table"] = page_ci(load_ci_records())

    text = (BENCH / "benchmarks.template.md").read_text()
    for key in re.findall(r"\$([a-z_]+)", text):
        v.setdefault(key, "_Not measured in this run._")
    return string.Template(text).substitute(v)


def with_reruns(res: Json) -> tuple[Json, dict[str, str]]:
    """The results with each section rerun alone (`bench/suite.py --only`) in place of the full
    run's, and the header's note of them: when, at what load, and that ratios between a rerun
    section and the rest compare two runs."""
    reruns = res.get("reruns", {})
    out = dict(res)
    notes = []
    for name, r in reruns.items():
        m, load = r["machine"], r["load"]
        when = (
            f"`{name}` rerun alone on {m['date']} (commit {m['git']}"
            + (" with local changes" if m["git_dirty"] else "")
            + f", `{r['command']}`), load average {' '.join(map(str, load['start']))} → "
            f"{' '.join(map(str, load['end']))}, {100 * r['busy_at_start']:.0f} % of the cores "
            "busy at its start"
        )
        result = r["result"]
        if isinstance(result, dict) and "error" in result:
            notes.append(f"{when}: it failed ({result['error'][:300]}), so the full run's is shown")
            continue
        out[name] = result
        notes.append(when)
    text = ""
    if notes:
        text = (
            "Sections measured apart from the run above, shown in its place: "
            + "; ".join(notes)
            + ". Their figures and the run's come from different times and loads."
        )
    return out, {"reruns_note": text}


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


# Simulated seconds of one junction env step with `env.fast_forward = false`, as measured.
JUNCTION_STEP_S = 0.2


def page_peers(pe: Json | None, ip: Json, run_date: str, rerun: Json | None) -> dict[str, str]:
    """The peers beside junction's in-process figures (of the full run, on `run_date`); `rerun`
    is the peers section's entry in `reruns` when it was measured apart from the full run
    (`bench/suite.py --only peers`)."""
    v: dict[str, str] = {}
    peer_rows = []
    # junction's figures from the peers' own run when it has them (older results do not).
    own = (pe or {}).get("junction")
    same_run = isinstance(own, dict) and "error" not in own
    ip = own if same_run else ip
    env1 = statistics.median(row_values(ip["env-t1"], 0.1, "steps_per_second")) if ip else 0.0

    def lead(med: float, sim: float) -> str:
        per_sim = env1 * JUNCTION_STEP_S / (med * sim)
        return f"**{env1 / med:,.0f}×** per step, {per_sim:,.0f}× per simulated second"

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
            subs = runs[0]["simulation_frequency"]
            peer_rows.append(
                [
                    f"{title} {runs[0]['version']}",
                    spread(sps),
                    f"full env step ({sim:g} s simulated, {subs} sub-steps)",
                    f"{fmt_sig(env1)} (env, one core)",
                    lead(statistics.median(sps), sim),
                ]
            )
        md = pe.get("metadrive")
        title = "MetaDrive `SafeMetaDriveEnv` (Python + Bullet)"
        if isinstance(md, list) and md:
            sps = [float(r["steps_per_second"]) for r in md]
            r0 = md[0]
            sim = float(r0["simulated_seconds_per_step"])
            peer_rows.append(
                [
                    f"{title} {r0['version']}",
                    spread(sps),
                    f"full env step ({sim:g} s simulated, {r0['decision_repeat']} physics "
                    f"sub-steps of {r0['physics_world_step_size']:g} s), with a cost",
                    f"{fmt_sig(env1)} (env, one core)",
                    lead(statistics.median(sps), sim),
                ]
            )
        elif md is not None:
            err = md.get("error", "not run") if isinstance(md, dict) else "not run"
            peer_rows.append([title, "–", "full env step", "–", f"not measured: {err}"])
        v["metadrive_note"] = metadrive_note(md)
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
    ours = (
        "junction's column was measured in the same run, at the start of the section "
        "(`junction bench --stage env|world --threads 1`, as in the in-process tables)"
        if same_run
        else f"junction's column is the in-process section's ({run_date}"
        + (f"; the section's own reference was not measured: {own['error']})" if own else ")")
    )
    if rerun is None:
        v["peers_run"] = f"Measured in the run above; {ours}."
    else:
        load = rerun["load"]
        busy = rerun["busy_at_start"] > 0.15 or load["start"][0] > 0.5
        v["peers_run"] = (
            f"**These peers were measured apart from the rest of the page** "
            f"(`{rerun['command']}` on {rerun['machine']['date']}, commit "
            f"{rerun['machine']['git']}), all of them in that one run; {ours}. The load average "
            f"went from {' '.join(map(str, load['start']))} to {' '.join(map(str, load['end']))}"
            f" during it, {100 * rerun['busy_at_start']:.0f} % of the cores busy at its start: "
            + (
                "the machine was shared with other work, so these figures are noisy (lower "
                "bounds, each program slowed by its own share of the load)"
                + ("." if same_run else ", and the ratios mix two loads.")
                if busy
                else "the machine was otherwise idle."
            )
        )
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
    v.setdefault("metadrive_note", metadrive_note(None))
    return v


def ends(c: Json) -> str:
    """Which of MetaDrive's cost events end its episode (its `*_done` flags)."""
    events = [
        ("a crash into a vehicle", "crash_vehicle_done"),
        ("a crash into an object", "crash_object_done"),
        ("leaving the road", "out_of_road_done"),
    ]
    yes = " or ".join(e for e, k in events if c[k])
    no = " or ".join(e for e, k in events if not c[k])
    if not yes:
        return "no cost event ends its episode"
    return f"{yes} ends its episode" + (f"; {no} does not" if no else "")


def metadrive_note(md: Json | list[Json] | None) -> str:
    """What a MetaDrive step is and what its cost is, from the run's own record of its config."""
    head = (
        "- **MetaDrive** `SafeMetaDriveEnv` (`metadrive-simulator`, "
        "`bench/peers/metadrive_safe.py`) is the nearest peer with a cost channel: "
    )
    if not isinstance(md, list) or not md:
        err = md.get("error", "not run") if isinstance(md, dict) else "not run in this run"
        return head + f"not measured ({err})."
    r = md[0]
    w = r["cost_weights"]
    c = r["config"]
    lid = r["lidar"]
    excl = spread([float(x["steps_per_second_excluding_resets"]) for x in md])
    cost = statistics.median([float(x["cost_per_step"]) for x in md])
    assets = (
        ""
        if r["assets"] == "installed"
        else " Its wheel carries no assets (textures, 3-D models): its engine downloads them "
        "from the project's release page at its first start, from a host other than the package "
        "index, which the bench machine cannot reach. Headless with the flat default terrain "
        "nothing reads them, so the script skips that download (a model or texture that was "
        "needed would fail to load, and the run with it)."
    )
    episodes = sum(int(x["episodes"]) for x in md)
    steps = sum(int(x["steps"]) for x in md)
    return (
        head + f'every step\'s `info["cost"]` is {w["out_of_road_cost"]:g} when the ego is out of '
        f"the road, else {w['crash_vehicle_cost']:g} when it touches a vehicle, else "
        f"{w['crash_object_cost']:g} when it touches an object (one indicator per step, like "
        f"junction's default `cost.indicator = true`); {ends(c)}. Its default configuration, as "
        "here: headless "
        f"(`use_render = {c['use_render']}`), {c['num_scenarios']} generated maps, traffic "
        f"density {c['traffic_density']}, accident probability {c['accident_prob']}. One step "
        f"is `decision_repeat` = {r['decision_repeat']} physics sub-steps of "
        f"`physics_world_step_size` = {r['physics_world_step_size']:g} s, "
        f"{r['simulated_seconds_per_step']:g} s simulated against junction's "
        f"{JUNCTION_STEP_S:g} s (the last column gives both ratios): at each sub-step the "
        "traffic's policies and one Bullet rigid-body step, then a lidar of "
        f"{lid['num_lasers']} rays out to {lid['distance']} m for the ego's observation of "
        f"{r['observation_shape'][0]} floats. Uniformly random actions (steering, throttle) "
        "from its Box action space; resets (a map generated at a scenario's first use) are "
        f"counted as time, as for the other peers: {episodes} episodes ended in the "
        f"{fmt_int(steps)} timed steps of all repeats (it has no step limit by default), and "
        f"steps only it made {excl} steps/s. The random policy's cost was {cost:.3f} per step. "
        "It has no sensing noise, trackers or shield." + assets
    )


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


def page_learner(lr: Json | None) -> dict[str, str]:
    """Per-net gradient-step cost: today's per-net trainer beside populations, one run."""
    if not lr or "best" not in lr:
        why = (lr or {}).get("skipped", "skipped")
        return {"learner_table": f"_Not run in this run_ ({why})."}
    b = lr["best"]
    rows = [
        [
            "today's per-net trainer (`Agent::learn`)",
            "1",
            f"{b['agent_step_ms']:.2f} ms",
            f"{b['agent_step_wall_ms']:.2f} ms",
            "1.0×",
        ]
    ]
    for p in b["populations"]:
        rows.append(
            [
                f"population, P = {p['population']}",
                str(p["population"]),
                f"**{p['per_net_step_ms']:.2f} ms**",
                f"{p['population_step_wall_ms'] / p['population']:.2f} ms",
                f"{p['speedup_vs_agent']:.1f}×",
            ]
        )
    table = md_table(
        ["learner", "nets", "CPU per net-step", "wall per net-step", "vs today"], rows, "lrrrr"
    )
    load = " ".join(map(str, b["load_before"])) + " → " + " ".join(map(str, b["load_after"]))
    return {"learner_table": table + f"\n\nLoad average before → after: {load}."}


def load_ci_records() -> list[Json]:
    """scripts/ci_time.py's records of CI from nothing (bench/results/ci.json), oldest first."""
    path = BENCH / "results" / "ci.json"
    return json.loads(path.read_text()) if path.exists() else []


def page_ci(records: list[Json]) -> str:
    """One row per timed CI run (a clean clone, then `bash .ci/run`), wall and CPU time."""
    if not records:
        return "_Not measured yet_ (`python3 scripts/ci_time.py --label NAME`)."

    def load(r: Json) -> str:
        def three(xs: list[float]) -> str:
            return " ".join(f"{x:.2f}" for x in xs)

        return three(r["load"]["start"]) + " → " + three(r["load"]["end"])

    def pytest_summary(r: Json) -> str:
        """pytest's last line ("378 passed in 146.84s"), without the time."""
        for line in reversed(r.get("log_tail", [])):
            if " passed" in line or " failed" in line:
                return line.strip("= ").split(" in ")[0]
        return "—"

    rows = [
        [
            r["label"],
            f"`{r['commit']}`",
            r["date"],
            "passed" if r["exit"] == 0 else f"**failed** (exit {r['exit']})",
            pytest_summary(r),
            f"**{r['wall_s'] / 60:.1f} min**",
            f"{r['cpu_s'] / 60:.1f} min",
            load(r),
        ]
        for r in records
    ]
    return md_table(
        [
            "run",
            "commit",
            "date",
            "result",
            "pytest",
            "wall",
            "CPU (all processes)",
            "load before → after",
        ],
        rows,
        "lllllrrl",
    )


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
