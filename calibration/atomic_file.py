"""Atomic file creation: nothing is ever left half-written under its final name.

Every file the project writes for a user (C3D and TRC sessions, model files,
replay-log headers, reports) goes through here: the bytes are written to a
temporary file in the destination folder, optionally fsynced, given the usual
``rw-r--r--`` mode (``mkstemp`` creates 0600 files) and moved into place with
``os.replace``, which is atomic on POSIX within one file system. A crash
leaves either the old file or the new one, never a torn one.

Standard library only: the online service imports it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_path", "FILE_MODE"]

FILE_MODE = 0o644


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str = ".tmp", fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    For writers that insist on a file name (ezc3d). On an exception the
    temporary file is removed and ``path`` is untouched.
    """
    final = Path(path)
    folder = final.parent if str(final.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=suffix, dir=folder)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, payload: bytes, *, fsync: bool = True) -> None:
    """Write ``payload`` to ``path`` atomically (temporary file, then rename)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(payload)
