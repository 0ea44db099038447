"""OSC output records: a batch of frames of one fixed layout packed as numpy records.

:class:`facestream.protocol.osc_output.OscFrameEncoder` builds the message
heads of its layout once; this module lays them out as one numpy record per
frame (the heads as constant bytes, the numbers as big-endian fields), so a
batch is packed with one conversion per field instead of one ``struct`` call
per message. It also holds the small input checks and the bundle packer the
encoder shares with it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import LocalProtocolError
from .osc_wire import _BUNDLE_OVERHEAD, _BUNDLE_TAG, _pack_u32, _pack_u64

__all__ = ["pack_bundles"]


def _payload_bytes(fields: list[tuple[str, np.dtype[np.generic]]]) -> int:
    return sum(dtype.itemsize for _, dtype in fields)


class _Records:
    """Frames of one fixed layout as numpy records: heads prebuilt, numbers per field.

    A record is a frame's bytes exactly as :meth:`OscFrameEncoder.encode`
    joins them: with bundles ``#bundle``, the timetag, then per message its
    u32 size and the message; without, the messages one after the other,
    each a datagram of its own.
    """

    __slots__ = ("dtype", "template", "spans")

    def __init__(
        self, messages: list[tuple[bytes, list[tuple[str, np.dtype[np.generic]]]]], *, bundle: bool
    ) -> None:
        fields: list[tuple[str, np.dtype[np.generic]]] = []
        template = bytearray()
        self.spans: list[tuple[int, int]] = []

        def constant(data: bytes) -> None:
            fields.append((f"_c{len(fields)}", np.dtype(f"V{len(data)}")))
            template.extend(data)

        if bundle:
            constant(_BUNDLE_TAG)
            fields.append(("ntp", np.dtype(">u8")))
            template.extend(bytes(8))
        for head, numbers in messages:
            start = len(template)
            constant((_pack_u32(len(head) + _payload_bytes(numbers)) if bundle else b"") + head)
            for name, dtype in numbers:
                fields.append((name, dtype))
                template.extend(bytes(dtype.itemsize))
            self.spans.append((start, len(template)))
        if bundle:
            self.spans = [(0, len(template))]
        self.dtype = np.dtype(fields)
        self.template = np.frombuffer(bytes(template), dtype=self.dtype)

    def encode(self, columns: dict[str, NDArray[np.generic]], n: int) -> list[list[bytes]]:
        """The datagrams of ``n`` frames whose numbers are ``columns`` (name -> (n, ...))."""
        records = np.empty(n, dtype=self.dtype)
        records[...] = self.template
        for name, values in columns.items():
            records[name] = values  # one conversion to big-endian for the whole batch
        data = records.tobytes()
        size = self.dtype.itemsize
        spans = self.spans
        if len(spans) == 1:
            return [[data[i : i + size]] for i in range(0, n * size, size)]
        return [[data[i + a : i + b] for a, b in spans] for i in range(0, n * size, size)]


def _column(
    values: ArrayLike, name: str, dtype: type[np.generic], n: int | None = None
) -> NDArray[Any]:
    if (
        type(values) is np.ndarray
        and values.dtype == dtype
        and values.ndim == 1
        and (n is None or values.shape[0] == n)
    ):
        return values  # the service's own arrays: nothing to check or convert
    arr = np.asarray(values)
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
        want = "(n_frames,)" if n is None else f"({n},)"
        raise LocalProtocolError(f"{name} has shape {arr.shape}, expected {want}")
    if arr.size and not np.can_cast(arr.dtype, dtype, casting="same_kind"):
        raise LocalProtocolError(f"{name} must be {np.dtype(dtype).name}, got {arr.dtype}")
    return arr.astype(dtype, copy=False)


def _vector(values: ArrayLike, shape: tuple[int, ...], name: str) -> NDArray[np.float64]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != shape:
        raise LocalProtocolError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr


def pack_bundles(timetag: int, msgs: list[bytes], max_bytes: int) -> list[bytes]:
    """Pack OSC messages into as few bundles of one timetag as fit ``max_bytes`` each.

    Parameters
    ----------
    timetag : int
        The bundles' OSC timetag (NTP 64-bit fixed point).
    msgs : list of bytes
        Encoded OSC messages, in order; none is split.
    max_bytes : int
        The largest datagram wanted. A bundle is closed before the message
        that would take it past this size; a single message bigger than the
        limit still gets a bundle of its own.

    Returns
    -------
    list of bytes
        The bundles, messages in their given order.

    Examples
    --------
    >>> len(pack_bundles(1, [b"/a\\x00\\x00,\\x00\\x00\\x00"] * 3, 16 + 3 * 12))
    1
    >>> len(pack_bundles(1, [b"/a\\x00\\x00,\\x00\\x00\\x00"] * 3, 16 + 2 * 12))
    2
    """
    head = _BUNDLE_TAG + _pack_u64(timetag)
    size = _BUNDLE_OVERHEAD + sum(len(m) for m in msgs) + 4 * len(msgs)
    if size <= max_bytes:
        parts = [head]
        for m in msgs:
            parts.append(_pack_u32(len(m)))
            parts.append(m)
        return [b"".join(parts)]
    out: list[bytes] = []
    current = [head]
    used = _BUNDLE_OVERHEAD
    for m in msgs:
        if used + 4 + len(m) > max_bytes and len(current) > 1:
            out.append(b"".join(current))
            current = [head]
            used = _BUNDLE_OVERHEAD
        current.append(_pack_u32(len(m)))
        current.append(m)
        used += 4 + len(m)
    out.append(b"".join(current))
    return out
