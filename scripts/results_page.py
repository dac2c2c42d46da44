#!/usr/bin/env python3
"""docs/results.md's tables and figures, rebuilt from the committed sweep (bench/results/sweep10/).

    .venv/bin/python scripts/results_page.py            # rewrites the tables and the figures
    .venv/bin/python scripts/results_page.py --check    # exit 1 if the page is not what they give

`junction-baselines report --from bench/results/sweep10` rebuilds the sweep's report.md and its
figures from the committed files alone; this script puts the report's tables (its sections from
"## Density" up to "## Figures") between the page's markers and its figures into docs/figures/,
and writes docs/results-statistics.md with scripts/results_stats.py (deterministic: its bootstrap
generators are seeded).
Everything else on the page (status, the claims table, notes) is written by hand from those
tables. tests/test_artefacts.py runs `--check`.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "results.md"
FIGURES = ROOT / "docs" / "figures"
SWEEP = ROOT / "bench" / "results" / "sweep10"
STATS = ROOT / "docs" / "results-statistics.md"
BEGIN, END = "<!-- report:begin -->", "<!-- report:end -->"


def tables(report: str) -> str:
    """The report's per-density and training sections, headings one level down."""
    start = report.index("## Density")
    stop = report.index("## Figures")
    body = report[start:stop].strip("\n")
    return "\n".join("#" + line if line.startswith("##") else line for line in body.splitlines())


def splice(page: str, text: str) -> str:
    if BEGIN not in page or END not in page:
        raise SystemExit(f"{PAGE.relative_to(ROOT)} has no {BEGIN} … {END} markers")
    a, b = page.index(BEGIN) + len(BEGIN), page.index(END)
    return page[:a] + "\n" + text + "\n" + page[b:]


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--binary", type=Path, default=ROOT / "target" / "release" / "junction-baselines"
    )
    ap.add_argument("--sweep", type=Path, default=SWEEP)
    ap.add_argument("--check", action="store_true", help="compare, do not write")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        subprocess.run(
            [str(a.binary), "report", "--from", str(a.sweep), "--out", str(out)],
            check=True,
            capture_output=True,
        )
        page = PAGE.read_text()
        new = splice(page, tables((out / "report.md").read_text()))
        stats = out / "statistics.md"
        subprocess.run(
            [sys.executable, str(ROOT / "scripts" / "results_stats.py"), "--sweep", str(a.sweep)]
            + ["--markdown", str(stats)],
            check=True,
            capture_output=True,
        )
        if a.check:
            bad = [p for p, t in [(PAGE, new), (STATS, stats.read_text())] if p.read_text() != t]
            for p in bad:
                print(f"{p.relative_to(ROOT)} differs from what {a.sweep} rebuilds")
            if not bad:
                print(
                    f"{PAGE.relative_to(ROOT)} and {STATS.relative_to(ROOT)}: what {a.sweep} gives"
                )
            return 1 if bad else 0
        PAGE.write_text(new)
        shutil.copy2(stats, STATS)
        for f in sorted((out / "figures").glob("*.png")):
            shutil.copy2(f, FIGURES / f.name)
        print(
            f"wrote {PAGE.relative_to(ROOT)} and {len(list(FIGURES.glob('[a-f]_*.png')))} figures"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
