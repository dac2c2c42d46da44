#!/usr/bin/env python3
"""Checks that the server library's data flow runs one way (docs/architecture.md).

Every top-level module of `server/src` has a stage in `LAYERS` (and lib.rs declares them in
that order); a module may use only modules
of earlier stages, never one of its own stage or a later one, so no two modules import each
other. Inside a module, no two sibling files import each other either. Paths are read from
`crate::` and `super::` references outside comments; the binary (`main.rs`, `cli/`) sits above
every stage and is not checked.

The other two places with a structure of their own get the part of the check that applies to
them: in the baselines crate (`baselines/src`), no two sibling module files import each other
(as in the server); in the Python client (`clients/python/src/junction_gym`), no module imports
another that imports it back, directly or around a longer cycle (imports inside functions and
`TYPE_CHECKING` blocks count: a lazy import is still a cycle).

Usage: scripts/check_layers.py [--graph] [SRC_DIR] [--crate DIR]... [--python DIR]...
  With no SRC_DIR the server's `server/src` is checked, and then, unless --crate or --python
  name others, `baselines/src` and the Python client. Exit status 0 when everything holds, 1
  with one line per offending reference otherwise. With --graph it prints the server's module
  graph instead (each module and the modules it uses).
"""

from __future__ import annotations

import ast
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

    all_edges = [e for f in library_files(src) for e in edges(src, f)]
    same_module = []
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
        same_module.append(e)
    problems.extend(mutual_siblings(same_module))
    return list(dict.fromkeys(problems))


def mutual_siblings(all_edges: list[Edge]) -> list[str]:
    """Pairs of sibling file modules (same parent, other name) that import each other."""
    siblings: dict[tuple[str, ...], set[tuple[str, ...]]] = {}
    for e in all_edges:
        n = len(e.source)
        if (
            n >= 1
            and len(e.target) >= n
            and e.target[: n - 1] == e.source[:-1]
            and e.target[n - 1] != e.source[-1]
        ):
            siblings.setdefault(e.source, set()).add(e.target[:n])
    problems = []
    for a, targets in sorted(siblings.items()):
        for b in sorted(targets):
            if a < b and a in siblings.get(b, set()):
                problems.append(f"{'::'.join(a)} and {'::'.join(b)} import each other")
    return problems


def check_crate(src: Path) -> list[str]:
    """A crate without stages (the baselines): no two sibling module files import each other."""
    return mutual_siblings([e for f in library_files(src) for e in edges(src, f)])


def python_imports(pkg: Path) -> dict[str, set[str]]:
    """Each module of the package at ``pkg`` and the package's modules it imports (anywhere in
    it, functions and ``TYPE_CHECKING`` blocks included); the package's ``__init__`` is left out
    (importing a submodule runs it; it is the package's face, not a part)."""
    name = pkg.name
    modules = {f.stem for f in pkg.glob("*.py") if f.stem != "__init__"}
    out: dict[str, set[str]] = {m: set() for m in modules}
    for m in modules:
        tree = ast.parse((pkg / f"{m}.py").read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            named: list[str] = []
            if isinstance(node, ast.Import):
                named = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                named = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 1:
                base = f"{name}.{node.module}" if node.module else name
                named = [base] + [f"{base}.{a.name}" for a in node.names]
            for full in named:
                parts = full.split(".")
                if len(parts) >= 2 and parts[0] == name and parts[1] in modules - {m}:
                    out[m].add(parts[1])
    return out


def check_python(pkg: Path) -> list[str]:
    """Import cycles among the package's modules, each named once (its modules in order)."""
    graph_ = python_imports(pkg)
    problems: list[str] = []
    seen: set[frozenset[str]] = set()
    for start in sorted(graph_):
        # Depth-first paths from `start` back to it.
        stack: list[tuple[str, list[str]]] = [(start, [start])]
        while stack:
            here, path = stack.pop()
            for nxt in sorted(graph_[here]):
                if nxt == start:
                    key = frozenset(path)
                    if key not in seen:
                        seen.add(key)
                        cycle = " -> ".join([*path, start])
                        problems.append(f"{pkg}: import cycle {cycle}")
                elif nxt not in path and nxt > start:
                    stack.append((nxt, [*path, nxt]))
    return problems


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
    crates: list[Path] = []
    packages: list[Path] = []
    rest: list[str] = []
    while args:
        a = args.pop(0)
        if a in ("--crate", "--python") and args:
            (crates if a == "--crate" else packages).append(Path(args.pop(0)))
        else:
            rest.append(a)
    repo = Path(__file__).resolve().parents[1]
    src = Path(rest[0]) if rest else repo / "server" / "src"
    if not rest and not crates and not packages:
        crates = [repo / "baselines" / "src"]
        packages = [repo / "clients" / "python" / "src" / "junction_gym"]
    if not (src / "lib.rs").is_file():
        print(f"{src} has no lib.rs", file=sys.stderr)
        return 2
    if show_graph:
        for m, uses in graph(src).items():
            print(f"{m:<10} uses {', '.join(sorted(uses, key=RANK.get)) or '-'}")
        return 0
    problems = check(src)
    for crate in crates:
        problems += check_crate(crate)
    for pkg in packages:
        problems += check_python(pkg)
    for p in problems:
        print(p)
    if problems:
        print(f"{len(problems)} reference(s) against the data flow", file=sys.stderr)
        return 1
    print(f"data flow holds: {' -> '.join('/'.join(s) for s in LAYERS)}")
    for where in (*crates, *packages):
        print(f"no import cycle in {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
