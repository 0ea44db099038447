"""Shared fixtures: paths of the repository and of the shared data beside it."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def vendor_c3d_dir() -> Path:
    """The real vendor C3D files (Vicon, Qualisys, Optotrak) in ../shared/data/c3d."""
    path = SHARED_DIR / "data" / "c3d"
    if not path.is_dir():
        pytest.skip(f"vendor C3D files not found at {path} (../shared beside the repo)")
    return path
