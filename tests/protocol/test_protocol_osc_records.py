"""pack_bundles: the one OSC bundle packer (the frame encoder and VMC use it)."""

from __future__ import annotations

import doctest

import facestream.protocol.osc_records as osc_records
from facestream.protocol.osc_records import pack_bundles
from facestream.protocol.osc_wire import _BUNDLE_OVERHEAD


def _messages(bundle: bytes) -> list[bytes]:
    assert bundle.startswith(b"#bundle\x00")
    out, at = [], _BUNDLE_OVERHEAD
    while at < len(bundle):
        size = int.from_bytes(bundle[at : at + 4], "big")
        out.append(bundle[at + 4 : at + 4 + size])
        at += 4 + size
    return out


def test_bundles_keep_the_order_and_the_size_limit() -> None:
    msgs = [b"/m\x00\x00,i\x00\x00" + i.to_bytes(4, "big") for i in range(10)]  # 12 bytes
    for max_bytes in (_BUNDLE_OVERHEAD + 16, _BUNDLE_OVERHEAD + 40, 10_000):
        bundles = pack_bundles(7, msgs, max_bytes)
        assert [m for b in bundles for m in _messages(b)] == msgs
        assert all(len(b) <= max_bytes for b in bundles)
        assert all(b[8:16] == (7).to_bytes(8, "big") for b in bundles)
    assert len(pack_bundles(7, msgs, 10_000)) == 1
    # A message bigger than the limit is never split or dropped: a bundle of its own.
    big = b"/big\x00\x00\x00\x00,\x00\x00\x00" + bytes(100)
    bundles = pack_bundles(7, [msgs[0], big, msgs[1]], _BUNDLE_OVERHEAD + 40)
    assert [_messages(b) for b in bundles] == [[msgs[0]], [big], [msgs[1]]]


def test_docstring_examples() -> None:
    assert doctest.testmod(osc_records).failed == 0
