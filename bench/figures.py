"""How the suite's page (bench/page.py, bench/goals.py) writes figures: number formats, a
median with its range over the repeats, Markdown tables, and the figures picked out of the raw
results that both the page and the goals table use.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence

from harness import Json, stats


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


def py_vals(tr: Json, n: int, key: str) -> list[float]:
    """One figure of the Python transport runs at `n` envs, over the repeats."""
    return [float(r[key]) for run_ in tr["python"] for r in run_["rows"] if r["envs"] == n]


def rust_step_and_echo(tr: Json) -> tuple[float, float]:
    """Median one-env `step` round trip from Rust, and the echo of a reply of its size, µs."""
    rs_step = statistics.median([float(r["step_latency"]["median_us"]) for r in tr["rust"]])
    echo1 = statistics.median([float(e["rows"][0]["median_us"]) for e in tr["rust_echo"]])
    return rs_step, echo1
