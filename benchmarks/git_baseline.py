"""Baseline functions read from the project's own git history, not copied.

A benchmark that compares new code with the code it replaced needs the old
code. Pasting it into the benchmark leaves a second copy of a solver in the
tree, which drifts and which ``duplicates`` rightly reports. Instead this
module reads the named top-level functions of one file at one commit
(``git show REV:PATH``) and defines them in a fresh namespace, with the
module-level imports of that file. It needs a git checkout with that commit
(any clone of the repository; not a source tarball).
"""

from __future__ import annotations

import ast
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


class BaselineUnavailable(RuntimeError):
    """The commit or the file is not in this checkout's history."""


def load_functions(rev: str, path: str, names: Sequence[str]) -> dict[str, Callable[..., Any]]:
    """The functions ``names`` of ``path`` as it was at ``rev``.

    Parameters
    ----------
    rev : str
        A commit of this repository.
    path : str
        The file, relative to the repository root.
    names : sequence of str
        Top-level function names; the file's own helpers they call must be
        named too.

    Returns
    -------
    dict
        Name -> function, defined with the file's module-level imports.
    """
    try:
        source = subprocess.run(
            ["git", "-C", str(REPO), "show", f"{rev}:{path}"],
            check=True, capture_output=True, text=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise BaselineUnavailable(f"{rev}:{path} is not in this checkout ({exc})") from None
    tree = ast.parse(source)
    wanted = set(names)
    keep: list[ast.stmt] = []
    for node in tree.body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            keep.append(node)
        elif isinstance(node, ast.FunctionDef) and node.name in wanted:
            keep.append(node)
            wanted.discard(node.name)
    if wanted:
        raise BaselineUnavailable(f"{rev}:{path} has no function {', '.join(sorted(wanted))}")
    namespace: dict[str, Any] = {"__name__": f"baseline_{rev}"}
    module = ast.Module(body=keep, type_ignores=[])
    exec(compile(module, f"{rev}:{path}", "exec"), namespace)  # noqa: S102 - our own history
    return {name: namespace[name] for name in names}
