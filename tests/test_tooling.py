"""The project's own gates: ruff on the whole tree, mypy --strict on all four packages."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    path = BIN / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed (pip install -e '.[dev]')")
    return found


def test_ruff_is_clean() -> None:
    proc = subprocess.run(
        [_tool("ruff"), "check", "."], cwd=REPO_ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


PACKAGES = ("protocol", "calibration", "service", "renderer")


def test_mypy_is_clean(tmp_path: Path) -> None:
    # mypy cannot follow setuptools' package-dir mapping, so it checks a tree
    # of symlinks laid out as the installed package: facestream/protocol ->
    # protocol/, and so on. pyproject.toml makes every module strict.
    pkg = tmp_path / "facestream"
    pkg.mkdir()
    (pkg / "__init__.py").symlink_to(REPO_ROOT / "facestream" / "__init__.py")
    for name in PACKAGES:
        (pkg / name).symlink_to(REPO_ROOT / name, target_is_directory=True)
    proc = subprocess.run(
        [_tool("mypy"), "--config-file", str(REPO_ROOT / "pyproject.toml"),
         "--cache-dir", str(tmp_path / "cache"), "-p", "facestream"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success" in proc.stdout


def test_bare_top_level_import_names_fail() -> None:
    # From the repository root (where the folders are on sys.path) too.
    for name in PACKAGES:
        proc = subprocess.run(
            [sys.executable, "-c", f"import {name}"], cwd=REPO_ROOT, capture_output=True, text=True
        )
        assert proc.returncode != 0, name
        assert f"import facestream.{name}" in proc.stderr, proc.stderr
        ok = subprocess.run(
            [sys.executable, "-c", f"import facestream.{name}"], cwd="/", capture_output=True,
            text=True,
        )
        assert ok.returncode == 0, ok.stderr
