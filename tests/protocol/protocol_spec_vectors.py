"""Read the test vectors out of ``docs/protocol.md`` (so tests and spec cannot drift).

A vector is a fenced block whose info string is ``vector``, ``log-vector`` or
``osc-vector``, holding ``key: value`` lines; ``marker:`` lines repeat.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

SPEC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
_BLOCK = re.compile(r"^```(vector|log-vector|osc-vector)\n(.*?)^```", re.S | re.M)


def _number(text: str) -> float:
    return math.nan if text == "nan" else float(text)


def load_vectors(kind: str) -> dict[str, dict[str, Any]]:
    """All vectors of one kind, by name: scalar keys as str, ``markers`` as a list."""
    text = SPEC.read_text(encoding="utf-8")
    out: dict[str, dict[str, Any]] = {}
    for block_kind, body in _BLOCK.findall(text):
        if block_kind != kind:
            continue
        vec: dict[str, Any] = {"markers": []}
        for line in body.strip().splitlines():
            key, _, value = line.partition(":")
            value = value.strip()
            if key == "marker":
                mid, x, y, z = value.split()
                vec["markers"].append((int(mid), (_number(x), _number(y), _number(z))))
            else:
                vec[key.strip()] = value
        out[vec["name"]] = vec
    return out


def floats(text: str) -> list[float]:
    return [_number(t) for t in text.split()]
