"""The LSL configuration that keeps ``serve --lsl`` on this machine (no ``--allow-remote``).

liblsl reads one configuration per process at its first use; the LSL sink
calls :func:`use_local_lsl_config` before that (a test or benchmark that
makes its own outlets or inlets calls it too). The file is needed only until
liblsl has read it (and by child processes that inherit ``LSLAPICFG``):
:func:`release_local_lsl_config` removes it, and whatever is not released
by then is removed when the process exits (``atexit``: a normal exit, an
uncaught exception, ``sys.exit``; ``serve`` stops on SIGINT and SIGTERM and
closes its sink). A process killed by a signal it does not handle (SIGKILL,
or SIGTERM outside ``serve``) runs no exit code and leaves its file behind.

Several users in one process (two sinks, a sink and a Markers source, a
test's own inlet) share one file: each :func:`use_local_lsl_config` counts
one more user and each release one fewer, and the file goes with its last
user. Without the count, the first user to close removed the file and
``LSLAPICFG`` while another had not yet made its first outlet, and that one
then read liblsl's default (LAN) configuration.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import tempfile

__all__ = ["LOCAL_LSL_CONFIG", "release_local_lsl_config", "use_local_lsl_config"]

LOCAL_LSL_CONFIG = """\
; written by facestream serve (no --allow-remote): keep LSL on this machine
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
ListenAddress = 127.0.0.1
; liblsl reads KnownPeers from [lab]; under [multicast] it was ignored, and a
; liblsl 1.17 resolver (LabRecorder's) then found only a process's newest outlet
[lab]
KnownPeers = {127.0.0.1}
"""

_written: dict[str, tuple[int, int]] = {}
"""Files written and not yet released: (writer's pid, users not yet released).

Removed at the writer's exit whatever the count."""


def use_local_lsl_config() -> tuple[str, str | None]:
    """Point liblsl at a configuration that keeps the stream on this machine.

    liblsl reads its configuration once, from the file named by the
    ``LSLAPICFG`` environment variable (or ``lsl_api.cfg`` files), at its
    first use in the process. Without ``--allow-remote`` facestream writes
    :data:`LOCAL_LSL_CONFIG` to a private file and names it there: stream
    discovery is answered on 127.0.0.1 only (``ResolveScope = machine``,
    ``ListenAddress``), IPv6 is off, and the only known peer is this machine.
    liblsl 1.18 still binds its data ports (TCP and UDP, 16572 and up) on all
    interfaces (docs/service.md says so and how to firewall them). A
    ``LSLAPICFG`` the operator set (or a parent process) is kept and never
    removed. If ``LSLAPICFG`` names a file this process wrote and has not
    released, that file is shared: the caller becomes one more user of it.

    Returns
    -------
    note : str
        What was done, for the status line.
    path : str or None
        The file written, or None. Pass it to :func:`release_local_lsl_config`
        once liblsl has read it (the sink does when it closes); the file is
        removed when its last user releases it, at the latest when the
        process exits. A shared file is returned to each of its users.
    """
    named = os.environ.get("LSLAPICFG")
    if named:
        pid, users = _written.get(named, (None, 0))
        if pid != os.getpid():  # the operator's, or a parent's (a forked child)
            return f"LSLAPICFG={named} (kept)", None
        _written[named] = (pid, users + 1)
        return f"local-only LSL config {named}", named
    fd, path = tempfile.mkstemp(prefix="facestream-lsl-", suffix=".cfg")
    _written[path] = (os.getpid(), 1)  # before the write: a failed write is removed at exit too
    with os.fdopen(fd, "w") as f:
        f.write(LOCAL_LSL_CONFIG)
    os.environ["LSLAPICFG"] = path
    return f"local-only LSL config {path}", path


def release_local_lsl_config(path: str | None) -> None:
    """Count one user of a file :func:`use_local_lsl_config` gave out as gone.

    The last user removes the file, and ``LSLAPICFG`` if it names it (liblsl
    read the file at its first use in the process and does not read it
    again). While another user may still make its first outlet or inlet the
    file stays, or that one would read liblsl's default configuration.
    None (nothing was written), a path released by all its users and a file
    another process wrote are no-ops; each user releases once.
    """
    if path is None:
        return
    pid, users = _written.get(path, (None, 0))
    if pid != os.getpid():  # released before, or a parent's file (a forked child)
        return
    if users > 1:
        _written[path] = (pid, users - 1)
        return
    _written.pop(path, None)
    with contextlib.suppress(OSError):
        os.unlink(path)
    if os.environ.get("LSLAPICFG") == path:
        del os.environ["LSLAPICFG"]


@atexit.register
def _release_at_exit() -> None:
    # A forked child that exits through atexit must not take its parent's file.
    for path, (pid, _users) in list(_written.items()):
        if pid == os.getpid():
            _written[path] = (pid, 1)  # every user goes with the process
            release_local_lsl_config(path)
