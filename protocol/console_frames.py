"""The web console's WebSocket messages: one binary message per displayed frame.

``docs/protocol.md`` section 5 is normative. Every message starts with the
same 40-byte little-endian header; the arrays follow it back to back, in an
order that keeps each one aligned for a JavaScript typed-array view (float64
at a multiple of 8, float32 at a multiple of 4):

======  ======  ===============================================================
offset  type    field
======  ======  ===============================================================
0       4s      magic ``b"FSWC"``
4       u8      version (3)
5       u8      message type: 1 FRAME, 2 INFO, 3 MESH, 4 HEALTH
6       u16     h: health values (FRAME, HEALTH), 0 (INFO, MESH)
8       i64     frame number (FRAME), 0 (INFO)
16      i64     device time, µs (FRAME), 0 (INFO)
24      u32     flags, :mod:`facestream.protocol.frame_flags` (FRAME); INFO:
                the byte length of the JSON body; MESH: v, mesh vertices
28      u32     0 (FRAME, INFO, HEALTH); MESH: f, triangles
32      u16     n: markers
34      u16     k: selected markers (FRAME, MESH)
36      f32     head markers' Kabsch RMS, mm (NaN: not known)
======  ======  ===============================================================

A FRAME's body is ``health`` float64 (h,), ``markers`` float32 (n, 3) mm,
``regions`` float32 (k, 3) mm (each independent kinematic region's driver:
the selected marker's displacement from rest, as OSC's ``/face/regions``),
``states`` u8 (k,): :data:`MEASURED`, :data:`FILLED` or :data:`HELD` per
selected marker. An INFO's body is UTF-8 JSON, sent when a client connects
and whenever the health names or the context change: the context (model id,
layout, recording, the current annotation, the source state) and the names
of the health values. A MESH (sent once, after the INFO, when the mesh is
on) is the model's dense mesh: ``faces`` u32 (f, 3) vertex indices,
``rest`` float32 (v, 3) mm and ``weights`` float32 (v, k); a page blends
each frame's vertices itself, ``rest + weights @ regions`` (the pipeline's
own formula), so a FRAME stays small however dense the mesh. A HEALTH is the
health values alone (float64 (h,)), for the times no frame arrives (an
outage, a stalled source), so that the counters and the plot go on.

Version 2 added the FRAME's ``regions`` and the HEALTH message; version 3
moved the mesh vertices from every FRAME to the blend weights in the MESH.
Other versions are refused (``VERSION``).

The server encodes its frames with one :class:`ConsoleFrameEncoder`: a
preallocated message of the stream's shape whose arrays are filled in place,
the health values only when they change. :func:`encode_console_frame` is the
same encoder used once.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError

__all__ = [
    "CONSOLE_HEADER_SIZE",
    "CONSOLE_MAGIC",
    "CONSOLE_VERSION",
    "FILLED",
    "HELD",
    "MEASURED",
    "MSG_FRAME",
    "MSG_HEALTH",
    "MSG_INFO",
    "MSG_MESH",
    "ConsoleFrame",
    "ConsoleFrameEncoder",
    "ConsoleHealth",
    "ConsoleInfo",
    "ConsoleMesh",
    "decode_console_message",
    "encode_console_frame",
    "encode_console_health",
    "encode_console_info",
    "encode_console_mesh",
]

CONSOLE_MAGIC = b"FSWC"
CONSOLE_VERSION = 3
MSG_FRAME = 1
MSG_INFO = 2
MSG_MESH = 3
MSG_HEALTH = 4
MEASURED = 0
"""The selected marker was observed in this frame."""
FILLED = 1
"""Occluded or absent: estimated from the observed ones."""
HELD = 2
"""The frame repeats the last good frame (too few were observed)."""

_HEADER = struct.Struct("<4sBBHqqIIHHf")
_FRAME_FIELDS = struct.Struct("<qqI")  # frame number, device time, flags: offsets 8 to 27
_RMS = struct.Struct("<f")  # head RMS at offset 36
CONSOLE_HEADER_SIZE = _HEADER.size  # 40
_MAX_INFO_BYTES = 1 << 20
_U16 = 0xFFFF
_U32 = 0xFFFFFFFF


@dataclass(frozen=True, eq=False)
class ConsoleFrame:
    """One displayed frame (arrays are read-only views or copies).

    Attributes
    ----------
    frame_number : int
    device_time_us : int
    flags : int
        The wire flags of :mod:`facestream.protocol.frame_flags`.
    head_rms_mm : float
        Head markers' Kabsch RMS, mm; NaN when not known.
    health : ndarray, shape (h,), float64
        Values named by the last :class:`ConsoleInfo`'s ``health_names``.
    markers_mm : ndarray, shape (n, 3), float32
    regions_mm : ndarray, shape (k, 3), float32
        The region drivers' displacements from rest, mm, selection order.
    states : ndarray, shape (k,), uint8
    """

    frame_number: int
    device_time_us: int
    flags: int
    head_rms_mm: float
    health: NDArray[np.float64]
    markers_mm: NDArray[np.float32]
    regions_mm: NDArray[np.float32]
    states: NDArray[np.uint8]


@dataclass(frozen=True, eq=False)
class ConsoleHealth:
    """The health values alone (a HEALTH message): ``health`` (h,) float64."""

    health: NDArray[np.float64]


@dataclass(frozen=True)
class ConsoleInfo:
    """The context a page shows beside the face, and the health values' names."""

    health_names: tuple[str, ...] = ()
    context: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class ConsoleMesh:
    """The dense mesh a page blends each frame's vertices from.

    Attributes
    ----------
    faces : ndarray, shape (f, 3), uint32
        Triangles, vertex indices.
    rest_mm : ndarray, shape (v, 3), float32
        Vertices at rest, mm.
    weights : ndarray, shape (v, k), float32
        A frame's vertices are ``rest_mm + weights @ regions_mm``.
    """

    faces: NDArray[np.uint32]
    rest_mm: NDArray[np.float32]
    weights: NDArray[np.float32]

    def vertices_mm(self, regions_mm: ArrayLike) -> NDArray[np.float32]:
        """A frame's vertices (v, 3), mm, from its ``regions_mm`` (k, 3), as a page blends them."""
        regions = np.asarray(regions_mm, dtype=np.float32)
        out: NDArray[np.float32] = self.rest_mm + self.weights @ regions
        return out


class ConsoleFrameEncoder:
    """FRAME messages of one shape (n markers, k selected, h health values), into one buffer.

    The server sends the newest frame up to 60 times a second; each frame is
    encoded in a loop callback that waits for nothing, but a frame arriving
    meanwhile waits for it. Encoding into a preallocated message, with one
    casting copy per array into its typed view and the health values written
    only when they change (:meth:`set_health`, four times a second), costs
    a handful of calls instead of the three dozen of building each array,
    its bytes and their join. Bytes are those of :func:`encode_console_frame`,
    which is this class used once.

    Parameters
    ----------
    n_markers, k, n_health : int
        Markers, selected markers and health values of every frame (0..65535).

    Raises
    ------
    LocalProtocolError
        A count outside its range.
    """

    __slots__ = ("n", "k", "h", "_buf", "_health", "_markers", "_regions", "_states")

    def __init__(self, n_markers: int, k: int, n_health: int) -> None:
        if not (0 <= n_markers <= _U16 and 0 <= k <= _U16 and 0 <= n_health <= _U16):
            raise LocalProtocolError("at most 65535 markers, selected markers and health values")
        self.n, self.k, self.h = n_markers, k, n_health
        pos = CONSOLE_HEADER_SIZE
        self._buf = buf = bytearray(pos + 8 * n_health + 12 * n_markers + 13 * k)
        header = (CONSOLE_MAGIC, CONSOLE_VERSION, MSG_FRAME, n_health, 0, 0, 0, 0, n_markers, k)
        _HEADER.pack_into(buf, 0, *header, math.nan)
        # Views of the message, in the body's order (each aligned: 40 is a multiple of 8).
        self._health = np.frombuffer(buf, "<f8", n_health, pos)
        pos += 8 * n_health
        self._markers = np.frombuffer(buf, "<f4", 3 * n_markers, pos).reshape(n_markers, 3)
        pos += 12 * n_markers
        self._regions = np.frombuffer(buf, "<f4", 3 * k, pos).reshape(k, 3)
        self._regions[...] = np.nan
        self._states = np.frombuffer(buf, np.uint8, k, pos + 12 * k)

    def set_health(self, health: ArrayLike) -> None:
        """Health values (h,) of the frames encoded from now on (float64)."""
        values = np.asarray(health, dtype=np.float64)
        if values.shape != (self.h,):
            raise LocalProtocolError(f"{values.size} health values; this encoder sends {self.h}")
        self._health[...] = values

    def encode(
        self,
        frame_number: int,
        device_time_us: int,
        flags: int,
        markers_mm: ArrayLike,
        states: ArrayLike,
        head_rms_mm: float = math.nan,
        regions_mm: ArrayLike | None = None,
    ) -> bytes:
        """The bytes of one FRAME message, with the health values last set.

        Parameters
        ----------
        frame_number, device_time_us : int
        flags : int
            Wire flags (0..2**32-1).
        markers_mm : array_like, shape (n, 3)
            Marker positions, mm (sent as float32).
        states : array_like, shape (k,)
            ``MEASURED``, ``FILLED`` or ``HELD`` per selected marker; a boolean
            array reads True as ``FILLED`` and False as ``MEASURED`` (a
            pipeline's mask of unobserved markers, copied with no check).
        head_rms_mm : float
            NaN when not known.
        regions_mm : array_like, shape (k, 3), optional
            The region drivers' displacements from rest, mm (NaN when not given).

        Raises
        ------
        LocalProtocolError
            A field outside its range or an array of another shape.
        """
        markers = np.asarray(markers_mm)
        if markers.shape != self._markers.shape:
            raise LocalProtocolError(
                f"markers_mm has shape {markers.shape}; this encoder sends ({self.n}, 3)"
            )
        st = np.asarray(states)
        if st.shape != (self.k,):
            raise LocalProtocolError(f"{st.size} states; this encoder sends {self.k}")
        if st.dtype != np.bool_ and self.k and (st.min() < MEASURED or st.max() > HELD):
            raise LocalProtocolError("states must be MEASURED, FILLED or HELD")
        if regions_mm is None:
            regions: Any = np.nan
        else:
            regions = np.asarray(regions_mm)
            if regions.shape != (self.k, 3):
                raise LocalProtocolError(
                    f"regions_mm has shape {regions.shape}; the {self.k} states need ({self.k}, 3)"
                )
        if not 0 <= flags <= _U32:
            raise LocalProtocolError(f"flags {flags} outside 0..2**32-1")
        try:
            _FRAME_FIELDS.pack_into(self._buf, 8, frame_number, device_time_us, flags)
            _RMS.pack_into(self._buf, 36, head_rms_mm)
        except struct.error as exc:
            raise LocalProtocolError(f"frame number or device time out of range: {exc}") from None
        np.copyto(self._markers, markers, casting="unsafe")
        np.copyto(self._regions, regions, casting="unsafe")
        np.copyto(self._states, st, casting="unsafe")
        return bytes(self._buf)


def encode_console_frame(
    frame_number: int,
    device_time_us: int,
    flags: int,
    markers_mm: ArrayLike,
    states: ArrayLike,
    health: ArrayLike = (),
    head_rms_mm: float = math.nan,
    regions_mm: ArrayLike | None = None,
) -> bytes:
    """The bytes of one FRAME message (a :class:`ConsoleFrameEncoder` used once).

    The parameters are those of :meth:`ConsoleFrameEncoder.encode`, plus
    ``health``, array_like of shape (h,): the health values (float64), as
    :meth:`ConsoleFrameEncoder.set_health` takes them. Raises
    ``LocalProtocolError`` for a count or field outside its range.
    """
    markers = np.asarray(markers_mm, dtype=np.float64).reshape(-1, 3)
    st = np.asarray(states).reshape(-1)
    values = np.asarray(health, dtype=np.float64).reshape(-1)
    encoder = ConsoleFrameEncoder(markers.shape[0], st.size, values.size)
    encoder.set_health(values)
    return encoder.encode(frame_number, device_time_us, flags, markers, st, head_rms_mm, regions_mm)


def encode_console_health(health: ArrayLike) -> bytes:
    """The bytes of one HEALTH message: the health values (h,) alone, float64."""
    values = np.ascontiguousarray(health, dtype="<f8").reshape(-1)
    if values.size > _U16:
        raise LocalProtocolError("at most 65535 health values")
    header = _HEADER.pack(
        CONSOLE_MAGIC, CONSOLE_VERSION, MSG_HEALTH, values.size, 0, 0, 0, 0, 0, 0, 0.0
    )
    return header + values.tobytes()


def encode_console_info(info: ConsoleInfo) -> bytes:
    """The bytes of one INFO message (the context as UTF-8 JSON)."""
    body = json.dumps(
        {"health_names": list(info.health_names), "context": info.context},
        separators=(",", ":"),
        allow_nan=False,
    ).encode("utf-8")
    if len(body) > _MAX_INFO_BYTES:
        raise LocalProtocolError(f"INFO body of {len(body)} bytes exceeds {_MAX_INFO_BYTES}")
    header = _HEADER.pack(
        CONSOLE_MAGIC, CONSOLE_VERSION, MSG_INFO, 0, 0, 0, len(body), 0, 0, 0, 0.0
    )
    return header + body


def encode_console_mesh(faces: ArrayLike, rest_mm: ArrayLike, weights: ArrayLike) -> bytes:
    """The bytes of one MESH message.

    Parameters
    ----------
    faces : array_like of int, shape (f, 3)
        Triangles, vertex indices (0..v-1).
    rest_mm : array_like, shape (v, 3)
        Vertices at rest, mm (sent as float32).
    weights : array_like, shape (v, k)
        Blend weights: a frame's vertices are ``rest_mm + weights @ regions_mm``.

    Raises
    ------
    LocalProtocolError
        A count outside its range, an index outside the vertices, or shapes that disagree.
    """
    tri = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rest = np.ascontiguousarray(rest_mm, dtype="<f4").reshape(-1, 3)
    w = np.ascontiguousarray(weights, dtype="<f4")
    v = rest.shape[0]
    if w.ndim != 2 or w.shape[0] != v:
        raise LocalProtocolError(f"weights have shape {w.shape}; the {v} vertices need ({v}, k)")
    if tri.size and (tri.min() < 0 or tri.max() >= v):
        raise LocalProtocolError(f"mesh vertex indices must be in 0..{v - 1}")
    if w.shape[1] > _U16 or 12 * tri.shape[0] + 4 * v * (3 + w.shape[1]) > _U32:
        raise LocalProtocolError(f"mesh too large ({tri.shape[0]} triangles, {v} vertices)")
    header = _HEADER.pack(
        CONSOLE_MAGIC, CONSOLE_VERSION, MSG_MESH, 0, 0, 0, v, tri.shape[0], 0, w.shape[1], 0.0
    )
    return header + tri.astype("<u4").tobytes() + rest.tobytes() + w.tobytes()


def decode_console_message(
    data: bytes,
) -> ConsoleFrame | ConsoleInfo | ConsoleMesh | ConsoleHealth:
    """Decode one WebSocket message.

    Raises
    ------
    RemoteProtocolError
        Bad magic (``SYNC``), version (``VERSION``), type (``TYPE``), a length
        that does not match the counts (``LENGTH``) or an INFO body that is
        not a JSON object of the documented shape (``FORMAT``).
    """
    if len(data) < CONSOLE_HEADER_SIZE:
        raise RemoteProtocolError(
            f"console message of {len(data)} bytes is shorter than the header",
            CorruptReason.LENGTH,
        )
    magic, version, kind, h, frame, t_us, flags, v, n, k, rms = _HEADER.unpack_from(data)
    if magic != CONSOLE_MAGIC:
        raise RemoteProtocolError(f"bad console magic {magic!r}", CorruptReason.SYNC)
    if version != CONSOLE_VERSION:
        raise RemoteProtocolError(
            f"console version {version} is not {CONSOLE_VERSION}", CorruptReason.VERSION
        )
    if kind == MSG_INFO:
        return _decode_info(data, flags)
    if kind == MSG_MESH:
        return _decode_mesh(data, flags, v, k)
    if kind == MSG_HEALTH:
        if len(data) != CONSOLE_HEADER_SIZE + 8 * h:
            raise RemoteProtocolError(
                f"console HEALTH of {len(data)} bytes; its header gives {h} values",
                CorruptReason.LENGTH,
            )
        values = np.frombuffer(memoryview(data), dtype="<f8", count=h, offset=CONSOLE_HEADER_SIZE)
        return ConsoleHealth(values.astype(np.float64))
    if kind != MSG_FRAME:
        raise RemoteProtocolError(f"unknown console message type {kind}", CorruptReason.TYPE)
    want = CONSOLE_HEADER_SIZE + 8 * h + 12 * n + 13 * k
    if len(data) != want:
        raise RemoteProtocolError(
            f"console FRAME of {len(data)} bytes; its counts (h={h}, n={n}, k={k}) give {want}",
            CorruptReason.LENGTH,
        )
    buf = memoryview(data)
    pos = CONSOLE_HEADER_SIZE
    health = np.frombuffer(buf, dtype="<f8", count=h, offset=pos).astype(np.float64)
    pos += 8 * h
    markers = np.frombuffer(buf, dtype="<f4", count=3 * n, offset=pos).reshape(n, 3)
    pos += 12 * n
    regions = np.frombuffer(buf, dtype="<f4", count=3 * k, offset=pos).reshape(k, 3)
    pos += 12 * k
    states = np.frombuffer(buf, dtype=np.uint8, count=k, offset=pos)
    if k and int(states.max()) > HELD:
        raise RemoteProtocolError(
            f"marker state {int(states.max())} is not 0..2", CorruptReason.TYPE
        )
    return ConsoleFrame(
        frame,
        t_us,
        flags,
        float(rms),
        health,
        markers.astype(np.float32),
        regions.astype(np.float32),
        states.copy(),
    )


def _decode_mesh(data: bytes, v: int, f: int, k: int) -> ConsoleMesh:
    want = CONSOLE_HEADER_SIZE + 12 * f + 4 * v * (3 + k)
    if len(data) != want:
        raise RemoteProtocolError(
            f"console MESH of {len(data)} bytes; its counts (v={v}, f={f}, k={k}) give {want}",
            CorruptReason.LENGTH,
        )
    buf = memoryview(data)
    pos = CONSOLE_HEADER_SIZE
    tri = np.frombuffer(buf, dtype="<u4", count=3 * f, offset=pos).reshape(f, 3)
    pos += 12 * f
    rest = np.frombuffer(buf, dtype="<f4", count=3 * v, offset=pos).reshape(v, 3)
    pos += 12 * v
    weights = np.frombuffer(buf, dtype="<f4", count=v * k, offset=pos).reshape(v, k)
    if f and int(tri.max()) >= v:
        raise RemoteProtocolError(
            f"console MESH vertex index {int(tri.max())} beyond its {v} vertices",
            CorruptReason.FORMAT,
        )
    return ConsoleMesh(tri.astype(np.uint32), rest.astype(np.float32), weights.astype(np.float32))


def _decode_info(data: bytes, body_len: int) -> ConsoleInfo:
    if len(data) != CONSOLE_HEADER_SIZE + body_len:
        raise RemoteProtocolError(
            f"console INFO of {len(data)} bytes; its header gives a {body_len}-byte body",
            CorruptReason.LENGTH,
        )
    try:
        obj = json.loads(data[CONSOLE_HEADER_SIZE:].decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise RemoteProtocolError(f"console INFO body is not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise RemoteProtocolError("console INFO body is not a JSON object")
    names = obj.get("health_names", [])
    context = obj.get("context", {})
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise RemoteProtocolError("console INFO health_names is not a list of strings")
    if not isinstance(context, dict):
        raise RemoteProtocolError("console INFO context is not an object")
    return ConsoleInfo(tuple(names), context)
