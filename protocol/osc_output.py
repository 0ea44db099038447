"""OSC output: the messages a reconstructed frame becomes, for one layout.

``docs/protocol.md`` section 3 is normative. :class:`OscFrameEncoder` builds
the address strings, type tags and message heads of its layout once, at
construction, so that a frame only packs numbers; :meth:`OscFrameEncoder.encode_batch`
packs a whole batch of frames with one numpy conversion per field.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import LocalProtocolError
from .osc_records import _column, _payload_bytes, _Records, _vector, pack_bundles
from .osc_wire import (
    _BUNDLE_OVERHEAD,
    DEFAULT_MAX_DATAGRAM_BYTES,
    _check_address,
    _timetag,
    osc_string,
)

__all__ = ["FRAME_NUMBER_MODES", "OscFrameEncoder", "OscOutputLayout", "encode_osc_event"]

FRAME_NUMBER_MODES = ("int", "split", "string")
"""How ``/face/frame`` may carry the frame number (:attr:`OscOutputLayout.frame_number`)."""
_FRAME_DIGITS = 10
"""Decimal digits of the ``string`` mode: the largest u32, 4294967295, has ten."""
_DIGIT_SCALES = 10 ** np.arange(_FRAME_DIGITS - 1, -1, -1, dtype=np.int64)

_WIRE_FLAGS = 0x7FFFFFFF
"""The bits of the flags that the ``/frame`` message carries: all of them.

The frame state (:mod:`facestream.protocol.frame_flags`: filled, held, head
pose valid or lost, the unobserved count) is composed by the caller with
:func:`facestream.protocol.frame_flags.wire_flags` (the service does it once
per batch, for OSC, LSL and the web console alike); every encoder masks with
this, so it is the one place that decides what goes on the wire.
"""
_RECORDS_MIN_FRAMES = 8
"""Batches this size or larger are packed as records; smaller ones frame by
frame, because packing records costs a fixed ~20 µs (measured: a batch of one
as records is ~4x slower than :meth:`OscFrameEncoder.encode`)."""


@dataclass(frozen=True, slots=True)
class OscOutputLayout:
    """Which OSC messages a frame becomes.

    Parameters
    ----------
    markers : {"compact", "per_marker", "none"}
        ``compact``: one ``/face/markers`` message with 3n floats;
        ``per_marker``: ``/face/marker/<name> fff`` per marker; ``none``: no
        marker positions (the features-only layout).
    features : bool
        Send ``/face/features ffff``.
    head : bool
        Send ``/face/head`` (7 f) whenever the head pose is known.
    regions : bool
        Send ``/face/regions`` (3k f): the driver markers' displacements.
    frame : bool
        Send ``/face/frame ii``.
    bundle : bool
        Wrap each frame's messages in a bundle (timetag = capture time).
        ``False``: one message per datagram, for receivers without bundles.
    prefix : str
        Address prefix, default ``"/face"``.
    max_datagram_bytes : int
        Largest datagram the encoder emits (default 1472).
    frame_number : {"int", "split", "string"}
        How ``/face/frame`` carries the frame number: ``int`` (``ii``: the
        u32's bits as int32, then the flags), ``split`` (``iii``: the high
        and the low 16 bits, then the flags) or ``string`` (``si``: ten
        decimal digits, zero-padded, then the flags). Pd and Max hold numbers
        as 32-bit floats, exact only up to 2**24; both halves, and the digits,
        stay exact.
    """

    markers: Literal["compact", "per_marker", "none"] = "compact"
    features: bool = True
    head: bool = True
    regions: bool = False
    frame: bool = True
    bundle: bool = True
    prefix: str = "/face"
    max_datagram_bytes: int = DEFAULT_MAX_DATAGRAM_BYTES
    frame_number: Literal["int", "split", "string"] = "int"

    def __post_init__(self) -> None:
        if self.markers not in ("compact", "per_marker", "none"):
            raise LocalProtocolError(
                f"markers must be 'compact', 'per_marker' or 'none', got {self.markers!r}"
            )
        if self.frame_number not in FRAME_NUMBER_MODES:
            raise LocalProtocolError(
                f"frame_number must be one of {', '.join(FRAME_NUMBER_MODES)}, "
                f"got {self.frame_number!r}"
            )
        _check_address(self.prefix)
        if self.max_datagram_bytes < 128:
            raise LocalProtocolError("max_datagram_bytes must be at least 128")

    @classmethod
    def compact(cls, **kw: object) -> OscOutputLayout:
        """The default layout: frame, markers, features, head."""
        return cls(markers="compact", **kw)  # type: ignore[arg-type]

    @classmethod
    def per_marker(cls, **kw: object) -> OscOutputLayout:
        """One ``fff`` message per marker, named by the layout's marker names."""
        return cls(markers="per_marker", **kw)  # type: ignore[arg-type]

    @classmethod
    def features_only(cls, **kw: object) -> OscOutputLayout:
        """Only ``/face/frame`` and ``/face/features`` (and head when known)."""
        return cls(markers="none", **kw)  # type: ignore[arg-type]


class _FloatsMessage:
    """A message whose arguments are a fixed number of floats, prebuilt."""

    __slots__ = ("address", "count", "head", "size")

    def __init__(self, address: str, count: int) -> None:
        self.address = address
        self.count = count
        self.head = osc_string(address) + osc_string("," + "f" * count)
        self.size = len(self.head) + 4 * count

    def encode(self, values: NDArray[np.float64]) -> bytes:
        return self.head + values.astype(">f4").tobytes()


class OscFrameEncoder:
    """Encode reconstructed frames as OSC datagrams for one layout.

    Parameters
    ----------
    layout : OscOutputLayout
        Which messages to send.
    marker_names : sequence of str
        Names of the n output markers in layout order (used for per-marker
        addresses and to fix n).
    n_regions : int, optional
        k, the number of region driver markers (for ``/face/regions``).

    Raises
    ------
    LocalProtocolError
        If a marker name cannot be part of an OSC address.

    Examples
    --------
    >>> enc = OscFrameEncoder(OscOutputLayout(), ["A", "B"])
    >>> dgrams = enc.encode(1, np.zeros((2, 3)), timetag=1_700_000_000.0)
    >>> len(dgrams), dgrams[0][:8]
    (1, b'#bundle\\x00')
    """

    def __init__(
        self, layout: OscOutputLayout, marker_names: Sequence[str], *, n_regions: int = 0
    ) -> None:
        self.layout = layout
        self.marker_names = tuple(marker_names)
        self.n_markers = len(self.marker_names)
        self.n_regions = int(n_regions)
        if self.n_regions < 0:
            raise LocalProtocolError("n_regions must be >= 0")
        if layout.regions and self.n_regions == 0:
            raise LocalProtocolError("layout sends /regions but n_regions is 0")
        p = layout.prefix
        mode = layout.frame_number
        frame_tags = {"int": ",ii", "split": ",iii", "string": ",si"}[mode]
        self._frame_head = osc_string(p + "/frame") + osc_string(frame_tags)
        self._frame_struct = struct.Struct(">Ii")
        self._markers = _FloatsMessage(p + "/markers", 3 * self.n_markers)
        self._features = _FloatsMessage(p + "/features", 4)
        self._head = _FloatsMessage(p + "/head", 7)
        self._regions = _FloatsMessage(p + "/regions", 3 * self.n_regions)
        self._per_marker: list[bytes] = []
        if layout.markers == "per_marker":
            for name in self.marker_names:
                if not name or "/" in name:
                    raise LocalProtocolError(f"marker name {name!r} cannot be an OSC address part")
                address = f"{p}/marker/{name}"
                _check_address(address)
                self._per_marker.append(osc_string(address) + osc_string(",fff"))
        limit = layout.max_datagram_bytes - (_BUNDLE_OVERHEAD + 4 if layout.bundle else 0)
        if self._per_marker and max(len(h) for h in self._per_marker) + 12 > limit:
            raise LocalProtocolError("a per-marker message does not fit in max_datagram_bytes")
        self._limit = limit
        # encode_batch packs frames as fixed-size numpy records when no
        # message is split into chunks and, with bundles, the largest frame
        # (every optional message present) is one datagram.
        every = self._messages(features=layout.features, head=layout.head, regions=layout.regions)
        largest = _BUNDLE_OVERHEAD + sum(4 + len(h) + _payload_bytes(f) for h, f in every)
        self._batch_records = not (
            (layout.markers == "compact" and self._markers.size > limit)
            or (layout.regions and self._regions.size > limit)
            or (layout.bundle and largest > layout.max_datagram_bytes)
        )
        self._records: dict[tuple[bool, bool, bool], _Records] = {}

    def encode(
        self,
        frame_number: int,
        positions_mm: ArrayLike,
        *,
        timetag: int | float,
        flags: int = 0,
        features_mm: ArrayLike | None = None,
        head_pose: ArrayLike | None = None,
        regions_mm: ArrayLike | None = None,
    ) -> list[bytes]:
        """Encode one frame.

        Parameters
        ----------
        frame_number : int
            u32 frame counter (sent as the int32 with the same bits).
        positions_mm : array_like, shape (n_markers, 3)
            All markers, layout order, head coordinates, mm.
        timetag : int or float
            Capture time: ``int`` = NTP u64 timetag, ``float`` = unix seconds.
            Must not be in the future (the caller clamps it to now).
        flags : int, optional
            The frame's flags (non-negative int32,
            :mod:`facestream.protocol.frame_flags`).
        features_mm : array_like, shape (4,), optional
            Lip aperture, lip width, jaw opening, lip protrusion (mm); sent
            when the layout includes features and this is given.
        head_pose : array_like, shape (7,), optional
            x, y, z (mm), qw, qx, qy, qz; ``None`` when unknown (not sent).
        regions_mm : array_like, shape (n_regions, 3), optional
            Driver-marker displacements; sent when the layout includes regions.

        Returns
        -------
        list of bytes
            Datagrams, each at most ``max_datagram_bytes``; one in the default
            layout.
        """
        lay = self.layout
        tt = _timetag(timetag)
        if not 0 <= frame_number <= 0xFFFFFFFF:
            raise LocalProtocolError(f"frame_number {frame_number} is outside u32")
        if not 0 <= flags < 1 << 31:
            raise LocalProtocolError(f"flags {flags} must be a non-negative int32")
        msgs: list[bytes] = []
        if lay.frame:
            if lay.frame_number == "int":
                frame_args = self._frame_struct.pack(frame_number, flags & _WIRE_FLAGS)
            else:
                frame_args = _frame_number_args(lay.frame_number, frame_number, flags)
            msgs.append(self._frame_head + frame_args)
        split: list[tuple[_FloatsMessage, NDArray[np.float64]]] = []
        if lay.markers != "none":
            pos = np.asarray(positions_mm, dtype=np.float64)
            if pos.shape != (self.n_markers, 3):
                raise LocalProtocolError(
                    f"positions_mm has shape {pos.shape}, expected ({self.n_markers}, 3)"
                )
            if lay.markers == "compact":
                if self._markers.size > self._limit:
                    split.append((self._markers, pos))
                else:
                    msgs.append(self._markers.encode(pos))
            else:
                data = pos.astype(">f4").tobytes()
                msgs.extend(h + data[12 * j : 12 * j + 12] for j, h in enumerate(self._per_marker))
        if lay.features and features_mm is not None:
            msgs.append(self._features.encode(_vector(features_mm, (4,), "features_mm")))
        if lay.head and head_pose is not None:
            msgs.append(self._head.encode(_vector(head_pose, (7,), "head_pose")))
        if lay.regions and regions_mm is not None:
            reg = _vector(regions_mm, (self.n_regions, 3), "regions_mm")
            if self._regions.size > self._limit:
                split.append((self._regions, reg))
            else:
                msgs.append(self._regions.encode(reg))
        for template, values in split:
            msgs.extend(self._chunks(template, frame_number, values))
        if not lay.bundle:
            return msgs
        return pack_bundles(tt, msgs, lay.max_datagram_bytes)

    def encode_batch(
        self,
        frame_numbers: ArrayLike,
        positions_mm: ArrayLike,
        *,
        timetags_s: ArrayLike,
        flags: ArrayLike,
        features_mm: ArrayLike | None = None,
        head_poses: ArrayLike | None = None,
        head_valid: ArrayLike | None = None,
        regions_mm: ArrayLike | None = None,
    ) -> list[list[bytes]]:
        """Encode consecutive frames: the datagrams :meth:`encode` gives, frame by frame.

        The prebuilt message heads are laid out once per batch as numpy
        records and each field of the whole batch is converted to big-endian
        in one assignment. Small batches, and layouts that split a frame over
        datagrams, are encoded frame by frame.

        Parameters
        ----------
        frame_numbers : array_like of int, shape (n_frames,)
            u32 frame counters.
        positions_mm : array_like, shape (n_frames, n_markers, 3)
            All markers, layout order, head coordinates, mm.
        timetags_s : array_like of float, shape (n_frames,)
            Capture times, unix seconds (never in the future).
        flags : array_like of int, shape (n_frames,)
            The frames' flags (non-negative int32,
            :mod:`facestream.protocol.frame_flags`).
        features_mm : array_like, shape (n_frames, 4), optional
            Sent when the layout includes features and this is given.
        head_poses : array_like, shape (n_frames, 7), optional
            x, y, z (mm), qw, qx, qy, qz; sent where ``head_valid`` (all
            frames when that is None) and the layout includes the head.
        head_valid : array_like of bool, shape (n_frames,), optional
            Which head poses are known.
        regions_mm : array_like, shape (n_frames, n_regions, 3), optional
            Sent when the layout includes regions and this is given.

        Returns
        -------
        list of list of bytes
            The datagrams of each frame, in order.
        """
        lay = self.layout
        numbers = _column(frame_numbers, "frame_numbers", np.int64)
        n = numbers.shape[0]
        times = _column(timetags_s, "timetags_s", np.float64, n)
        flag_values = _column(flags, "flags", np.int64, n)
        pos = np.asarray(positions_mm, dtype=np.float64)
        if lay.markers != "none" and pos.shape != (n, self.n_markers, 3):
            raise LocalProtocolError(
                f"positions_mm has shape {pos.shape}, expected ({n}, {self.n_markers}, 3)"
            )
        features = None
        if lay.features and features_mm is not None:
            features = _vector(features_mm, (n, 4), "features_mm")
        heads = None
        if lay.head and head_poses is not None:
            heads = _vector(head_poses, (n, 7), "head_poses")
        valid = None if head_valid is None else _column(head_valid, "head_valid", np.bool_, n)
        regions = None
        if lay.regions and regions_mm is not None:
            regions = _vector(regions_mm, (n, self.n_regions, 3), "regions_mm")
        if not self._batch_records or n < _RECORDS_MIN_FRAMES:
            # encode() checks each frame's numbers itself.
            send_head = [True] * n if valid is None or heads is None else valid.tolist()
            return [
                self.encode(
                    number,
                    pos[i] if lay.markers != "none" else (),
                    timetag=t,
                    flags=f,
                    features_mm=None if features is None else features[i],
                    head_pose=heads[i] if heads is not None and send_head[i] else None,
                    regions_mm=None if regions is None else regions[i],
                )
                for i, (number, t, f) in enumerate(
                    zip(numbers.tolist(), times.tolist(), flag_values.tolist(), strict=True)
                )
            ]
        if not (numbers.min() >= 0 and numbers.max() <= 0xFFFFFFFF):
            bad = numbers[(numbers < 0) | (numbers > 0xFFFFFFFF)][0]
            raise LocalProtocolError(f"frame_number {bad} is outside u32")
        if not (flag_values.min() >= 0 and flag_values.max() < 1 << 31):
            bad = flag_values[(flag_values < 0) | (flag_values >= 1 << 31)][0]
            raise LocalProtocolError(f"flags {bad} must be a non-negative int32")
        if valid is None:
            valid = np.ones(n, dtype=bool)
        columns: dict[str, NDArray[np.generic]] = {}
        if lay.bundle:
            columns["ntp"] = np.array([_timetag(t) for t in times.tolist()], dtype=np.uint64)
        if lay.frame:
            if lay.frame_number == "int":
                columns["frame_number"] = numbers
            elif lay.frame_number == "split":
                columns["frame_high"] = numbers >> 16
                columns["frame_low"] = numbers & 0xFFFF
            else:  # ten ASCII digits per frame, all frames at once
                digits = (numbers[:, None] // _DIGIT_SCALES) % 10 + ord("0")
                columns["frame_digits"] = digits.astype(np.uint8)
            columns["flags"] = flag_values & _WIRE_FLAGS
        if lay.markers == "compact":
            columns["markers"] = pos.reshape(n, 3 * self.n_markers)
        elif lay.markers == "per_marker":
            for j in range(self.n_markers):
                columns[f"m{j}"] = pos[:, j]
        if features is not None:
            columns["features"] = features
        if regions is not None:
            columns["regions"] = regions.reshape(n, 3 * self.n_regions)
        if heads is None or not valid.any():
            return self._records_for(features is not None, False, regions is not None).encode(
                columns, n
            )
        columns["head"] = heads
        if valid.all():
            return self._records_for(features is not None, True, regions is not None).encode(
                columns, n
            )
        out: list[list[bytes]] = [[] for _ in range(n)]
        for with_head in (True, False):
            rows = np.flatnonzero(valid == with_head)
            part = {k: v[rows] for k, v in columns.items() if with_head or k != "head"}
            records = self._records_for(features is not None, with_head, regions is not None)
            for i, datagrams in zip(rows.tolist(), records.encode(part, rows.size), strict=True):
                out[i] = datagrams
        return out

    def _messages(
        self, *, features: bool, head: bool, regions: bool
    ) -> list[tuple[bytes, list[tuple[str, np.dtype[np.generic]]]]]:
        """The messages of one frame in :meth:`encode`'s order: prebuilt head, number fields."""
        lay = self.layout
        f4 = np.dtype(">f4")
        msgs: list[tuple[bytes, list[tuple[str, np.dtype[np.generic]]]]] = []
        if lay.frame:
            number_fields: list[tuple[str, np.dtype[np.generic]]] = {
                "int": [("frame_number", np.dtype(">u4"))],
                "split": [("frame_high", np.dtype(">u4")), ("frame_low", np.dtype(">u4"))],
                # The string's NUL padding is never assigned: the template's zeros.
                "string": [
                    ("frame_digits", np.dtype((np.uint8, (_FRAME_DIGITS,)))),
                    ("frame_pad", np.dtype("V2")),
                ],
            }[lay.frame_number]
            msgs.append((self._frame_head, [*number_fields, ("flags", np.dtype(">i4"))]))
        if lay.markers == "compact":
            msgs.append((self._markers.head, [("markers", np.dtype((f4, (3 * self.n_markers,))))]))
        elif lay.markers == "per_marker":
            msgs.extend(
                (h, [(f"m{j}", np.dtype((f4, (3,))))]) for j, h in enumerate(self._per_marker)
            )
        if features:
            msgs.append((self._features.head, [("features", np.dtype((f4, (4,))))]))
        if head:
            msgs.append((self._head.head, [("head", np.dtype((f4, (7,))))]))
        if regions:
            msgs.append((self._regions.head, [("regions", np.dtype((f4, (3 * self.n_regions,))))]))
        return msgs

    def _records_for(self, features: bool, head: bool, regions: bool) -> _Records:
        key = (features, head, regions)
        records = self._records.get(key)
        if records is None:
            messages = self._messages(features=features, head=head, regions=regions)
            records = self._records[key] = _Records(messages, bundle=self.layout.bundle)
        return records

    def _chunks(
        self, template: _FloatsMessage, frame_number: int, values: NDArray[np.float64]
    ) -> list[bytes]:
        address = template.address + "/chunk"
        head_bytes = len(osc_string(address))
        total = values.shape[0]
        # Largest m with address + tags(",iii" + 3m "f") + 12 + 12m <= limit.
        m = max(1, (self._limit - head_bytes - 12 - 8) // 15)
        while (
            m > 1 and head_bytes + len(osc_string(",iii" + "fff" * m)) + 12 + 12 * m > self._limit
        ):
            m -= 1
        out = []
        for start in range(0, total, m):
            part = values[start : start + m]
            tags = osc_string(",iii" + "fff" * part.shape[0])
            ints = struct.pack(">Iii", frame_number, start, total)
            out.append(osc_string(address) + tags + ints + part.astype(">f4").tobytes())
        return out


def _frame_number_args(mode: str, frame_number: int, flags: int) -> bytes:
    """The ``/face/frame`` arguments of the ``split`` and ``string`` modes."""
    if mode == "split":
        return struct.pack(">IIi", frame_number >> 16, frame_number & 0xFFFF, flags & _WIRE_FLAGS)
    return osc_string(f"{frame_number:0{_FRAME_DIGITS}d}") + struct.pack(">i", flags & _WIRE_FLAGS)


def encode_osc_event(text: str, *, prefix: str = "/face") -> bytes:
    """``/face/event s``: an experiment annotation forwarded to the OSC receivers.

    The string is UTF-8 (ASCII for an ASCII annotation, as OSC 1.0 has it),
    NUL-terminated and padded to a multiple of 4 bytes.

    Raises
    ------
    LocalProtocolError
        The text holds a NUL, or the prefix is not a valid address.
    """
    address = prefix + "/event"
    _check_address(address)
    raw = text.encode("utf-8")
    if b"\x00" in raw:
        raise LocalProtocolError(f"an OSC event cannot contain NUL: {text!r}")
    return osc_string(address) + osc_string(",s") + raw + b"\x00" * (4 - len(raw) % 4)
