"""The LSL configuration that keeps ``serve --lsl`` on this machine (no ``--allow-remote``).

liblsl reads one configuration per process at its first use; the LSL sink
and the Markers-stream source (``--lsl-markers``) both call
:func:`use_local_lsl_config` before that.
"""

from __future__ import annotations

import os
import tempfile

__all__ = ["LOCAL_LSL_CONFIG", "use_local_lsl_config"]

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
    ``LSLAPICFG`` the operator set is kept.

    Returns
    -------
    note : str
        What was done, for the status line.
    path : str or None
        The file written (the sink removes it when it closes), or None.
    """
    if os.environ.get("LSLAPICFG"):
        return f"LSLAPICFG={os.environ['LSLAPICFG']} (kept)", None
    fd, path = tempfile.mkstemp(prefix="facestream-lsl-", suffix=".cfg")
    with os.fdopen(fd, "w") as f:
        f.write(LOCAL_LSL_CONFIG)
    os.environ["LSLAPICFG"] = path
    return f"local-only LSL config {path}", path
