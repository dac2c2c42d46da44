"""The suite's measurements (bench/suite.py): each returns the JSON of its section of
bench/results/latest.json.

  in-process   `junction bench` per stage, thread count, traffic mode and by vehicles
  ZeroMQ       bench/transport.py and clients/rust/examples/bench.rs, each beside an echo
  peers        bench/peers/ in .venv-peers (installed here once): highway-env, EnvPool, SUMO,
               MetaDrive
  memory       RSS of `junction serve` by envs made
  training     `junction-baselines train`
  learner      per-net cost of a gradient step: today's per-net trainer beside populations of
               P = 1, 12, 48 (baselines/examples/learner_bench.rs), in one run
  profile      callgrind of the env step, summarised with callgrind_annotate
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import zmq
from harness import (
    BASELINES,
    BATCHES,
    BENCH,
    DENSITIES,
    JUNCTION,
    LIBTORCH,
    MEMORY_ENVS,
    OUT,
    PEERS_PY,
    PEERS_VENV,
    ROOT,
    RUST_BENCH,
    RUST_ECHO,
    STAGES,
    Json,
    last_json,
    loadavg,
    log,
    run,
    run_json,
)

from junction_gym.server import free_tcp_port as free_port


def peers_venv() -> Json:
    """Creates .venv-peers and installs the peers once (a stamp keyed by the requirements)."""
    reqs = (BENCH / "peers" / "requirements.txt").read_text()
    stamp = PEERS_VENV / ".stamp"
    status: Json = {}
    if stamp.exists() and stamp.read_text() == reqs:
        log("peers: .venv-peers is current")
        return json.loads((PEERS_VENV / ".install.json").read_text())  # type: ignore[no-any-return]
    if not PEERS_PY.exists():
        log("peers: creating .venv-peers")
        base = getattr(sys, "_base_executable", sys.executable)
        run([base, "-m", "venv", PEERS_VENV])
        run([PEERS_PY, "-m", "pip", "install", "-q", "--upgrade", "pip"], timeout=600)
    pip = [PEERS_PY, "-m", "pip", "install", "-q", "--progress-bar", "off"]
    for line in reqs.splitlines():
        spec = line.split("#", 1)[0].strip()
        if not spec:
            continue
        name = re.split(r"[=<>~ ]", spec, maxsplit=1)[0]
        log(f"peers: pip install {spec}")
        done = run([*pip, spec], timeout=1200, check=False)
        if done.returncode != 0 and spec != name:
            log(f"peers: {spec} did not install; trying the newest {name}")
            done = run([*pip, name], timeout=1200, check=False)
        status[name] = (
            "installed"
            if done.returncode == 0
            else "did not install: " + (done.stderr.strip().splitlines() or ["?"])[-1][:300]
        )
    (PEERS_VENV / ".install.json").write_text(json.dumps(status))
    stamp.write_text(reqs)
    return status


def inprocess(args: argparse.Namespace, nproc: int) -> Json:
    res: Json = {}
    dens = ",".join(str(d) for d in DENSITIES)
    for stage in STAGES:
        for threads in sorted({1, nproc}):
            key = f"{stage}-t{threads}"
            res[key] = []
            for r in range(args.repeats):
                log(f"in-process: --stage {stage} --threads {threads} (repeat {r + 1})")
                cmd = [JUNCTION, "bench", "--stage", stage, "--densities", dens]
                cmd += ["--seconds", str(args.seconds), "--threads", str(threads), "--json"]
                res[key].append(run_json(cmd))
    res["env-continue-t1"] = []
    for r in range(args.repeats):
        log(f"in-process: --stage env --set env.traffic=continue (repeat {r + 1})")
        cmd = [JUNCTION, "bench", "--stage", "env", "--densities", dens, "--seconds"]
        cmd += [str(args.seconds), "--set", "env.traffic=continue", "--json"]
        res["env-continue-t1"].append(run_json(cmd))
    for stage in STAGES:
        log(f"in-process: --stage {stage} --by-vehicles")
        cmd = [JUNCTION, "bench", "--stage", stage, "--densities", dens, "--seconds"]
        cmd += [str(args.seconds), "--by-vehicles", "--json"]
        res[f"{stage}-by-vehicles"] = run_json(cmd)
    return res


def rust_echo(sizes: list[int], count: int) -> Json:
    port = free_port()
    echo = subprocess.Popen(
        [str(JUNCTION), "echo", "--endpoint", f"tcp://127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
    )
    try:
        out = run_json(
            [RUST_ECHO, f"tcp://127.0.0.1:{port}", ",".join(map(str, sizes)), str(count)],
            timeout=600,
        )
    finally:
        echo.terminate()
        echo.wait(timeout=10)
    return out


def inprocess_256(args: argparse.Namespace, nproc: int, continue_traffic: bool) -> Json:
    """The server's work for bench/transport.py's 256-env batch, in-process on `nproc` cores."""
    what = " continue" if continue_traffic else ""
    log(f"in-process: --stage env --envs 256 --threads {nproc}{what}")
    cmd = [JUNCTION, "bench", "--stage", "env", "--densities", "0.1", "--envs", "256"]
    cmd += ["--threads", str(nproc), "--seconds", str(args.seconds), "--json"]
    return run_json(cmd + (["--set", "env.traffic=continue"] if continue_traffic else []))


def transport(args: argparse.Namespace, nproc: int) -> Json:
    batches = ",".join(map(str, BATCHES))
    res: Json = {"python": [], "python_continue": [], "rust": [], "rust_echo": []}
    # The in-process reference of each Python batch run is measured right before it, so that
    # the machine's drift over the minutes of a run cannot pass for a ratio.
    res["inprocess_256"], res["inprocess_256_continue"] = [], []
    for r in range(args.repeats):
        res["inprocess_256_continue"].append(inprocess_256(args, nproc, True))
        log(f"ZeroMQ: bench/transport.py (Python), 256 envs, continue (repeat {r + 1})")
        res["python_continue"].append(
            run_json(
                [sys.executable, BENCH / "transport.py", "--seconds", str(args.seconds)]
                + ["--envs", "256", "--set", "env.fast_forward=false"]
                + ["--set", "env.traffic=continue", "--pipelined", "256", "--json"],
                timeout=900,
            )
        )
        res["inprocess_256"].append(inprocess_256(args, nproc, False))
        log(f"ZeroMQ: bench/transport.py (Python), envs {batches} (repeat {r + 1})")
        py = run_json(
            [sys.executable, BENCH / "transport.py", "--seconds", str(args.seconds), "--envs"]
            + [batches, "--set", "env.fast_forward=false", "--pipelined", "256", "--json"],
            timeout=900,
        )
        res["python"].append(py)
        log(f"ZeroMQ: clients/rust/examples/bench.rs (Rust) (repeat {r + 1})")
        rs = run_json(
            [RUST_BENCH, "--seconds", str(args.seconds), "--envs", batches]
            + ["--latency-steps", str(args.latency_steps)],
            timeout=900,
        )
        res["rust"].append(rs)
        if nproc > 1:
            # The server on all cores but one, so that the client has a core of its own.
            res.setdefault("inprocess_256_own_core", []).append(
                inprocess_256(args, nproc - 1, False)
            )
            log(f"ZeroMQ: bench/transport.py, server --threads {nproc - 1} (repeat {r + 1})")
            res.setdefault("python_own_core", []).append(
                run_json(
                    [sys.executable, BENCH / "transport.py", "--seconds", str(args.seconds)]
                    + ["--envs", "256", "--set", "env.fast_forward=false", "--pipelined", "256"]
                    + ["--threads", str(nproc - 1), "--json"],
                    timeout=900,
                )
            )
        sizes = [int(row["reply_bytes"]) for row in py["rows"]]
        log(f"ZeroMQ: echo from Rust (examples/echo.rs), sizes {sizes} (repeat {r + 1})")
        res["rust_echo"].append(rust_echo(sizes, args.latency_steps))
    return res


def peers(args: argparse.Namespace) -> Json:
    res: Json = {"install": peers_venv()}
    res["junction"] = junction_reference(args)
    env = {"PATH": f"{PEERS_VENV / 'bin'}:{os.environ.get('PATH', '')}"}
    for impl in ("highway-env", "envpool"):
        res[impl] = []
        if not res["install"].get(impl, "").startswith("installed"):
            res[impl] = {"error": res["install"].get(impl, "not installed")}
            continue
        for r in range(args.repeats):
            log(f"peers: {impl} (repeat {r + 1})")
            done = run(
                [PEERS_PY, BENCH / "peers" / "highway.py", "--impl", impl, "--json"]
                + ["--seconds", str(max(args.seconds, 2.0))],
                env=env,
                check=False,
                timeout=600,
            )
            if done.returncode != 0:
                res[impl] = {"error": (done.stderr.strip().splitlines() or ["?"])[-1][:300]}
                break
            res[impl].append(last_json(done.stdout))
    res["sumo"] = sumo(args, env, res["install"])
    res["metadrive"] = metadrive(args, env, res["install"])
    return res


def junction_reference(args: argparse.Namespace) -> Json:
    """junction's own figures for the peers' ratios, measured in the peers' run (so that a rerun
    of this section alone, `bench/suite.py --only peers`, compares like with like): env steps
    at density 0.1 and world steps at the SUMO densities, one core, as in the in-process
    section."""
    if not JUNCTION.exists():
        return {"error": f"{JUNCTION.relative_to(ROOT)} is not built"}
    res: Json = {"env-t1": [], "world-t1": []}
    for r in range(args.repeats):
        log(f"peers: junction's reference, env and world stages, one core (repeat {r + 1})")
        for stage, dens in (("env", [0.1]), ("world", DENSITIES)):
            cmd = [JUNCTION, "bench", "--stage", stage, "--densities", ",".join(map(str, dens))]
            cmd += ["--seconds", str(args.seconds), "--threads", "1", "--json"]
            res[f"{stage}-t1"].append(run_json(cmd))
    return res


def sumo(args: argparse.Namespace, env: dict[str, str], install: Json) -> Json | list[Json]:
    """SUMO (libsumo) on the T-junction (bench/peers/sumo_tjunction.py), every density."""
    if not install.get("libsumo", "").startswith("installed"):
        return {"error": install.get("libsumo", "not installed")}
    runs = []
    for r in range(args.repeats):
        log(f"peers: SUMO libsumo T-junction (repeat {r + 1})")
        done = run(
            [PEERS_PY, BENCH / "peers" / "sumo_tjunction.py", "--json", "--densities"]
            + [",".join(map(str, DENSITIES)), "--seconds", str(args.seconds)],
            env=env,
            check=False,
            timeout=600,
        )
        if done.returncode != 0:
            return {"error": (done.stderr.strip().splitlines() or ["?"])[-1][:300]}
        runs.append(last_json(done.stdout))
    return runs


def metadrive(args: argparse.Namespace, env: dict[str, str], install: Json) -> Json | list[Json]:
    """MetaDrive's SafeMetaDriveEnv (bench/peers/metadrive_safe.py), each repeat in a process of
    its own (its engine is a per-process singleton)."""
    if not install.get("metadrive-simulator", "").startswith("installed"):
        return {"error": install.get("metadrive-simulator", "not installed")}
    runs = []
    for r in range(args.repeats):
        log(f"peers: MetaDrive SafeMetaDriveEnv (repeat {r + 1})")
        done = run(
            [PEERS_PY, BENCH / "peers" / "metadrive_safe.py", "--json"]
            + ["--seconds", str(max(args.seconds, 2.0))],
            env=env,
            check=False,
            timeout=600,
        )
        if done.returncode != 0:
            return {"error": (done.stderr.strip().splitlines() or ["?"])[-1][:300]}
        runs.append(last_json(done.stdout))
    return runs


def rss_kib(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0])
    return out


def call(sock: zmq.Socket[bytes], msg: Json, timeout_ms: int = 120_000) -> Json:
    sock.send(msgpack.packb(msg, use_bin_type=True))
    if not sock.poll(timeout_ms):
        raise TimeoutError(f"no reply to {msg['cmd']}")
    reply: Json = msgpack.unpackb(sock.recv(), raw=False)
    if reply.get("ok") is False:
        raise RuntimeError(f"{msg['cmd']}: {reply}")
    return reply


def memory() -> list[Json]:
    rows = []
    for n in MEMORY_ENVS:
        log(f"memory: junction serve, {n} envs")
        port = free_port()
        endpoint = f"tcp://127.0.0.1:{port}"
        serve = subprocess.Popen(
            [str(JUNCTION), "serve", "--endpoint", endpoint, "--threads", "1", "--log-level"]
            + ["warn", "--max-envs-per-handle", str(max(MEMORY_ENVS))]
            # 10,000 episode starts are over the default bound on one request's work (envs x
            # an episode start's worst-case world steps, docs/protocol.md §9).
            + ["--max-request-cost", str(10**10)],
            stdout=subprocess.DEVNULL,
        )
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(endpoint)

        try:
            for _ in range(100):
                sock.send(msgpack.packb({"cmd": "hello"}, use_bin_type=True))
                if sock.poll(200):
                    sock.recv()
                    break
            while sock.poll(300):
                sock.recv()
            idle = rss_kib(serve.pid)
            made = call(
                sock, {"cmd": "make", "scenario": "t-junction-left", "num_envs": n, "seed": 1}
            )
            after_make = rss_kib(serve.pid)
            handle = made["handle"]
            call(sock, {"cmd": "reset", "handle": handle})
            actions = bytes(4 * n * len(made.get("agents", [0])))
            for _ in range(10):
                call(sock, {"cmd": "step", "handle": handle, "actions": actions})
            stepped = rss_kib(serve.pid)
            rows.append(
                {
                    "envs": n,
                    "idle_rss_kib": idle["VmRSS"],
                    "made_rss_kib": after_make["VmRSS"],
                    "rss_kib": stepped["VmRSS"],
                    "hwm_kib": stepped["VmHWM"],
                    "per_env_kib": (stepped["VmRSS"] - idle["VmRSS"]) / n,
                }
            )
        finally:
            sock.close()
            serve.terminate()
            serve.wait(timeout=10)
    return rows


def train(args: argparse.Namespace) -> Json:
    episodes = args.train_episodes
    if not BASELINES.exists():
        log("training: building junction-baselines (libtorch)")
        run(
            ["cargo", "build", "--release", "-p", "junction-baselines"],
            env={"LIBTORCH": os.environ.get("LIBTORCH", str(LIBTORCH))},
            timeout=3600,
        )
    out = OUT / "train"
    shutil.rmtree(out, ignore_errors=True)
    log(f"training: junction-baselines train --reward braking --episodes {episodes}")
    before = loadavg()
    t = time.perf_counter()
    summary = run_json(
        [BASELINES, "train", "--reward", "braking", "--episodes", str(episodes), "--out", out]
        + ["--quiet", "--json"],
        timeout=3600,
    )
    return {
        "episodes": episodes,
        "wall_seconds": time.perf_counter() - t,
        "load_before": before,
        "load_after": loadavg(),
        "summary": summary,
    }


LEARNER_BENCH = ROOT / "target" / "release" / "examples" / "learner_bench"


def learner(args: argparse.Namespace) -> Json:
    """Per-net amortised cost of a Double-DQN gradient step: today's `Agent` beside a population
    of P nets (one batched step), one core, thread CPU time with wall time beside it. Each
    measurement is repeated and the lowest kept (other builds share the machine)."""
    steps = 100 if args.quick else 400
    log("learner: building baselines/examples/learner_bench (libtorch)")
    run(
        ["cargo", "build", "--release", "-p", "junction-baselines", "--example", "learner_bench"],
        env={"LIBTORCH": os.environ.get("LIBTORCH", str(LIBTORCH))},
        timeout=3600,
    )
    env = {"LD_LIBRARY_PATH": str(Path(os.environ.get("LIBTORCH", str(LIBTORCH))) / "lib")}
    runs = []
    for _ in range(1 if args.quick else 3):
        before = loadavg()
        r = run_json(
            [LEARNER_BENCH, "--steps", str(steps), "--sizes", "1,12,48"], env=env, timeout=1800
        )
        r["load_before"], r["load_after"] = before, loadavg()
        runs.append(r)
    best = min(runs, key=lambda r: r["populations"][1]["per_net_step_ms"])
    return {"runs": runs, "best": best}


def callgrind_top(path: Path, limit: int) -> tuple[int, list[tuple[str, int]]]:
    """Total Ir and the functions with the most exclusive Ir (inlined lines merged by function)."""
    out = run(["callgrind_annotate", "--auto=no", "--threshold=100", path]).stdout
    total = 0
    per_fn: dict[str, int] = {}
    pat = re.compile(r"^\s*([\d,]+) \(\s*[\d.]+%\)\s+(.*)$")
    for line in out.splitlines():
        m = pat.match(line)
        if not m:
            continue
        ir = int(m.group(1).replace(",", ""))
        rest = m.group(2)
        if rest.startswith("PROGRAM TOTALS"):
            total = ir
            continue
        rest = re.sub(r" \[[^\]]*\]$", "", rest)
        fn = rest.split(":", 1)[1] if re.match(r"^[^:]*:[^:]", rest) else rest
        per_fn[fn] = per_fn.get(fn, 0) + ir
    top = sorted(per_fn.items(), key=lambda kv: -kv[1])[:limit]
    return total, [(short_name(fn), ir) for fn, ir in top]


def short_name(fn: str) -> str:
    """A readable function name: nalgebra's operator impls collapsed, generics dropped."""
    if fn.startswith("nalgebra::") and "::arith::" in fn:
        op = fn.rsplit("::", 1)[-1]
        return f"nalgebra::{op} (matrix arithmetic)"
    return fn if len(fn) <= 90 else fn[:87] + "…"


def callgrind_inclusive(path: Path, names: list[str]) -> dict[str, int]:
    out = run(
        ["callgrind_annotate", "--auto=no", "--inclusive=yes", "--threshold=100", path]
    ).stdout
    found: dict[str, int] = {}
    for line in out.splitlines():
        m = re.match(r"^\s*([\d,]+) \(\s*[\d.]+%\)\s+(.*)$", line)
        if not m:
            continue
        ir = int(m.group(1).replace(",", ""))
        for name in names:
            # The function's own entry ends with "[object]"; inlined copies do not.
            if re.search(rf":{re.escape(name)} \[", m.group(2)):
                found[name] = max(found.get(name, 0), ir)
    return found


def profile(args: argparse.Namespace) -> Json:
    if not shutil.which("valgrind") or not shutil.which("callgrind_annotate"):
        return {"error": "valgrind is not installed (apt-get install valgrind)"}
    steps = args.profile_steps
    OUT.mkdir(parents=True, exist_ok=True)
    res: Json = {"steps": steps}
    base = [JUNCTION, "bench", "--stage", "env", "--densities", "0.1", "--steps", str(steps)]
    for key, extra in (
        ("whole", []),
        ("step", ["--toggle-collect=junction::env::Env::step"]),
    ):
        path = OUT / f"callgrind.{key}.out"
        log(f"profile: valgrind --tool=callgrind ({key}), {steps} env steps at density 0.1")
        run(
            [
                "valgrind",
                "--tool=callgrind",
                f"--callgrind-out-file={path}",
                *extra,
                *base,
                "--json",
            ],
            timeout=1800,
        )
        total, top = callgrind_top(path, 15)
        res[key] = {"file": str(path.relative_to(ROOT)), "total_ir": total, "top": top}
        if key == "whole":
            res[key]["inclusive"] = callgrind_inclusive(
                path,
                ["junction::env::Env::step", "junction::env::Env::next_episode"],
            )
    return res


if __name__ == "__main__":
    # One section alone: `python bench/measure.py learner [--quick]` prints its JSON.
    ap = argparse.ArgumentParser()
    ap.add_argument("section", choices=["learner"])
    ap.add_argument("--quick", action="store_true")
    print(json.dumps(learner(ap.parse_args()), indent=1))
