"""Baselines read from the project's own git history, not copied.

A benchmark that compares new code with the code it replaced needs the old
code. Pasting it into the benchmark leaves a second copy of a solver or an
encoder in the tree, which drifts and which ``duplicates`` rightly reports.
Instead the benchmarks read the old file at its commit (``git show
REV:PATH``): either as a whole module (:func:`load_module`) or only some of
its top-level functions (:func:`load_functions`, for a file whose other
imports no longer exist). This needs a git checkout that has the commit
(any clone of the repository; not a source tarball): where it has not, the
loaders return None and the benchmark says the comparison is skipped.
"""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def git_source(rev: str, path: str) -> str | None:
    """The text of ``path`` at commit ``rev``, or None if this checkout cannot give it."""
    try:
        return subprocess.run(
            ["git", "-C", str(REPO), "show", f"{rev}:{path}"],
            check=True, capture_output=True, text=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None


def load_module(rev: str, path: str, name: str, package: str | None = None) -> ModuleType | None:
    """The module ``path`` as of ``rev``, registered as ``sys.modules[name]``, or None.

    Parameters
    ----------
    rev, path : str
        Commit and file (relative to the repository root).
    name : str
        The module's name (its imports of the current package still resolve).
    package : str, optional
        ``__package__``, for a module with relative imports.
    """
    source = git_source(rev, path)
    if source is None:
        return None
    spec = importlib.util.spec_from_loader(name, loader=None)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    module.__package__ = package
    sys.modules[name] = module
    exec(compile(source, f"{rev[:7]}:{path}", "exec"), module.__dict__)  # noqa: S102 - our history
    return module


def load_functions(
    rev: str, path: str, names: Sequence[str]
) -> dict[str, Callable[..., Any]] | None:
    """The top-level functions ``names`` of ``path`` as of ``rev``, or None.

    Only the file's module-level imports and the named functions are run, so
    the rest of the old file need not import today. The helpers the functions
    call must be named too.
    """
    source = git_source(rev, path)
    if source is None:
        return None
    wanted = set(names)
    keep: list[ast.stmt] = []
    for node in ast.parse(source).body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            keep.append(node)
        elif isinstance(node, ast.FunctionDef) and node.name in wanted:
            keep.append(node)
            wanted.discard(node.name)
    if wanted:
        return None
    namespace: dict[str, Any] = {"__name__": f"baseline_{rev[:7]}"}
    code = compile(ast.Module(body=keep, type_ignores=[]), f"{rev[:7]}:{path}", "exec")
    exec(code, namespace)  # noqa: S102 - our own history
    return {name: namespace[name] for name in names}
