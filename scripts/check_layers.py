#!/usr/bin/env python3
"""Checks that the server library's data flow runs one way (docs/architecture.md).

Every top-level module of `server/src` has a stage in `LAYERS` (and lib.rs declares them in
that order); a module may use only modules
of earlier stages, never one of its own stage or a later one, so no two modules import each
other. Inside a module, no two sibling files import each other either. Paths are read from
`crate::` and `super::` references outside comments; the binary (`main.rs`, `cli/`) sits above
every stage and is not checked.

Usage: scripts/check_layers.py [--graph] [SRC_DIR]   (default: server/src next to this script)
Exit status 0 when the flow holds, 1 with one line per offending reference otherwise. With
--graph it prints the module graph instead (each module and the modules it uses).
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path

# The data flow of server/src/lib.rs, upstream first. Modules of one stage are independent.
LAYERS: list[tuple[str, ...]] = [
    ("scenario",),
    ("world",),
    ("sensing",),
    ("shield",),
    ("env",),
    ("render", "recording"),
    ("study", "server"),
]

# Files of the binary crate, which may use everything.
BINARY = ("main.rs", "cli")

RANK = {m: i for i, stage in enumerate(LAYERS) for m in stage}

COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)
STRING = re.compile(r'"(?:\\.|[^"\\])*"')
PATH = re.compile(r"\b(crate|super)\b((?:\s*::\s*[A-Za-z_]\w*)*)(\s*::\s*\{)?")


@dataclass(frozen=True)
class Edge:
    """One reference from a file to a module."""

    file: Path
    line: int
    source: tuple[str, ...]  # module path of the file (without the crate)
    target: tuple[str, ...]  # module path it names, as far as it could be resolved


def module_path(src: Path, file: Path) -> tuple[str, ...]:
    parts = list(file.relative_to(src).with_suffix("").parts)
    if parts[-1] in ("mod", "lib"):
        parts.pop()
    return tuple(parts)


def strip(text: str) -> str:
    """The text with comments and string literals blanked, line breaks kept."""

    def blank(m: re.Match[str]) -> str:
        return re.sub(r"[^\n]", " ", m.group(0))

    text = STRING.sub(blank, text)
    return COMMENT.sub(blank, text)


def braced_heads(text: str, start: int) -> list[str]:
    """The first identifier of each entry of the `{...}` group opening at `text[start]`."""
    depth, entry, heads = 0, "", []
    for ch in text[start:]:
        if ch == "{":
            depth += 1
            if depth == 1:
                continue
        elif ch == "}":
            depth -= 1
            if depth == 0:
                break
        if depth == 1 and ch == ",":
            heads.append(entry)
            entry = ""
        elif depth >= 1:
            entry += ch
    heads.append(entry)
    out = []
    for h in heads:
        m = re.match(r"\s*([A-Za-z_]\w*)", h)
        if m and m.group(1) != "self":
            out.append(m.group(1))
    return out


def edges(src: Path, file: Path) -> list[Edge]:
    text = strip(file.read_text(encoding="utf-8"))
    here = module_path(src, file)
    found = []
    for m in PATH.finditer(text):
        segments = [p.strip() for p in m.group(2).split("::") if p.strip()]
        if m.group(1) == "crate":
            base: list[str] = []
        else:
            # `super` from a file climbs from its module; an inline `mod tests` adds one level,
            # which this reading ignores (it only ever keeps `super` closer to home).
            ups = 1
            while segments and segments[0] == "super":
                segments.pop(0)
                ups += 1
            if ups > len(here):
                continue
            base = list(here[: len(here) - ups])
        segments = [p for p in segments if p != "self"]
        heads = braced_heads(text, m.end(3) - 1) if m.group(3) else [None]
        line = text.count("\n", 0, m.start()) + 1
        for head in heads:
            target = tuple(base + segments + ([head] if head else []))
            if target:
                found.append(Edge(file, line, here, target))
    return found


def library_files(src: Path) -> list[Path]:
    files = []
    for f in sorted(src.rglob("*.rs")):
        rel = f.relative_to(src)
        if rel.parts[0] in BINARY or rel == Path("lib.rs"):
            continue
        files.append(f)
    return files


def declared_modules(src: Path) -> list[str]:
    text = strip((src / "lib.rs").read_text(encoding="utf-8"))
    return re.findall(r"^\s*(?:pub(?:\([^)]*\))?\s+)?mod\s+(\w+)\s*;", text, re.M)


def check(src: Path) -> list[str]:
    problems = []
    declared = declared_modules(src)
    for m in declared:
        if m not in RANK:
            problems.append(f"{src / 'lib.rs'}: module `{m}` has no stage in LAYERS ({__file__})")
    ranked = [m for m in declared if m in RANK]
    for before, after in zip(ranked, ranked[1:], strict=False):
        if RANK[after] < RANK[before]:
            problems.append(
                f"{src / 'lib.rs'}: declares `{after}` after `{before}`, against the flow"
            )
    for m in RANK:
        if m not in declared:
            problems.append(f"{src / 'lib.rs'}: LAYERS names `{m}`, which lib.rs does not declare")

    siblings: dict[tuple[str, ...], set[tuple[str, ...]]] = {}
    all_edges = [e for f in library_files(src) for e in edges(src, f)]
    for e in all_edges:
        mine, theirs = e.source[0], e.target[0]
        if theirs not in RANK or mine not in RANK:
            continue
        where = f"{e.file}:{e.line}"
        if mine != theirs:
            if RANK[theirs] > RANK[mine]:
                problems.append(f"{where}: `{mine}` uses `{theirs}`, which comes later in the flow")
            elif RANK[theirs] == RANK[mine]:
                problems.append(f"{where}: `{mine}` uses `{theirs}`, of the same stage")
            continue
        # Same top module: a file module naming a sibling (same parent, other name).
        n = len(e.source)
        if (
            len(e.target) >= n
            and e.target[: n - 1] == e.source[:-1]
            and e.target[n - 1] != e.source[-1]
        ):
            siblings.setdefault(e.source, set()).add(e.target[:n])
    for a, targets in sorted(siblings.items()):
        for b in sorted(targets):
            if a < b and a in siblings.get(b, set()):
                problems.append(f"{'::'.join(a)} and {'::'.join(b)} import each other")
    return list(dict.fromkeys(problems))


def graph(src: Path) -> dict[str, set[str]]:
    """Each top-level module and the other top-level modules it uses."""
    out: dict[str, set[str]] = {m: set() for stage in LAYERS for m in stage}
    for f in library_files(src):
        for e in edges(src, f):
            mine, theirs = e.source[0], e.target[0]
            if mine in out and theirs in RANK and theirs != mine:
                out[mine].add(theirs)
    return out


def main(argv: list[str]) -> int:
    args = argv[1:]
    show_graph = "--graph" in args
    args = [a for a in args if a != "--graph"]
    default = Path(__file__).resolve().parents[1] / "server" / "src"
    src = Path(args[0]) if args else default
    if not (src / "lib.rs").is_file():
        print(f"{src} has no lib.rs", file=sys.stderr)
        return 2
    if show_graph:
        for m, uses in graph(src).items():
            print(f"{m:<10} uses {', '.join(sorted(uses, key=RANK.get)) or '-'}")
        return 0
    problems = check(src)
    for p in problems:
        print(p)
    if problems:
        print(f"{len(problems)} reference(s) against the data flow", file=sys.stderr)
        return 1
    print(f"data flow holds: {' -> '.join('/'.join(s) for s in LAYERS)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
