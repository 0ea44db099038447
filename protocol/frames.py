"""The marker frame: what one device sample is, independent of any framing.

A :class:`MarkerFrame` is the event every decoder in this package produces and
every encoder consumes. It carries only the markers the device measured (the
model's selected markers, maybe plus head-fixed reference markers), each named
by its *layout id*, so the device never needs to know the model's order.

Frames validate themselves when built: the field ranges are exactly the ones
the version-1 packet can carry (``frame_number`` u32, ``device_time_us`` a
u64 below 2**63, at most 255 markers, ids u16 and unique). A frame that exists can therefore
always be encoded; encoding can only fail on a coordinate too large for f32.

NaN in a coordinate means "occluded". NaN never equals itself, so
``frame_a == frame_b`` is ``False`` whenever a marker is occluded even if both
frames came from the same bytes; use :func:`frames_equal` to compare frames
with NaN treated as equal to NaN.

A :class:`FrameRun` is the batch form of the same event: consecutive frames
that carry one marker set, as numpy arrays. The batch decoders
(:mod:`facestream.protocol.batch`) produce runs; a live packet is a run of one.
A :class:`CorruptFrame` is what every decoder reports instead of a frame
when the bytes are not a valid packet.

Decoders build frames and runs through ``_trusted`` constructors, which skip
the checks they have already made on the wire, because validation costs about
as much as decoding.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import CorruptReason, LocalProtocolError

__all__ = [
    "MAX_DEVICE_TIME_US",
    "MAX_MARKERS",
    "CorruptFrame",
    "FrameRun",
    "MarkerFrame",
    "Position",
    "frames_equal",
]

MAX_MARKERS = 255
"""Largest marker count a version-1 packet may carry."""
MAX_DEVICE_TIME_US = 2**63 - 1
"""Largest device time, µs: the u64 field's top bit is 0 (292,000 years from any epoch).

The service computes with device times as int64; a larger one would wrap
negative in a run and overflow in a single frame, so the decoders refuse it
(a corrupt packet) and :class:`MarkerFrame` does not build it."""
_U16_MAX = 0xFFFF
_U32_MAX = 0xFFFFFFFF

Position = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class MarkerFrame:
    """One sample of the streamed markers.

    Parameters
    ----------
    frame_number : int
        Device frame counter, u32 (0..4294967295). It wraps to 0 after
        4294967295; :class:`facestream.protocol.sequence.FrameSequenceTracker` tells wraps
        from gaps and resets.
    device_time_us : int
        Capture time on the device clock, microseconds, 0..2**63 - 1
        (:data:`MAX_DEVICE_TIME_US`; a u64 on the wire whose top bit is 0).
        Its epoch is the device's own (time since power-on is fine).
    marker_ids : tuple of int, length k
        Layout ids of the markers in this frame, unique, each in 0..65535.
        0 <= k <= 255.
    positions_mm : tuple of (float, float, float), length k
        x, y, z of each marker in mm (head coordinates unless the frame also
        carries head reference markers). NaN means occluded.

    Raises
    ------
    LocalProtocolError
        If a field is out of the range the packet can carry.

    Examples
    --------
    >>> f = MarkerFrame(7, 58_333, (36, 40), ((0.0, -56.0, 103.2), (0.0, -68.0, 101.3)))
    >>> f.positions_array().shape
    (2, 3)
    """

    frame_number: int
    device_time_us: int
    marker_ids: tuple[int, ...]
    positions_mm: tuple[Position, ...]

    def __post_init__(self) -> None:
        # Normalise what callers commonly pass (lists, numpy scalars) so that
        # equality and hashing behave, then check the wire ranges.
        try:
            frame_number = operator.index(self.frame_number)
            device_time_us = operator.index(self.device_time_us)
            ids = tuple(operator.index(i) for i in self.marker_ids)
        except TypeError as exc:
            raise LocalProtocolError(
                f"frame numbers, times and ids must be integers: {exc}"
            ) from None
        if not 0 <= frame_number <= _U32_MAX:
            raise LocalProtocolError(f"frame_number {frame_number} is outside u32 (0..{_U32_MAX})")
        if not 0 <= device_time_us <= MAX_DEVICE_TIME_US:
            raise LocalProtocolError(
                f"frame {frame_number}: device_time_us {device_time_us} is outside "
                f"0..2**63 - 1 ({MAX_DEVICE_TIME_US})"
            )
        positions: list[Position] = []
        for j, p in enumerate(self.positions_mm):
            try:
                x, y, z = p
                positions.append((float(x), float(y), float(z)))
            except (TypeError, ValueError):
                raise LocalProtocolError(
                    f"position {j} of frame {frame_number} is not three numbers: {p!r}"
                ) from None
        if len(ids) != len(positions):
            raise LocalProtocolError(
                f"frame {frame_number}: {len(ids)} marker ids but {len(positions)} positions"
            )
        if len(ids) > MAX_MARKERS:
            raise LocalProtocolError(
                f"frame {frame_number} has {len(ids)} markers; "
                f"a packet carries at most {MAX_MARKERS}"
            )
        if ids and (min(ids) < 0 or max(ids) > _U16_MAX):
            bad = [i for i in ids if not 0 <= i <= _U16_MAX]
            raise LocalProtocolError(f"frame {frame_number}: marker id(s) {bad} outside u16")
        if len(set(ids)) != len(ids):
            seen: set[int] = set()
            dups = sorted({i for i in ids if i in seen or seen.add(i)})  # type: ignore[func-returns-value]
            raise LocalProtocolError(f"frame {frame_number}: duplicate marker id(s) {dups}")
        object.__setattr__(self, "frame_number", frame_number)
        object.__setattr__(self, "device_time_us", device_time_us)
        object.__setattr__(self, "marker_ids", ids)
        object.__setattr__(self, "positions_mm", tuple(positions))

    @classmethod
    def _trusted(
        cls,
        frame_number: int,
        device_time_us: int,
        marker_ids: tuple[int, ...],
        positions_mm: tuple[Position, ...],
    ) -> MarkerFrame:
        """Build a frame without validation (decoders that already checked the wire)."""
        self = object.__new__(cls)
        # The slot descriptors' own setters bypass the frozen __setattr__ and
        # cost less than object.__setattr__ with a name lookup.
        _SET_FRAME_NUMBER(self, frame_number)
        _SET_DEVICE_TIME(self, device_time_us)
        _SET_IDS(self, marker_ids)
        _SET_POSITIONS(self, positions_mm)
        return self

    @classmethod
    def from_arrays(
        cls,
        frame_number: int,
        device_time_us: int,
        marker_ids: ArrayLike,
        positions_mm: ArrayLike,
    ) -> MarkerFrame:
        """Build a frame from numpy arrays.

        Parameters
        ----------
        frame_number : int
            u32 frame counter.
        device_time_us : int
            Capture time, microseconds, 0..2**63 - 1.
        marker_ids : array_like of int, shape (k,)
            Layout ids.
        positions_mm : array_like of float, shape (k, 3)
            Positions in mm, NaN = occluded.
        """
        ids = np.asarray(marker_ids)
        pos = np.asarray(positions_mm, dtype=np.float64)
        if ids.ndim != 1 or pos.shape != (ids.shape[0], 3):
            raise LocalProtocolError(
                f"frame {frame_number}: marker_ids shape {ids.shape} and positions_mm shape "
                f"{pos.shape} do not match (expected (k,) and (k, 3))"
            )
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise LocalProtocolError(f"frame {frame_number}: marker_ids must be integers")
        id_list: list[Any] = ids.tolist()
        pos_list: list[Any] = pos.tolist()
        return cls(frame_number, device_time_us, tuple(id_list), tuple(map(tuple, pos_list)))

    @property
    def n_markers(self) -> int:
        """k, the number of markers in the frame."""
        return len(self.marker_ids)

    def positions_array(self) -> NDArray[np.float64]:
        """Positions as a new array.

        Returns
        -------
        ndarray, shape (k, 3), float64
            Positions in mm, NaN = occluded.
        """
        return np.array(self.positions_mm, dtype=np.float64).reshape(len(self.marker_ids), 3)

    def ids_array(self) -> NDArray[np.int64]:
        """Marker ids as a new array of shape (k,), int64."""
        return np.array(self.marker_ids, dtype=np.int64).reshape(len(self.marker_ids))


_SET_FRAME_NUMBER = MarkerFrame.__dict__["frame_number"].__set__
_SET_DEVICE_TIME = MarkerFrame.__dict__["device_time_us"].__set__
_SET_IDS = MarkerFrame.__dict__["marker_ids"].__set__
_SET_POSITIONS = MarkerFrame.__dict__["positions_mm"].__set__


@dataclass(frozen=True, slots=True, eq=False)
class FrameRun:
    """Consecutive valid packets that carry one marker set, as arrays.

    Parameters
    ----------
    marker_ids : tuple of int, length k
        Layout ids of the markers, in stream order, unique.
    frame_numbers : ndarray of int64, shape (n_frames,)
        u32 device frame counters.
    device_times_us : ndarray of uint64, shape (n_frames,)
        Capture times on the device clock, microseconds, each at most
        :data:`MAX_DEVICE_TIME_US` (the decoders refuse larger ones).
    positions_mm : ndarray of float64, shape (n_frames, k, 3)
        x, y, z of each marker in mm; NaN (any bit pattern on the wire) = occluded.
    payload_index : ndarray of intp, shape (n_frames,)
        Index, in the decoder's input sequence, of the payload that completed
        each packet (the datagram, or the chunk holding the closing 0x00).
    packets : tuple of bytes, length n_frames
        The decoded packets (COBS removed), for recorders and tests.

    Notes
    -----
    Decoders hand out arrays that are not written to again; some are
    read-only views (``device_times_us`` of the packet bytes, a short
    ``payload_index`` of a shared range). Copy an array before writing to it.

    Raises
    ------
    LocalProtocolError
        If the shapes or dtypes do not match.
    """

    marker_ids: tuple[int, ...]
    frame_numbers: NDArray[np.int64]
    device_times_us: NDArray[np.uint64]
    positions_mm: NDArray[np.float64]
    payload_index: NDArray[np.intp]
    packets: tuple[bytes, ...]

    def __post_init__(self) -> None:
        n = self.frame_numbers.shape[0] if self.frame_numbers.ndim == 1 else -1
        k = len(self.marker_ids)
        checks = (
            (self.frame_numbers, (n,), np.int64, "frame_numbers"),
            (self.device_times_us, (n,), np.uint64, "device_times_us"),
            (self.positions_mm, (n, k, 3), np.float64, "positions_mm"),
            (self.payload_index, (n,), np.intp, "payload_index"),
        )
        for array, shape, dtype, name in checks:
            if array.shape != shape or array.dtype != dtype:
                raise LocalProtocolError(
                    f"FrameRun.{name} is {array.dtype}{array.shape}, expected "
                    f"{np.dtype(dtype)}{shape} (n_frames from frame_numbers, k from marker_ids)"
                )
        if len(self.packets) != n:
            raise LocalProtocolError(f"FrameRun has {len(self.packets)} packets for {n} frames")
        if len(set(self.marker_ids)) != k or k > MAX_MARKERS:
            raise LocalProtocolError(f"FrameRun marker_ids {self.marker_ids} repeat or exceed 255")

    @classmethod
    def _trusted(
        cls,
        marker_ids: tuple[int, ...],
        frame_numbers: NDArray[np.int64],
        device_times_us: NDArray[np.uint64],
        positions_mm: NDArray[np.float64],
        payload_index: NDArray[np.intp],
        packets: tuple[bytes, ...],
    ) -> FrameRun:
        """Build a run without validation (decoders that built the arrays themselves)."""
        self = object.__new__(cls)
        set_ids, set_numbers, set_times, set_positions, set_index, set_packets = _RUN_SETTERS
        set_ids(self, marker_ids)
        set_numbers(self, frame_numbers)
        set_times(self, device_times_us)
        set_positions(self, positions_mm)
        set_index(self, payload_index)
        set_packets(self, packets)
        return self

    @property
    def n_frames(self) -> int:
        """Number of frames (packets) in the run."""
        return len(self.packets)

    def to_frames(self) -> list[MarkerFrame]:
        """The run as one :class:`MarkerFrame` per packet (for tests and slow consumers)."""
        ids = self.marker_ids
        positions: list[Any] = self.positions_mm.tolist()
        return [
            MarkerFrame._trusted(fn, t, ids, tuple(map(tuple, pos)))
            for fn, t, pos in zip(
                self.frame_numbers.tolist(), self.device_times_us.tolist(), positions, strict=True
            )
        ]


_RUN_SETTERS = tuple(
    FrameRun.__dict__[name].__set__
    for name in (
        "marker_ids",
        "frame_numbers",
        "device_times_us",
        "positions_mm",
        "payload_index",
        "packets",
    )
)


@dataclass(frozen=True, slots=True)
class CorruptFrame:
    """Bytes that were not a valid packet and were discarded.

    Parameters
    ----------
    reason : CorruptReason
        CRC, LENGTH, VERSION, TYPE, COBS or OVERFLOW.
    skipped_bytes : int
        Bytes discarded, delimiter excluded.
    detail : str
        Human-readable explanation naming the offending field.
    """

    reason: CorruptReason
    skipped_bytes: int
    detail: str

    def __post_init__(self) -> None:
        if self.skipped_bytes < 0:
            raise LocalProtocolError("skipped_bytes must be >= 0")


def _same_float(a: float, b: float) -> bool:
    if a != a:  # NaN
        return b != b
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def _same_positions(a: Iterable[Sequence[float]], b: Iterable[Sequence[float]]) -> bool:
    for pa, pb in zip(a, b, strict=True):
        if not all(_same_float(x, y) for x, y in zip(pa, pb, strict=True)):
            return False
    return True


def frames_equal(a: MarkerFrame, b: MarkerFrame) -> bool:
    """Compare two frames field by field, with NaN equal to NaN.

    Non-NaN coordinates must be identical, sign of zero included (what a
    bit-exact round trip through f32 gives); any NaN equals any NaN, because
    decoders accept every NaN bit pattern as "occluded".

    Parameters
    ----------
    a, b : MarkerFrame
        The frames to compare.

    Returns
    -------
    bool
    """
    return (
        a.frame_number == b.frame_number
        and a.device_time_us == b.device_time_us
        and a.marker_ids == b.marker_ids
        and len(a.positions_mm) == len(b.positions_mm)
        and _same_positions(a.positions_mm, b.positions_mm)
    )
