"""The source tree's layout: every package folder ships in the wheel, and no
source file grows past the project's hard limit of 600 lines."""

from __future__ import annotations

import tomllib
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "calibration", "service", "renderer")


def _setuptools_table() -> dict[str, object]:
    with open(REPO_ROOT / "pyproject.toml", "rb") as fh:
        table: dict[str, object] = tomllib.load(fh)["tool"]["setuptools"]
    return table


def test_every_package_folder_is_listed_for_the_wheel() -> None:
    # An editable install finds any folder with an __init__.py; a wheel holds
    # only the listed packages (facestream.service.emulators was missing once,
    # and `facestream emulate` failed only when installed from the wheel).
    table = _setuptools_table()
    listed = set(table["packages"])  # type: ignore[call-overload]
    package_dir: dict[str, str] = table["package-dir"]  # type: ignore[assignment]
    assert {f"facestream.{name}": name for name in PACKAGES}.items() <= package_dir.items()
    found = {"facestream"}
    for name in PACKAGES:
        root = REPO_ROOT / name
        for init in root.rglob("__init__.py"):
            rel = init.parent.relative_to(root)
            found.add(".".join(("facestream", name, *rel.parts)))
    assert found - listed == set(), "add these to [tool.setuptools] packages"
    assert listed - found == set(), "listed packages with no folder"


MAX_LINES = 600  # the project's hard limit (issue 9); aim for ~500


def test_no_source_file_is_over_the_line_limit() -> None:
    lines = {
        str(path.relative_to(REPO_ROOT)): len(path.read_text(encoding="utf-8").splitlines())
        for name in PACKAGES
        for path in sorted((REPO_ROOT / name).rglob("*.py"))
    }
    assert len(lines) > 100  # the walk found the packages
    assert {path: n for path, n in lines.items() if n > MAX_LINES} == {}, "split these files"
