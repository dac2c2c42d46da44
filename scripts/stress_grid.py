#!/usr/bin/env python3
"""The shield under its broken assumptions: `junction audit --stress` over a grid of knob values.

    .venv/bin/python scripts/stress_grid.py --episodes 100000 --densities 0.1  # runs, renders
    .venv/bin/python scripts/stress_grid.py --render-only                      # table, figures

Each point is one `junction audit` command (seeds 0 … episodes−1, so every point and policy
plays the same episode seeds), inside the shield (`mask`), with the random policy and the
paper's go-when-safe rule. The records go to bench/results/stress/grid.json (a point already
there with the same knob, value, policy, density and episodes is not run again); docs/safety.md
§8 gets the table (`--table`) and docs/figures/stress_*.png the figures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "bench" / "results" / "stress" / "grid.json"
FIGURES = ROOT / "docs" / "figures"

OCCLUDED_CORNERS = (
    "[[[-100,-5],[-5,-5],[-5,-100],[-100,-100]],[[5,-5],[100,-5],[100,-100],[5,-100]]]"
)

# (knob, value as the audit takes it, value as a number for the figure's axis, label)
GRID: list[tuple[str, str, float, str]] = [
    ("none", "", 0.0, "—"),
    *[("sensing.p_detect", v, float(v), v) for v in ("0.99", "0.95", "0.9", "0.8")],
    *[("sensing.latency", v, float(v), f"{v} s") for v in ("0.2", "0.4", "0.6")],
    *[("traffic.speeders.share", v, float(v), f"{float(v):.0%}") for v in ("0.01", "0.05", "0.1")],
    *[("traffic.non_yielding", v, float(v), f"{float(v):.0%}") for v in ("0.01", "0.05")],
    *[("sensing.clutter", v, float(v), f"{v} / step") for v in ("0.1", "1")],
    ("sensing.occluders", OCCLUDED_CORNERS, 1.0, "corners"),
]
POLICIES = ["random", "go-when-safe"]

# The fixes of §8.1, each at the knob values it answers (`--fixes`): (knob, value, switch).
# coast_steps K from §8.1's rule with ε = 10⁻⁶.
FIXES: list[tuple[str, str, str]] = [
    ("sensing.p_detect", "0.99", "sensing.coast_steps=2"),
    ("sensing.p_detect", "0.95", "sensing.coast_steps=4"),
    ("sensing.p_detect", "0.9", "sensing.coast_steps=5"),
    ("sensing.p_detect", "0.8", "sensing.coast_steps=8"),
    *[("sensing.latency", v, "sensing.compensate_latency=true") for v in ("0.2", "0.4", "0.6")],
    ("sensing.occluders", OCCLUDED_CORNERS, "shield.occlusion_phantoms=true"),
    # The speeders' fix: the phantom beyond the range as fast as the fastest speeder.
    *[
        ("traffic.speeders.share", v, "shield.unseen_speed_factor=2.0")
        for v in ("0.01", "0.05", "0.1")
    ],
]

# The certificate inputs measured on the knob-free traffic (`--measured-delta`): the worst
# profile's α_c and κ_c of `junction certificate --measure --scenario S --json` (200 episodes ×
# 300 steps, seed 0), S = t-junction-left at the density: 0.4596 / 0.0752 at 0.1 and
# 0.5267 / 0.0549 at 0.2. They change only the δ the audit states (not a single decision), so
# such a point plays the same episodes as its stated-δ twin.
MEASURED: dict[float, tuple[str, str]] = {0.1: ("0.460", "0.075"), 0.2: ("0.527", "0.055")}


def key(r: dict[str, Any]) -> tuple[str, str, str, str, float, int, str]:
    return (
        r["knob"],
        r["value"],
        r.get("fix", ""),
        r["policy"],
        r["density"],
        r["episodes"],
        r.get("delta", ""),
    )


def twin(r: dict[str, Any]) -> tuple[str, str, str, str, float, int]:
    """The point a measured-δ record repeats (the same episodes, another stated δ)."""
    return (r["knob"], r["value"], r.get("fix", ""), r["policy"], r["density"], r["episodes"])


def same_episodes(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two records played the same trajectories: every count but δ's equal."""
    keys = ("collisions", "timeouts", "go_decisions", "decisions_with_exit_toward", "env_steps")
    return all(a["row"].get(k) == b["row"].get(k) for k in keys)


def measured_args(density: float) -> list[str]:
    if density not in MEASURED:
        sys.exit(f"no measured certificate inputs for density {density} (MEASURED)")
    a, k = MEASURED[density]
    return ["--set", f"shield.alpha_c={a}", "--set", f"shield.kappa_c={k}"]


def run_point(
    binary: Path,
    point: tuple[str, str, str],
    policy: str,
    density: float,
    episodes: int,
    threads: int,
    measured: bool = False,
) -> dict[str, Any]:
    knob, value, fix = point
    cmd = [str(binary), "audit", "--episodes", str(episodes), "--densities", str(density)]
    cmd += ["--seed", "0", "--threads", str(threads), "--json", "--policy", policy]
    if knob != "none":
        cmd += ["--stress", f"{knob}={value}"]
    if fix:
        cmd += ["--stress", fix]
    if measured:
        cmd += measured_args(density)
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode not in (0, 1):  # 1: the shield let a collision through
        sys.exit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr}")
    report = json.loads(out.stdout)
    row = report["rows"][0]
    record = {
        "knob": knob,
        "value": value,
        "fix": fix,
        "policy": policy,
        "density": density,
        "episodes": episodes,
        "command": " ".join(cmd[1:]),
        "wall_s": round(time.monotonic() - t0, 2),
        "row": row,
    }
    if measured:
        record["delta"] = "measured"
    return record


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--binary", type=Path, default=ROOT / "target" / "release" / "junction")
    ap.add_argument("--episodes", type=int, default=100_000)
    ap.add_argument("--densities", default="0.1")
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fixes", action="store_true", help="the fixed points of FIXES, not GRID")
    ap.add_argument(
        "--measured-delta",
        action="store_true",
        help="GRID's points with the measured certificate inputs (MEASURED): the δ they state",
    )
    ap.add_argument(
        "--only", default="", help="run only the points of these knobs (comma-separated)"
    )
    ap.add_argument("--render-only", action="store_true")
    args = ap.parse_args()
    records: list[dict[str, Any]] = json.loads(RECORDS.read_text()) if RECORDS.exists() else []
    if not args.render_only:
        from tqdm import tqdm

        done = {key(r) for r in records}
        points = FIXES if args.fixes else [(k, v, "") for (k, v, _, _) in GRID]
        tag = "measured" if args.measured_delta else ""
        todo = [
            (pt, p, float(d))
            for d in args.densities.split(",")
            for p in args.policies.split(",")
            for pt in points
            if (*pt, p, float(d), args.episodes, tag) not in done
            and (not args.only or pt[0] in args.only.split(","))
        ]
        for pt, p, d in tqdm(todo, desc="stress grid", unit="point"):
            records.append(
                run_point(args.binary, pt, p, d, args.episodes, args.threads, args.measured_delta)
            )
            RECORDS.parent.mkdir(parents=True, exist_ok=True)
            RECORDS.write_text(json.dumps(records, indent=1) + "\n")
    measured = {twin(r): r for r in records if r.get("delta") == "measured"}
    stated = [r for r in records if not r.get("delta")]
    print(table([r for r in stated if not r.get("fix")], measured))
    if any(r.get("fix") for r in stated):
        print()
        print(fixes_table(stated))
    for d in sorted({r["density"] for r in records}):
        plain = [r for r in stated if r["density"] == d and not r.get("fix")]
        for name, fig in figures(plain, measured).items():
            path = FIGURES / f"stress_{name}_{d}.png"
            fig.save(path)
            print(f"wrote {path.relative_to(ROOT)}")
    return 0


# ----------------------------------------------------------------------------------------------
# Figures (Pillow only: the venv has no plotting library): one panel per knob, the knob's values
# left to right, a log y axis.

KNOBS = [
    ("sensing.p_detect", "detection probability"),
    ("sensing.latency", "latency (s)"),
    ("traffic.speeders.share", "share of speeders"),
    ("traffic.non_yielding", "share not yielding"),
    ("sensing.clutter", "false detections / step"),
    ("sensing.occluders", "occluders"),
]
COLOURS = {
    "random": (31, 119, 180),
    "go-when-safe": (214, 39, 40),
    "delta": (90, 90, 90),
    "measured": (44, 160, 44),
}


def log_axis(lo: float, hi: float, y0: int, y1: int) -> Any:
    import math

    a, b = math.log10(lo), math.log10(hi)
    return lambda v: y1 - (math.log10(max(v, lo)) - a) / (b - a) * (y1 - y0)


def panels(
    records: list[dict[str, Any]],
    title: str,
    series: list[tuple[str, str, Any]],
    lo: float,
    hi: float,
    ylabel: str,
) -> Any:
    """`series`: (policy, colour key, row -> (value, low, high) or None)."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=13)
    small = ImageFont.load_default(size=11)
    pw, ph, left, top = 300, 260, 70, 50
    img = Image.new("RGB", (left + 3 * pw + 20, top + 2 * ph + 60), "white")
    g = ImageDraw.Draw(img)
    g.text((left, 12), title, fill="black", font=ImageFont.load_default(size=16))
    base = {r["policy"]: r for r in records if r["knob"] == "none"}
    for i, (knob, label) in enumerate(KNOBS):
        x0 = left + (i % 3) * pw
        y0 = top + (i // 3) * ph
        x1, y1 = x0 + pw - 40, y0 + ph - 60
        g.rectangle([x0, y0, x1, y1], outline="black")
        y = log_axis(lo, hi, y0, y1)
        e = lo
        while e <= hi * 1.0001:
            g.line([x0 - 4, y(e), x0, y(e)], fill="black")
            g.line([x0, y(e), x1, y(e)], fill=(230, 230, 230))
            g.text(
                (x0 - 8, y(e)),
                f"{e:.0e}".replace("e-0", "e-").replace("e+0", "e"),
                fill="black",
                font=small,
                anchor="rm",
            )
            e *= 10
        values = [(lab, v) for (k, v, _, lab) in GRID if k == knob]
        points = [("off", None), *values]
        for j, (lab, _v) in enumerate(points):
            cx = x0 + (j + 0.5) * (x1 - x0) / len(points)
            g.text((cx, y1 + 6), lab, fill="black", font=small, anchor="ma")
        g.text(((x0 + x1) / 2, y1 + 24), label, fill="black", font=font, anchor="ma")
        for s_i, (policy, colour, f) in enumerate(series):
            for j, (_lab, v) in enumerate(points):
                r = (
                    base.get(policy)
                    if v is None
                    else next(
                        (
                            r
                            for r in records
                            if r["knob"] == knob and r["value"] == v and r["policy"] == policy
                        ),
                        None,
                    )
                )
                got = f(r["row"]) if r else None
                if got is None:
                    continue
                val, vlo, vhi = got
                cx = x0 + (j + 0.5) * (x1 - x0) / len(points) + (s_i - (len(series) - 1) / 2) * 10
                c = COLOURS[colour]
                if vlo is not None:
                    g.line([cx, y(max(vlo, lo)), cx, y(vhi)], fill=c, width=2)
                if val > 0:
                    g.ellipse([cx - 4, y(val) - 4, cx + 4, y(val) + 4], fill=c)
                else:  # zero: an open marker on the axis floor
                    g.ellipse([cx - 4, y(lo) - 4, cx + 4, y(lo) + 4], outline=c, width=2)
    g.text((12, top + ph), ylabel, fill="black", font=font, anchor="lm")
    lx = left
    for policy, colour, _ in series:
        g.ellipse([lx, img.height - 22, lx + 8, img.height - 14], fill=COLOURS[colour])
        name = {
            "delta": "stated mean delta (alpha_c 0.8, kappa_c 2)",
            "measured": "measured delta (certificate --measure)",
        }.get(colour, policy)
        g.text((lx + 14, img.height - 18), name, fill="black", font=font, anchor="lm")
        lx += 170 if colour not in ("delta", "measured") else 300
    return img


def figures(
    records: list[dict[str, Any]], measured: dict[Any, dict[str, Any]] | None = None
) -> dict[str, Any]:
    d = records[0]["density"] if records else 0
    policies = sorted({r["policy"] for r in records})
    measured = measured or {}
    # The measured-δ twin of each stated row, looked up by the row's own identity.
    by_row = {id(r["row"]): measured.get(twin(r)) for r in records}
    # The δs are drawn for one policy's gos (the two differ little): the one with the most
    # measured twins, so a partial measured run draws what it has.
    ref = max(
        policies or [""],
        key=lambda p: sum(twin(r) in measured for r in records if r["policy"] == p),
    )

    def rate(row: dict[str, Any]) -> tuple[float, float, float]:
        lo, hi = row["collisions_per_million_gos_ci95"]
        return row["collisions_per_million_gos"], lo, hi

    collisions = panels(
        records,
        f"Collisions per 10^6 go decisions inside the shield, 95 % Clopper-Pearson (density {d}; "
        "open marker: 0)",
        [(p, p, rate) for p in policies],
        1.0,
        1e6,
        "",
    )

    def measured_delta(row: dict[str, Any]) -> tuple[float, None, None] | None:
        m = by_row.get(id(row))
        return (m["row"]["mean_delta"], None, None) if m else None

    envelope = panels(
        records,
        f"Exits toward the ego per go decision (dots) vs the shield's mean delta, stated "
        f"(grey) and measured (green), density {d}",
        [(p, p, lambda row: (row["toward_rate_per_decision"], None, None)) for p in policies]
        + [(ref, "delta", lambda row: (row["mean_delta"], None, None))]
        + [(ref, "measured", measured_delta)],
        1e-4,
        1.0,
        "",
    )
    return {"collisions": collisions, "envelope": envelope}


def fixes_table(records: list[dict[str, Any]]) -> str:
    """Each fixed point beside the same point without its fix (same policy, density, episodes)."""
    labels = {(k, v): lab for (k, v, _, lab) in GRID}
    plain = {
        (r["knob"], r["value"], r["policy"], r["density"], r["episodes"]): r
        for r in records
        if not r.get("fix")
    }
    lines = [
        "| policy | density | knob | value | fix | collisions without → with "
        "| per 10⁶ gos with [95 % CI] | timeouts without → with | gos with "
        "| toward-ego exits / decision without → with "
        "| mean decision steps without → with | world steps / episode without → with |",
        "| --- | ---: | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    order = {pt: i for i, pt in enumerate(FIXES)}
    fixed = [r for r in records if r.get("fix")]
    for r in sorted(
        fixed,
        key=lambda r: (r["policy"], r["density"], order.get((r["knob"], r["value"], r["fix"]), 99)),
    ):
        base = plain.get((r["knob"], r["value"], r["policy"], r["density"], r["episodes"]))
        row = r["row"]
        lo, hi = row["collisions_per_million_gos_ci95"]
        col = f"**{row['collisions']:,}**" if row["collisions"] == 0 else f"{row['collisions']:,}"
        b = base["row"] if base else None
        value = labels.get((r["knob"], r["value"]), r["value"])
        was_col = f"{b['collisions']:,}" if b else "—"
        was_to = f"{b['timeouts']:,}" if b else "—"
        was_ex = f"{b['toward_rate_per_decision']:.2e}" if b else "—"
        steps = row.get("mean_decision_steps")
        was_st = b.get("mean_decision_steps") if b else None
        st = f"{was_st:.1f}" if was_st is not None else "—"
        st += f" → {steps:.1f}" if steps is not None else " → —"

        def world(rec: dict[str, Any] | None) -> str:
            n = rec["row"].get("env_steps") if rec else None
            return f"{n / rec['episodes']:.1f}" if n is not None and rec else "—"

        ws = f"{world(base)} → {world(r)}"
        lines.append(
            f"| {r['policy']} | {r['density']} | `{r['knob']}` | {value} | `{r['fix']}` "
            f"| {was_col} → {col} "
            f"| {row['collisions_per_million_gos']:,.0f} [{lo:,.0f}, {hi:,.0f}] "
            f"| {was_to} → {row['timeouts']:,} | {row['go_decisions']:,} "
            f"| {was_ex} → {row['toward_rate_per_decision']:.2e} | {st} | {ws} |"
        )
    return "\n".join(lines)


def table(records: list[dict[str, Any]], measured: dict[Any, dict[str, Any]] | None = None) -> str:
    labels = {(k, v): lab for (k, v, _, lab) in GRID}
    measured = measured or {}
    head = (
        "| policy | density | knob | value | fix | episodes | collisions | per 10⁶ gos [95 % CI] "
        "| timeouts | gos | gos with an unseen intrusion | toward-ego exits / decision "
        "| mean stated δ | mean measured δ |\n"
        "| --- | ---: | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: |"
    )
    lines = [head]
    order = {(k, v): i for i, (k, v, _, _) in enumerate(GRID)}
    for r in sorted(
        records,
        key=lambda r: (
            r["policy"],
            r["density"],
            order.get((r["knob"], r["value"]), 99),
            r.get("fix", ""),
        ),
    ):
        row = r["row"]
        lo, hi = row["collisions_per_million_gos_ci95"]
        rate = row["collisions_per_million_gos"]
        col = f"**{row['collisions']:,}**" if row["collisions"] == 0 else f"{row['collisions']:,}"
        knob = "—" if r["knob"] == "none" else f"`{r['knob']}`"
        value = labels.get((r["knob"], r["value"]), r["value"])
        lines.append(
            f"| {r['policy']} | {r['density']} | {knob} | {value} "
            f"| {'`' + r['fix'] + '`' if r.get('fix') else '—'} | {r['episodes']:,} | {col} "
            f"| {rate:,.0f} [{lo:,.0f}, {hi:,.0f}] | {row['timeouts']:,} | {row['go_decisions']:,} "
            f"| {row.get('decisions_with_unseen_intrusion', 0):,} "
            f"| {row['toward_rate_per_decision']:.2e} | {row['mean_delta']:.2e} "
            f"| {measured_cell(r, measured.get(twin(r)))} |"
        )
    return "\n".join(lines)


def measured_cell(r: dict[str, Any], m: dict[str, Any] | None) -> str:
    """The measured δ of the row's twin, bold where the exits toward the ego exceed it; a twin
    that did not play the same episodes is an error."""
    if m is None:
        return "—"
    if not same_episodes(r, m):
        sys.exit(f"the measured-δ twin of {twin(r)} played other episodes: {m.get('command', '')}")
    d = m["row"]["mean_delta"]
    return f"**{d:.2e}**" if r["row"]["toward_rate_per_decision"] > d else f"{d:.2e}"


if __name__ == "__main__":
    raise SystemExit(main())
