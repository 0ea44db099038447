"""protocol/ is sans-IO: importing all of it loads no IO or GUI module."""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("serial", "asyncio", "socket", "selectors", "moderngl", "pythonosc", "threading")

SCRIPT = """
import json, sys
before = set(sys.modules)
import protocol, protocol.cobs, protocol.errors, protocol.features, protocol.frames
import protocol.marker_packet, protocol.osc, protocol.replay_log, protocol.sequence
import protocol.stream
print(json.dumps(sorted(set(sys.modules) - before)))
"""


def test_importing_protocol_loads_no_io_modules() -> None:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True
    ).stdout
    loaded = json.loads(out)
    assert "protocol.stream" in loaded
    bad = [m for m in loaded if m.split(".")[0] in FORBIDDEN]
    assert bad == []


def test_public_names() -> None:
    import protocol

    for name in protocol.__all__:
        assert hasattr(protocol, name), name
    assert "never" in (protocol.__doc__ or "")
