"""Read the test vectors out of ``docs/protocol.md`` (so tests and spec cannot drift).

A vector is a fenced block whose info string is ``vector``, ``log-vector``,
``osc-vector`` or ``stream-vector``, holding ``key: value`` lines; ``marker:``,
``chunk:`` and ``event:`` lines repeat.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

SPEC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
_BLOCK = re.compile(r"^```(vector|log-vector|osc-vector|stream-vector)\n(.*?)^```", re.S | re.M)
_REPEATED = ("chunk", "event")


def _number(text: str) -> float:
    return math.nan if text == "nan" else float(text)


def load_vectors(kind: str) -> dict[str, dict[str, Any]]:
    """All vectors of one kind, by name: scalar keys as str, ``markers`` as a list."""
    text = SPEC.read_text(encoding="utf-8")
    out: dict[str, dict[str, Any]] = {}
    for block_kind, body in _BLOCK.findall(text):
        if block_kind != kind:
            continue
        vec: dict[str, Any] = {"markers": [], **{key: [] for key in _REPEATED}}
        for line in body.strip().splitlines():
            key, _, value = line.partition(":")
            value = value.strip()
            if key == "marker":
                mid, x, y, z = value.split()
                vec["markers"].append((int(mid), (_number(x), _number(y), _number(z))))
            elif key in _REPEATED:
                vec[key].append(value)
            else:
                vec[key.strip()] = value
        out[vec["name"]] = vec
    return out


def floats(text: str) -> list[float]:
    return [_number(t) for t in text.split()]


def stream_bytes(text: str) -> bytes:
    """The bytes of a ``chunk:`` line: hex tokens, or ``hh*n`` for byte hh n times."""
    out = bytearray()
    for token in text.split():
        byte, star, count = token.partition("*")
        out += bytes.fromhex(byte) * int(count) if star else bytes.fromhex(token)
    return bytes(out)
