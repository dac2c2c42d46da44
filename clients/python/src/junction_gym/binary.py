"""Locate the ``junction`` executable (the Rust server / simulator binary).

Search order:

1. the ``JUNCTION_BIN`` environment variable, if set (it must name an executable file;
   a wrong value is an error, never silently skipped);
2. the binary bundled with the installed ``junction-gym`` wheel (``make wheel``: it lies in the
   environment's ``bin/`` folder, listed in the distribution's RECORD);
3. the cargo target folder of the project's workspace: walk up from the search root to the
   first folder holding a ``Cargo.toml`` with a ``[workspace]`` table, then try
   ``target/release/junction`` and ``target/debug/junction`` (and the same under
   ``$CARGO_TARGET_DIR`` when that is set);
4. ``junction`` on ``PATH`` (``shutil.which``).

When nothing is found, :class:`BinaryNotFoundError` says what to do.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

__all__ = [
    "DISTRIBUTION",
    "ENV_VAR",
    "BinaryNotFoundError",
    "bundled_binary",
    "find_binary",
    "find_workspace_root",
]

ENV_VAR = "JUNCTION_BIN"
"""Environment variable that, when set, names the ``junction`` executable to use."""

DISTRIBUTION = "junction-gym"
"""The distribution whose RECORD lists the bundled binary."""

_EXE_NAME = "junction.exe" if os.name == "nt" else "junction"
_WORKSPACE_TABLE = re.compile(r"^\s*\[workspace\]\s*(#.*)?$", re.MULTILINE)


class BinaryNotFoundError(RuntimeError):
    """The ``junction`` executable could not be found (or ``JUNCTION_BIN`` is wrong)."""


def _is_executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def _is_workspace_root(folder: Path) -> bool:
    manifest = folder / "Cargo.toml"
    if not manifest.is_file():
        return False
    try:
        text = manifest.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return False
    return _WORKSPACE_TABLE.search(text) is not None


def find_workspace_root(start: Path) -> Path | None:
    """Return the nearest folder at or above ``start`` whose ``Cargo.toml`` has ``[workspace]``."""
    start = start.resolve()
    if start.is_file():
        start = start.parent
    for folder in (start, *start.parents):
        if _is_workspace_root(folder):
            return folder
    return None


def _target_dirs(workspace: Path) -> Iterator[Path]:
    custom = os.environ.get("CARGO_TARGET_DIR")
    if custom:
        custom_path = Path(custom)
        yield custom_path if custom_path.is_absolute() else workspace / custom_path
    yield workspace / "target"


def _workspace_candidates(roots: Iterable[Path]) -> Iterator[Path]:
    seen: set[Path] = set()
    for root in roots:
        workspace = find_workspace_root(root)
        if workspace is None or workspace in seen:
            continue
        seen.add(workspace)
        for target in _target_dirs(workspace):
            yield target / "release" / _EXE_NAME
            yield target / "debug" / _EXE_NAME


def bundled_binary() -> Path | None:
    """The ``junction`` executable installed with this package's wheel, if it was."""
    try:
        files = importlib.metadata.distribution(DISTRIBUTION).files or []
    except importlib.metadata.PackageNotFoundError:
        return None
    # A wheel whose server links shared libraries it carries (libzmq, libsodium) keeps the
    # binary in site-packages/junction_gym.scripts/ beside junction_gym.libs/, with a small
    # launcher in the environment's bin/; otherwise the binary itself is in bin/ (Scripts\ on
    # Windows). The binary itself is preferred: a launcher adds a process start.
    places = ("junction_gym.scripts", "bin", "Scripts")
    candidates = sorted(
        (f for f in files if f.name == _EXE_NAME and f.parent.name in places),
        key=lambda f: places.index(f.parent.name),
    )
    for file in candidates:
        path = Path(str(file.locate())).resolve()
        if _is_executable(path):
            return path
    return None


def find_binary(search_from: Path | None = None) -> Path:
    """Return the path of the ``junction`` executable.

    Args:
        search_from: where the cargo-workspace search starts (walking up to the first
            ``Cargo.toml`` with ``[workspace]``). ``None`` (the default) searches from this
            package's own location, then from the current working folder. Pass a folder
            outside any workspace to turn the workspace search off.

    Raises:
        BinaryNotFoundError: ``JUNCTION_BIN`` is set but does not name an executable file,
            or no ``junction`` executable was found anywhere.
    """
    override = os.environ.get(ENV_VAR)
    if override:
        path = Path(override).expanduser()
        if _is_executable(path):
            return path.resolve()
        problem = "is not an executable file" if path.exists() else "does not exist"
        raise BinaryNotFoundError(
            f"{ENV_VAR} is set to {override!r}, but that path {problem}. "
            f"Point {ENV_VAR} at a built `junction` binary (for example "
            f"<repo>/target/release/junction after `cargo build --release -p junction`), "
            f"or unset {ENV_VAR} to search the bundled binary, the cargo target folder and PATH."
        )

    bundled = bundled_binary()
    if bundled is not None:
        return bundled

    roots = [Path(__file__).parent, Path.cwd()] if search_from is None else [Path(search_from)]
    looked_at: list[Path] = []
    for candidate in _workspace_candidates(roots):
        if _is_executable(candidate):
            return candidate.resolve()
        looked_at.append(candidate)

    on_path = shutil.which("junction")
    if on_path is not None:
        return Path(on_path).resolve()

    searched = ", ".join(str(p) for p in looked_at) or (
        "no cargo workspace found above " + ", ".join(str(r) for r in roots)
    )
    raise BinaryNotFoundError(
        f"Could not find the `junction` executable. Looked, in order, at: 1. ${ENV_VAR} (not "
        f"set); 2. the binary bundled with the {DISTRIBUTION} wheel (none in this "
        "install); 3. a cargo workspace build "
        f"({searched}); 4. `junction` on PATH (none). Install the wheel (`make wheel`, then "
        "`pip install dist/junction_gym-*.whl`), or build the server in the repository with "
        f"`cargo build --release -p junction` (or `make setup`), or set {ENV_VAR} to a "
        "built `junction` binary."
    )
