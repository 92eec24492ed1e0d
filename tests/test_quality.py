"""ruff and mypy are part of the test command."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=600
    )


def test_ruff_clean():
    pytest.importorskip("ruff")
    res = _run("ruff", "check", ".")
    assert res.returncode == 0, res.stdout + res.stderr


def test_mypy_clean():
    pytest.importorskip("mypy")
    res = _run("mypy")
    assert res.returncode == 0, res.stdout + res.stderr


def _lint_imports(cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(Path(sys.executable).parent / "lint-imports"), "--no-cache"], cwd=cwd,
        capture_output=True, text=True, timeout=600,
    )


def test_import_contracts_kept():
    """The layering in pyproject.toml ([tool.importlinter]) holds: edges above the core, no circles."""
    res = _lint_imports(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


@pytest.mark.parametrize(("module", "line"), [
    # the core importing the runtime: a reverse edge and a circle among vscbf_service's packages
    ("vscbf_service/control/cbf.py", "import vscbf_service.runtime.logs"),
    # the configuration schema importing a runtime module (what issue 11 found)
    ("vscbf_service/config/schema.py", "import vscbf_service.telemetry.publisher"),
    # a driver importing the simulator
    ("drivers/camera/source.py", "import sim.scene"),
])
def test_import_contracts_catch_a_reverse_import(tmp_path, module, line):
    import shutil

    for name in ("vscbf_service", "drivers", "sim"):
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__", "scenes"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    with open(tmp_path / module, "a") as fh:
        fh.write(f"\n{line}  # noqa\n")
    res = _lint_imports(tmp_path)
    assert res.returncode != 0, res.stdout
    assert "BROKEN" in res.stdout
