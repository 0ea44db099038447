"""Imports flow one way: protocol/ is sans-IO, calibration/ knows no service or
renderer, renderer/ knows no asyncio, service/ composes them all.

Each rule is checked twice: statically, over every import statement in every
module of the package (function-local imports included), and dynamically, by
importing every module of the package in a fresh interpreter and looking at
what landed in ``sys.modules``.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

IO = (
    "asyncio",
    "socket",
    "selectors",
    "serial",
    "serial_asyncio_fast",
    "threading",
    "subprocess",
    "pythonosc",
    "pylsl",
    "moderngl",
)
# Installed import names are facestream.*: the bare folder names would load a
# second copy from a checkout (or collide in a lab's environment), and no
# package may reach into the test tree.
EVERYWHERE = ("protocol", "calibration", "service", "renderer", "tests", "pytest", "hypothesis")
RULES: dict[str, tuple[str, ...]] = {
    "protocol": EVERYWHERE
    + IO
    + ("facestream.calibration", "facestream.service", "facestream.renderer"),
    "calibration": EVERYWHERE
    + (
        "asyncio",
        "socket",
        "serial",
        "pythonosc",
        "pylsl",
        "moderngl",
        "facestream.service",
        "facestream.renderer",
    ),
    "renderer": EVERYWHERE
    + ("asyncio", "socket", "serial", "pythonosc", "pylsl", "facestream.service"),
    # service/ composes the other three; it owns the IO.
    "service": EVERYWHERE,
}
# protocol/ is sans-IO and portable: the standard library and numpy only.
PROTOCOL_MAY_IMPORT = frozenset(sys.stdlib_module_names) | {"numpy", "facestream"}


def _imports(path: Path, package: str) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside the same package
                names.add(f"facestream.{package}")
            elif node.module:
                names.add(node.module)
    return names


def _bad(names: set[str], forbidden: tuple[str, ...]) -> list[str]:
    return sorted(n for n in names if any(n == f or n.startswith(f + ".") for f in forbidden))


@pytest.mark.parametrize("package", sorted(RULES))
def test_no_module_imports_what_its_package_must_not(package: str) -> None:
    found = {}
    for path in sorted((REPO_ROOT / package).rglob("*.py")):
        bad = _bad(_imports(path, package), RULES[package])
        if bad:
            found[str(path.relative_to(REPO_ROOT))] = bad
    assert found == {}


def test_protocol_imports_only_the_standard_library_and_numpy() -> None:
    found = {}
    for path in sorted((REPO_ROOT / "protocol").rglob("*.py")):
        names = _imports(path, "protocol")
        bad = sorted(n for n in names if n.split(".")[0] not in PROTOCOL_MAY_IMPORT)
        bad += sorted(
            n
            for n in names
            if n.startswith("facestream.") and not n.startswith("facestream.protocol")
        )
        if bad:
            found[str(path.relative_to(REPO_ROOT))] = bad
    assert found == {}


SCRIPT = """
import importlib, json, pkgutil, sys
import facestream.{package} as pkg
before = set(sys.modules)
for info in pkgutil.walk_packages(pkg.__path__, "facestream.{package}."):
    importlib.import_module(info.name)
print(json.dumps(sorted(sys.modules)))
"""


@pytest.mark.parametrize("package", ["protocol", "calibration", "renderer"])
def test_importing_every_module_loads_nothing_forbidden(package: str) -> None:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT.format(package=package)],
        capture_output=True,
        text=True,
        check=True,
        cwd="/",
    ).stdout
    loaded = set(json.loads(out))
    assert f"facestream.{package}" in loaded
    # Third-party libraries (matplotlib, imageio) may load socket or threading
    # themselves; the dynamic rule is about what facestream pulls in.
    transitive_ok = () if package == "protocol" else ("socket", "selectors", "threading")
    assert _bad(loaded, tuple(f for f in RULES[package] if f not in transitive_ok)) == []
