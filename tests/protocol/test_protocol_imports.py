"""protocol/ is sans-IO: importing all of it loads no IO or GUI module."""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("serial", "asyncio", "socket", "selectors", "moderngl", "pythonosc", "threading")

SCRIPT = """
import json, pkgutil, importlib, sys
before = set(sys.modules)
import facestream.protocol as p
for info in pkgutil.iter_modules(p.__path__):
    importlib.import_module("facestream.protocol." + info.name)
print(json.dumps(sorted(set(sys.modules) - before)))
"""


def test_importing_protocol_loads_no_io_modules() -> None:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True
    ).stdout
    loaded = json.loads(out)
    assert "facestream.protocol.stream" in loaded
    bad = [m for m in loaded if m.split(".")[0] in FORBIDDEN]
    assert bad == []


def test_public_names() -> None:
    import facestream.protocol as protocol

    for name in protocol.__all__:
        assert hasattr(protocol, name), name
