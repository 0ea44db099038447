"""The conventions every ``facestream`` command follows, in one place.

Exit codes
    0 success. 1 bad input: a missing or unreadable file, a corrupt C3D, a
    model file of another format version, options that contradict the data;
    the command raises one of :data:`USER_ERRORS` and ``cli.main`` prints
    one line, ``facestream COMMAND: error: MESSAGE``, on stderr (the message
    names the file). 2 a usage error, and only argparse's own: an unknown
    option or a malformed option value (value checks are argparse ``type=``
    functions such as :func:`int_in_range`). Anything else is a bug and
    keeps its traceback.

Help text
    Command descriptions are the modules' docstrings, written in
    reStructuredText for the API reference; :func:`plain_text` strips the
    markup so that ``--help`` shows plain text.

Overwriting
    A command never replaces an output that exists unless ``--force`` is
    given: :func:`refuse_overwrite` is the one check and the one message,
    ``PATH already exists (use --force to overwrite)``, exit code 1.

Progress
    :func:`progress_bar` draws a tqdm bar only on an interactive stderr; a
    log file or a pipe gets none of its carriage-return updates.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Protocol

from facestream.calibration.c3d_io import RecordingError
from facestream.calibration.kabsch import KabschError
from facestream.calibration.layout import LayoutError
from facestream.calibration.matrix import CalibrationError
from facestream.calibration.model_file import ModelFileError
from facestream.protocol.errors import ProtocolError
from facestream.renderer.errors import RendererError
from facestream.service.commands._loader_options import LoaderOptionError
from facestream.service.logfile import LogFileError
from tqdm import tqdm

__all__ = [
    "EXIT_OK",
    "EXIT_BAD_INPUT",
    "EXIT_USAGE",
    "CommandError",
    "USER_ERRORS",
    "Progress",
    "error_line",
    "int_in_range",
    "float_above",
    "plain_text",
    "progress_bar",
    "refuse_overwrite",
]

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_USAGE = 2  # what argparse exits with


class CommandError(Exception):
    """A user-facing failure of a command: printed as one line, exit code 1."""


#: The exceptions that mean "the input is bad", not "facestream has a bug".
USER_ERRORS: tuple[type[BaseException], ...] = (
    CommandError,
    CalibrationError,  # sentence ranges, selection, the region estimator
    ModelFileError,
    LayoutError,
    LoaderOptionError,
    RecordingError,  # C3D/TRC files and label maps
    KabschError,
    ProtocolError,
    LogFileError,
    RendererError,
    OSError,  # missing files, permissions, a full disk
)


def error_line(command: str, exc: BaseException) -> str:
    """``facestream COMMAND: error: MESSAGE`` on one line."""
    message = " ".join(str(exc).split()) or type(exc).__name__
    return f"facestream {command}: error: {message}"


def refuse_overwrite(
    outputs: Iterable[str | Path | None],
    *,
    force: bool,
    error: type[Exception] = CommandError,
) -> None:
    """Refuse outputs that already exist, unless ``force`` (the ``--force`` of every command).

    Parameters
    ----------
    outputs : iterable of str, Path or None
        The files the command is about to write (``None``: an optional
        output not asked for).
    force : bool
        ``--force``: existing outputs are overwritten.
    error : type, optional
        The command's own error type (a :class:`CommandError` subclass).

    Raises
    ------
    CommandError
        ``PATH already exists (use --force to overwrite)``, naming the first
        three that exist, when any does and ``force`` is false.
    """
    if force:
        return
    taken = [Path(p) for p in outputs if p is not None and str(p) and Path(p).exists()]
    if not taken:
        return
    shown = ", ".join(str(t) for t in taken[:3])
    if len(taken) > 3:
        shown += f" and {len(taken) - 3} more"
    verb = "exists" if len(taken) == 1 else "exist"
    raise error(f"{shown} already {verb} (use --force to overwrite)")


# ``code``, :func:`name`, :class:`~pkg.mod.Name` (shown as Name), *emphasis*, **strong**.
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)
_ROLE = re.compile(r":[a-z]+:`(~?)([^`<]*?)(?:\s*<[^>]*>)?`")
_EMPHASIS = re.compile(r"(?<![\w*])\*{1,2}([^\s*](?:[^*\n]*[^\s*])?)\*{1,2}(?![\w*])")


def plain_text(doc: str | None) -> str:
    """A docstring as plain text for ``--help``: no reStructuredText markup.

    Examples
    --------
    >>> plain_text("Reads ``x.c3d`` via :func:`~a.b.load` and *not* :mod:`c`.\\nExample::")
    'Reads x.c3d via load and not c.\\nExample:'
    """
    text = doc or ""

    def role(m: re.Match[str]) -> str:
        name = m.group(2).strip()
        return name.rsplit(".", 1)[-1] if m.group(1) else name

    text = _ROLE.sub(role, text)
    text = _LITERAL.sub(r"\1", text)
    text = _EMPHASIS.sub(r"\1", text)
    return re.sub(r"::$", ":", text, flags=re.MULTILINE)


def int_in_range(minimum: int, maximum: int | None = None) -> Callable[[str], int]:
    """An argparse ``type=``: an integer in ``minimum..maximum`` (else a usage error, exit 2)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            span = f"at least {minimum}" if maximum is None else f"{minimum}..{maximum}"
            raise argparse.ArgumentTypeError(f"must be {span}, got {value}")
        return value

    return parse


def float_above(bound: float) -> Callable[[str], float]:
    """An argparse ``type=``: a number > ``bound`` (else a usage error, exit 2)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not value > bound or not math.isfinite(value):
            raise argparse.ArgumentTypeError(
                f"must be a finite number greater than {bound:g}, got {text}"
            )
        return value

    return parse


class Progress(Protocol):
    """What the commands use of a tqdm bar."""

    total: float | None
    n: float

    def update(self, n: float = 1) -> bool | None: ...

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None: ...

    def refresh(self) -> None: ...

    def close(self) -> None: ...


def stderr_is_interactive() -> bool:
    """True when stderr is a terminal (read at call time: tests swap sys.stderr)."""
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty is not None and isatty())


def progress_bar(
    total: int, desc: str, *, quiet: bool = False, unit: str = "it", min_total: int = 0
) -> Progress:
    """A tqdm bar on stderr, silent when ``quiet``, when stderr is not a terminal,
    or when ``total`` is below ``min_total`` (too short to be worth a bar).

    A disabled bar accepts every call and writes nothing.
    """
    enabled = not quiet and total >= min_total and stderr_is_interactive()
    bar: Progress = tqdm(
        total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, disable=not enabled
    )
    return bar
