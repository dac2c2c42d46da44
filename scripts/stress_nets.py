#!/usr/bin/env python3
"""The learned policies under the stress knobs, shield on and off (issue 29, point 4).

    .venv/bin/python scripts/stress_nets.py --sweep out/full10 --density 0.1 --seeds 1,2,3
    .venv/bin/python scripts/stress_nets.py --render-only

Every net of a finished sweep at one density (Net B and each Net M, the training seeds given),
trained in the default scenario, and the two rule-based policies (random inside the shield, the
paper's go-when-safe) play the same evaluation trials (seeds 0 … episodes−1) under each stress
point of scripts/stress_grid.py's grid used here, once inside the shield (`shield.mode = mask`)
and once without it (`off`): `junction-baselines eval --set KNOB=VALUE --set shield.mode=M`. The
records go to bench/results/stress/nets.json (a run already there is not run again); docs/safety.md
§8.2 gets the tables and docs/figures/stress_nets.png the figure. What the shield adds is the
difference between a policy's two rows; what the net learned is its `off` row beside random's.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "bench" / "results" / "stress" / "nets.json"
FIGURE = ROOT / "docs" / "figures" / "stress_nets.png"
SAFETY = ROOT / "docs" / "safety.md"
BEGIN, END = "<!-- stress-nets:begin -->", "<!-- stress-nets:end -->"

sys.path.insert(0, str(ROOT / "scripts"))
from stress_grid import GRID  # noqa: E402

# (knob, value as --set takes it, label): every point of scripts/stress_grid.py's grid.
KNOB_NAMES = {
    "sensing.p_detect": "p_detect",
    "sensing.latency": "latency",
    "traffic.speeders.share": "speeders",
    "traffic.non_yielding": "not yielding",
    "sensing.clutter": "clutter",
    "sensing.occluders": "occluders",
}
POINTS: list[tuple[str, str, str]] = [
    (k, v, "none" if k == "none" else f"{KNOB_NAMES[k]} {lab}") for (k, v, _, lab) in GRID
]
MODES = ["mask", "off"]
BUILTINS = ["random", "go-when-safe"]
NETS = ["net-b", "net-m-1", "net-m-5", "net-m-10"]


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """The exact two-sided interval of a binomial proportion (k events in n trials)."""
    if n == 0:
        return 0.0, 1.0

    def cdf(p: float, upto: int) -> float:  # P[X ≤ upto] for X ~ Bin(n, p)
        if p <= 0.0:
            return 1.0
        if p >= 1.0:
            return 0.0 if upto < n else 1.0
        lp, lq = math.log(p), math.log1p(-p)
        s = 0.0
        for i in range(upto + 1):
            s += math.exp(
                math.lgamma(n + 1)
                - math.lgamma(i + 1)
                - math.lgamma(n - i + 1)
                + i * lp
                + (n - i) * lq
            )
        return min(s, 1.0)

    def solve(f: Any) -> float:  # f decreasing in p: the p with f(p) = target, by bisection
        lo, hi = 0.0, 1.0
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if f(mid):
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    lo = 0.0 if k == 0 else solve(lambda p: 1.0 - cdf(p, k - 1) < alpha / 2)
    hi = 1.0 if k == n else solve(lambda p: cdf(p, k) > alpha / 2)
    return lo, hi


def key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r["policy"], r["seed"], r["density"], r["knob"], r["value"], r["mode"], r["episodes"])


def run(
    binary: Path, sweep: Path, job: tuple[str, int | None, float, str, str, str], episodes: int
) -> dict[str, Any]:
    policy, seed, density, knob, value, mode = job
    if policy in BUILTINS:
        target = policy
        cmd = [str(binary), "eval", "--policy", policy, "--density", str(density)]
    else:
        target = str(sweep / "cells" / f"d{density}-{policy}-s{seed}" / "train")
        cmd = [str(binary), "eval", "--policy", target]
    cmd += ["--episodes", str(episodes), "--seed", "0", "--json", "--set", f"shield.mode={mode}"]
    if knob != "none":
        cmd += ["--set", f"{knob}={value}"]
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr}")
    s = json.loads(out.stdout.strip().splitlines()[-1])
    keep = ["episodes", "successes", "collisions", "timeouts", "mean_min_distance"]
    keep += ["mean_decision_steps", "mean_time_to_go", "mean_cost", "trials_with_cost"]
    shown = cmd[1:]
    if policy not in BUILTINS:
        shown[shown.index(target)] = f"OUT/cells/d{density}-{policy}-s{seed}/train"
    return {
        "policy": policy,
        "seed": seed,
        "density": density,
        "knob": knob,
        "value": value,
        "mode": mode,
        "episodes": episodes,
        "command": " ".join(shown),
        "wall_s": round(time.monotonic() - t0, 2),
        "summary": {k: s.get(k) for k in keep},
    }


def pooled(
    records: list[dict[str, Any]], policy: str, knob: str, value: str, mode: str
) -> dict[str, Any]:
    """A policy's trials at one stress point and mode, pooled over its training seeds."""
    rs = [
        r
        for r in records
        if (r["policy"], r["knob"], r["value"], r["mode"]) == (policy, knob, value, mode)
    ]
    n = sum(r["summary"]["episodes"] for r in rs)
    k = sum(r["summary"]["collisions"] for r in rs)
    t = sum(r["summary"]["timeouts"] for r in rs)
    per_seed = sorted(r["summary"]["collisions"] / r["summary"]["episodes"] for r in rs)
    return {"n": n, "k": k, "timeouts": t, "seeds": len(rs), "per_seed": per_seed}


def policies(records: list[dict[str, Any]]) -> list[str]:
    present = {r["policy"] for r in records}
    return [p for p in [*BUILTINS, *NETS] if p in present]


def table(records: list[dict[str, Any]]) -> str:
    """Collisions per 1,000 trials, pooled over training seeds, with the exact 95 % interval."""
    pols = policies(records)
    seeds = sorted({r["seed"] for r in records if r["seed"] is not None})
    episodes = sorted({r["episodes"] for r in records})
    density = sorted({r["density"] for r in records})
    join = ", ".join
    head = (
        f"Density {join(map(str, density))}; {join(map(str, episodes))} evaluation trials per "
        f"policy, knob and mode (seeds 0 …); nets pooled over training seeds "
        f"{join(map(str, seeds))}. Each cell: collisions per 1,000 trials "
        "[95 % Clopper–Pearson]; timeouts per 1,000 trials in the second table.\n"
    )
    out = [head]
    for what in ("collisions", "timeouts"):
        cols = " | ".join(f"{p} {m}" for p in pols for m in ("shield", "none"))
        out.append(f"| {what} | {cols} |")
        out.append("| --- |" + " --- |" * (2 * len(pols)))
        for knob, value, label in POINTS:
            cells = []
            for p in pols:
                for mode in MODES:
                    g = pooled(records, p, knob, value, mode)
                    if g["n"] == 0:
                        cells.append("—")
                    elif what == "collisions":
                        lo, hi = clopper_pearson(g["k"], g["n"])
                        mark = "**" if mode == "mask" and g["k"] > 0 else ""
                        rate = 1000 * g["k"] / g["n"]
                        cells.append(f"{mark}{rate:.1f}{mark} [{1000 * lo:.1f}, {1000 * hi:.1f}]")
                    else:
                        cells.append(f"{1000 * g['timeouts'] / g['n']:.1f}")
            out.append(f"| {label} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def figure(records: list[dict[str, Any]]) -> Any:
    """One panel per stress point: each policy's collision rate without the shield (light) and
    with it (dark), per 1,000 trials, with the exact 95 % interval."""
    from PIL import Image, ImageDraw, ImageFont

    pols = policies(records)
    font = ImageFont.load_default(size=13)
    small = ImageFont.load_default(size=11)
    pw, ph, left, top = 330, 250, 60, 50
    cols = 4
    rows = math.ceil(len(POINTS) / cols)
    img = Image.new("RGB", (left + cols * pw + 10, top + rows * ph + 40), "white")
    g = ImageDraw.Draw(img)
    g.text(
        (left, 12),
        "Collisions per 1,000 trials under each stress knob: "
        "without the shield (light), inside it (dark)",
        fill="black",
        font=ImageFont.load_default(size=16),
    )
    groups = [pooled(records, p, k, v, m) for p in pols for (k, v, _) in POINTS for m in MODES]
    peak = max([clopper_pearson(gr["k"], gr["n"])[1] for gr in groups if gr["n"]] + [1e-3])
    ymax = 1000 * peak * 1.05
    for i, (knob, value, label) in enumerate(POINTS):
        x0, y0 = left + (i % cols) * pw, top + (i // cols) * ph
        x1, y1 = x0 + pw - 30, y0 + ph - 70
        g.rectangle([x0, y0, x1, y1], outline="black")
        g.text(((x0 + x1) / 2, y0 + 4), label, fill="black", font=font, anchor="ma")
        for t in range(5):
            v = ymax * t / 4
            yy = y1 - (y1 - y0 - 20) * t / 4
            g.line([x0 - 3, yy, x0, yy], fill="black")
            g.text((x0 - 5, yy), f"{v:.0f}", fill="black", font=small, anchor="rm")
        slot = (x1 - x0) / len(pols)
        for j, p in enumerate(pols):
            for m_i, mode in enumerate(MODES):
                gr = pooled(records, p, knob, value, mode)
                if gr["n"] == 0:
                    continue
                lo, hi = clopper_pearson(gr["k"], gr["n"])
                rate = gr["k"] / gr["n"]
                bx = x0 + j * slot + 6 + m_i * (slot - 12) / 2
                bw = (slot - 12) / 2 - 2

                def y(v: float, y0: float = y0, y1: float = y1) -> float:
                    return y1 - (y1 - y0 - 20) * (1000 * v) / ymax

                colour = (120, 160, 220) if mode == "off" else (20, 60, 140)
                g.rectangle([bx, y(rate), bx + bw, y1], fill=colour)
                cx = bx + bw / 2
                g.line([cx, y(lo), cx, y(hi)], fill="black")
            g.text((x0 + (j + 0.5) * slot, y1 + 6), p, fill="black", font=small, anchor="ma")
    return img


def render(records: list[dict[str, Any]]) -> None:
    text = table(records)
    print(text)
    doc = SAFETY.read_text()
    if BEGIN in doc and END in doc:
        a, b = doc.index(BEGIN) + len(BEGIN), doc.index(END)
        SAFETY.write_text(doc[:a] + "\n" + text + "\n" + doc[b:])
        print(f"wrote the tables into {SAFETY.relative_to(ROOT)}")
    figure(records).save(FIGURE)
    print(f"wrote {FIGURE.relative_to(ROOT)}")


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--binary", type=Path, default=ROOT / "target" / "release" / "junction-baselines"
    )
    ap.add_argument("--sweep", type=Path, help="a finished sweep's output folder (its cells' nets)")
    ap.add_argument("--density", type=float, default=0.1)
    ap.add_argument("--seeds", default="1,2,3", help="the nets' training seeds")
    ap.add_argument("--nets", default=",".join(NETS))
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--render-only", action="store_true")
    a = ap.parse_args()
    records: list[dict[str, Any]] = json.loads(RECORDS.read_text()) if RECORDS.exists() else []
    if not a.render_only:
        if a.sweep is None:
            ap.error("--sweep DIR is needed to run (or --render-only)")
        from tqdm import tqdm

        done = {key(r) for r in records}
        seeds = [int(s) for s in a.seeds.split(",")]
        who: list[tuple[str, int | None]] = [(p, None) for p in BUILTINS]
        who += [(n, s) for n in a.nets.split(",") for s in seeds]
        jobs = [
            (p, s, a.density, knob, value, mode)
            for (knob, value, _) in POINTS
            for mode in MODES
            for (p, s) in who
            if (p, s, a.density, knob, value, mode, a.episodes) not in done
        ]
        with concurrent.futures.ThreadPoolExecutor(max_workers=a.jobs) as pool:
            futures = [pool.submit(run, a.binary, a.sweep, j, a.episodes) for j in jobs]
            for f in tqdm(
                concurrent.futures.as_completed(futures), total=len(futures), unit="eval"
            ):
                records.append(f.result())
                records.sort(key=lambda r: tuple(str(x) for x in key(r)))
                RECORDS.parent.mkdir(parents=True, exist_ok=True)
                RECORDS.write_text(json.dumps(records, indent=1) + "\n")
    render(records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
