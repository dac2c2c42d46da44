"""The server library's data flow runs one way (scripts/check_layers.py, docs/architecture.md).

The check runs on this tree, and on copies of it with one reference against the flow added, to
show that it catches each kind.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "check_layers.py"
SRC = REPO / "server" / "src"


def run_check(src: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPT), str(src)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.fixture
def src_copy(tmp_path: Path) -> Path:
    dest = tmp_path / "src"
    shutil.copytree(SRC, dest)
    return dest


def append(file: Path, text: str) -> None:
    file.write_text(file.read_text(encoding="utf-8") + "\n" + text + "\n", encoding="utf-8")


def test_the_tree_follows_the_flow() -> None:
    result = run_check(SRC)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "data flow holds" in result.stdout


def test_a_use_of_a_later_stage_fails(src_copy: Path) -> None:
    append(src_copy / "env" / "reward.rs", "use crate::study::play::Policy;")
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "env/reward.rs" in result.stdout
    assert "`env` uses `study`, which comes later in the flow" in result.stdout


def test_a_path_inside_code_counts_but_a_comment_does_not(src_copy: Path) -> None:
    world = src_copy / "world" / "mod.rs"
    append(
        world, '// crate::server::serve is only named in a comment\nconst _S: &str = "crate::env";'
    )
    assert run_check(src_copy).returncode == 0
    append(world, "fn _f() -> usize { crate::shield::MAX_ACTIONS }")
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "`world` uses `shield`" in result.stdout


def test_braced_and_super_paths_are_read(src_copy: Path) -> None:
    append(
        src_copy / "sensing" / "mod.rs", "use crate::{scenario::Scenario as _S, env::Env as _E};"
    )
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "`sensing` uses `env`" in result.stdout
    assert "`sensing` uses `scenario`" not in result.stdout


def test_super_climbing_to_the_root_counts(src_copy: Path) -> None:
    append(src_copy / "shield" / "mod.rs", "use super::render::RenderOptions as _R;")
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "`shield` uses `render`" in result.stdout


def test_modules_of_one_stage_stay_apart(src_copy: Path) -> None:
    append(src_copy / "study" / "play.rs", "use crate::server::Workers as _W;")
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "`study` uses `server`, of the same stage" in result.stdout


def test_siblings_importing_each_other_fail(src_copy: Path) -> None:
    append(src_copy / "render" / "film.rs", "use super::layers::LEGEND_SIDE as _L;")
    assert run_check(src_copy).returncode == 0, "one direction alone is allowed"
    append(src_copy / "render" / "layers.rs", "use super::film::Film as _F;")
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "render::film and render::layers import each other" in result.stdout


def test_a_module_without_a_stage_fails(src_copy: Path) -> None:
    (src_copy / "extra.rs").write_text("pub fn f() {}\n", encoding="utf-8")
    append(src_copy / "lib.rs", "pub mod extra;")
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "module `extra` has no stage" in result.stdout


def test_lib_rs_declares_the_stages_in_order(src_copy: Path) -> None:
    lib = src_copy / "lib.rs"
    text = lib.read_text(encoding="utf-8")
    lib.write_text(
        text.replace("pub mod scenario;\n", "") + "pub mod scenario;\n", encoding="utf-8"
    )
    result = run_check(src_copy)
    assert result.returncode == 1
    assert "declares `scenario` after `study`, against the flow" in result.stdout


def test_the_baselines_and_the_python_client_have_no_import_cycle() -> None:
    """Run with no arguments, the check covers the baselines crate and the Python client too."""
    result = subprocess.run(
        [sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "no import cycle in" in result.stdout and "baselines" in result.stdout
    assert "junction_gym" in result.stdout


def test_two_baselines_modules_that_use_each_other_fail(tmp_path: Path) -> None:
    crate = tmp_path / "baselines"
    shutil.copytree(REPO / "baselines" / "src", crate)
    append(crate / "sweep" / "plots.rs", "use super::report::Row;")
    result = subprocess.run(
        [sys.executable, str(SCRIPT), str(SRC), "--crate", str(crate)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 1
    assert "sweep::plots and sweep::report import each other" in result.stdout


@pytest.mark.parametrize(
    ("module", "line"),
    [
        # A lazy import back up, as vector.py once had of the module that imports it.
        ("env.py", "def _later() -> None:\n    from junction_gym import vector  # noqa"),
        # Around a longer cycle: transport -> _connection -> ... -> transport.
        ("client.py", "import junction_gym.transport"),
    ],
)
def test_a_python_import_cycle_fails(tmp_path: Path, module: str, line: str) -> None:
    pkg = tmp_path / "junction_gym"
    shutil.copytree(REPO / "clients" / "python" / "src" / "junction_gym", pkg)
    append(pkg / module, line)
    result = subprocess.run(
        [sys.executable, str(SCRIPT), str(SRC), "--python", str(pkg)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 1
    assert "import cycle" in result.stdout
    assert module.removesuffix(".py") in result.stdout
