"""OSC 1.0 output bundles and the OSC input layout, encoded with ``struct``.

Perception-experiment software (Max, Pure Data, PsychoPy) and avatar apps
listen to facestream over OSC. ``docs/protocol.md`` section 3 is normative;
this module implements it without python-osc (which the service and tests may
use, but ``protocol`` must not import) and much faster than its builders,
because the address strings, type tags and ``struct`` formats of a layout are
built once, at construction, and each frame only packs numbers.

OSC 1.0 in three sentences: a string is ASCII, NUL-terminated and padded with
NULs to a multiple of 4 bytes; a message is its address string, its type-tag
string (``","`` then one letter per argument), then the arguments, big-endian
(``i`` int32, ``f`` float32, ``s`` string, ``b`` u32 length + bytes padded to 4);
a bundle is ``"#bundle"``, a u64 NTP timetag (seconds since 1900 in the high
32 bits, fraction in the low 32), then elements, each a u32 size and a message.
Only ``i f s b`` are used, so every OSC 1.0 receiver can parse us.

**Output, compact layout (the default)**, one bundle per frame whose timetag
is the frame's capture time (never in the future: the caller passes the
capture time, and the service clamps it to "now"):

* ``/face/frame  ii``   frame_number (u32 bits as int32), flags (bit 0: an
  occluded selected marker was filled in);
* ``/face/markers 3n·f`` x, y, z of every layout marker in layout order, mm;
* ``/face/features ffff`` lip aperture, lip width, jaw opening, lip protrusion, mm;
* ``/face/head 7f``      head position (mm) and quaternion (w, x, y, z), only
  when the pose is known;
* ``/face/regions 3k·f`` optional, the k driver markers' displacements, mm.

Other layouts: per-marker messages ``/face/marker/<name> fff``, features
only, no bundles, any prefix. When a frame does not fit in one datagram of
``max_datagram_bytes`` (1472, the UDP payload of a 1500-byte Ethernet MTU),
messages are packed in order into several bundles with the same timetag, and
a ``/face/markers`` or ``/face/regions`` message too big for any datagram is
replaced by ``<address>/chunk ,iii f...`` messages: frame_number, index of the
first marker (or region) in the chunk, total count, then 3 floats per item.
The 57-marker default layout (1024 bytes; 1196 with k = 10 regions) fits in one datagram.

**Input**: ``/face/in/markers ,i(ifff)*``: frame_number, then for each marker
its layout id and x, y, z in mm. In a bundle, the bundle's timetag is the
capture time; a bare message is stamped with the receive time the caller
passes. :func:`decode_osc_input` returns the same :class:`MarkerFrame` as the
serial decoder.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from .frames import MAX_MARKERS, MarkerFrame, Position

__all__ = [
    "DEFAULT_MAX_DATAGRAM_BYTES",
    "NTP_EPOCH_OFFSET_S",
    "OSC_IMMEDIATELY",
    "OscFrameEncoder",
    "OscOutputLayout",
    "decode_osc_input",
    "encode_osc_bundle",
    "encode_osc_input",
    "encode_osc_message",
    "ntp_to_unix",
    "osc_string",
    "unix_to_ntp",
]

DEFAULT_MAX_DATAGRAM_BYTES = 1472
NTP_EPOCH_OFFSET_S = 2_208_988_800
"""Seconds from 1900-01-01 (NTP epoch) to 1970-01-01 (unix epoch)."""
OSC_IMMEDIATELY = 1
"""The special timetag meaning "now"; facestream never sends it."""

_BUNDLE_TAG = b"#bundle\x00"
_U64 = struct.Struct(">Q")
_I32 = struct.Struct(">i")
_U32 = struct.Struct(">I")
_BUNDLE_OVERHEAD = 16  # "#bundle\0" + timetag
_FORBIDDEN_ADDRESS_CHARS = re.compile(r"[\s#*,?\[\]{}]")
_PAD = (b"\x00\x00\x00\x00", b"\x00\x00\x00", b"\x00\x00", b"\x00")


def osc_string(text: str) -> bytes:
    """An OSC string: ASCII, NUL-terminated, padded with NULs to a multiple of 4."""
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError:
        raise LocalProtocolError(f"OSC strings must be ASCII: {text!r}") from None
    if b"\x00" in raw:
        raise LocalProtocolError(f"OSC strings cannot contain NUL: {text!r}")
    return raw + _PAD[len(raw) % 4]


def _check_address(address: str) -> None:
    if not address.startswith("/") or address.endswith("/") or "//" in address:
        raise LocalProtocolError(
            f"OSC address {address!r} must start with '/' and have no empty part"
        )
    if _FORBIDDEN_ADDRESS_CHARS.search(address):
        raise LocalProtocolError(
            f"OSC address {address!r} contains a character OSC reserves (space # * , ? [ ] {{ }})"
        )
    osc_string(address)


def unix_to_ntp(unix_time_s: float) -> int:
    """NTP timetag (u64: seconds since 1900 << 32 | fraction) of a unix time in seconds."""
    if not math.isfinite(unix_time_s) or unix_time_s < -NTP_EPOCH_OFFSET_S:
        raise LocalProtocolError(f"unix time {unix_time_s!r} has no NTP timetag")
    seconds = math.floor(unix_time_s)
    fraction = int((unix_time_s - seconds) * 4294967296.0)
    if fraction > 0xFFFFFFFF:
        fraction = 0xFFFFFFFF
    ntp = ((seconds + NTP_EPOCH_OFFSET_S) << 32) | fraction
    if ntp >> 64:
        raise LocalProtocolError(f"unix time {unix_time_s!r} is past the NTP era 0 (2036)")
    return ntp


def ntp_to_unix(timetag: int) -> float:
    """Unix time in seconds of an NTP timetag."""
    return (timetag >> 32) - NTP_EPOCH_OFFSET_S + (timetag & 0xFFFFFFFF) / 4294967296.0


def _timetag(timetag: int | float) -> int:
    if isinstance(timetag, bool):
        raise LocalProtocolError("timetag must be an NTP u64 int or a unix time float, not bool")
    if isinstance(timetag, int):
        if not 0 <= timetag <= 0xFFFFFFFFFFFFFFFF:
            raise LocalProtocolError(f"NTP timetag {timetag} is outside u64")
        return timetag
    return unix_to_ntp(float(timetag))


def encode_osc_message(address: str, *args: int | float | str | bytes) -> bytes:
    """Encode one OSC message with arguments of types i, f, s or b.

    Python ``int`` becomes ``i``, ``float`` ``f``, ``str`` ``s``, ``bytes`` ``b``.
    This general path is for tests and rare messages; per-frame output goes
    through :class:`OscFrameEncoder`.
    """
    _check_address(address)
    tags = [","]
    payload: list[bytes] = []
    for a in args:
        if isinstance(a, bool):
            raise LocalProtocolError("OSC 1.0 has no boolean type; send an int")
        if isinstance(a, int):
            tags.append("i")
            try:
                payload.append(_I32.pack(a))
            except struct.error:
                raise LocalProtocolError(f"int argument {a} does not fit in int32") from None
        elif isinstance(a, float):
            tags.append("f")
            try:
                payload.append(struct.pack(">f", a))
            except OverflowError:
                raise LocalProtocolError(f"float argument {a} does not fit in float32") from None
        elif isinstance(a, str):
            tags.append("s")
            payload.append(osc_string(a))
        elif isinstance(a, bytes | bytearray):
            tags.append("b")
            payload.append(_U32.pack(len(a)) + bytes(a) + _PAD[len(a) % 4][: (-len(a)) % 4])
        else:
            raise LocalProtocolError(f"OSC argument of type {type(a).__name__} is not i, f, s or b")
    return osc_string(address) + osc_string("".join(tags)) + b"".join(payload)


def encode_osc_bundle(timetag: int | float, elements: Sequence[bytes]) -> bytes:
    """Encode a bundle of already-encoded messages (or bundles).

    Parameters
    ----------
    timetag : int or float
        ``int``: an NTP u64 timetag. ``float``: a unix time in seconds.
    elements : sequence of bytes
        Encoded messages.
    """
    parts = [_BUNDLE_TAG, _U64.pack(_timetag(timetag))]
    for e in elements:
        parts.append(_U32.pack(len(e)))
        parts.append(e)
    return b"".join(parts)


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
    """

    markers: Literal["compact", "per_marker", "none"] = "compact"
    features: bool = True
    head: bool = True
    regions: bool = False
    frame: bool = True
    bundle: bool = True
    prefix: str = "/face"
    max_datagram_bytes: int = DEFAULT_MAX_DATAGRAM_BYTES

    def __post_init__(self) -> None:
        if self.markers not in ("compact", "per_marker", "none"):
            raise LocalProtocolError(
                f"markers must be 'compact', 'per_marker' or 'none', got {self.markers!r}"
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
        self._frame_head = osc_string(p + "/frame") + osc_string(",ii")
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
            Bit 0: an occluded selected marker was filled in. Other bits 0.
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
            msgs.append(self._frame_head + self._frame_struct.pack(frame_number, flags))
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
        return _pack_bundles(tt, msgs, lay.max_datagram_bytes)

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


def _vector(values: ArrayLike, shape: tuple[int, ...], name: str) -> NDArray[np.float64]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != shape:
        raise LocalProtocolError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr


def _pack_bundles(timetag: int, msgs: list[bytes], max_bytes: int) -> list[bytes]:
    head = _BUNDLE_TAG + _U64.pack(timetag)
    size = _BUNDLE_OVERHEAD + sum(len(m) for m in msgs) + 4 * len(msgs)
    if size <= max_bytes:
        parts = [head]
        for m in msgs:
            parts.append(_U32.pack(len(m)))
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
        current.append(_U32.pack(len(m)))
        current.append(m)
        used += 4 + len(m)
    out.append(b"".join(current))
    return out


# -- input ---------------------------------------------------------------


def _read_string(data: bytes, offset: int) -> tuple[str, int]:
    end = data.find(b"\x00", offset)
    if end < 0:
        raise RemoteProtocolError(
            f"OSC string at offset {offset} is not terminated", CorruptReason.FORMAT
        )
    try:
        text = data[offset:end].decode("ascii")
    except UnicodeDecodeError:
        raise RemoteProtocolError(
            f"OSC string at offset {offset} is not ASCII", CorruptReason.FORMAT
        ) from None
    nxt = (end + 4) & ~3
    if nxt > len(data):
        raise RemoteProtocolError(
            f"OSC string at offset {offset} lacks its padding", CorruptReason.LENGTH
        )
    return text, nxt


def encode_osc_input(frame: MarkerFrame, *, prefix: str = "/face") -> bytes:
    """Encode a frame as a bare ``/face/in/markers`` message (what a bridge sends).

    ``device_time_us`` is not carried by a bare message; wrap it in a bundle
    (:func:`encode_osc_bundle`) whose timetag is the capture time to carry it.
    """
    k = frame.n_markers
    address = osc_string(prefix + "/in/markers")
    tags = osc_string(",i" + "ifff" * k)
    flat: list[float | int] = [frame.frame_number]
    for marker_id, (x, y, z) in zip(frame.marker_ids, frame.positions_mm, strict=True):
        flat += (marker_id, x, y, z)
    try:
        args = struct.pack(">I" + "ifff" * k, *flat)
    except (OverflowError, struct.error) as exc:
        raise LocalProtocolError(f"frame {frame.frame_number}: {exc}") from None
    return address + tags + args


def decode_osc_input(
    datagram: bytes | bytearray | memoryview,
    *,
    receive_time_us: int | None = None,
    prefix: str = "/face",
) -> MarkerFrame:
    """Decode a ``/face/in/markers`` datagram into a :class:`MarkerFrame`.

    Parameters
    ----------
    datagram : bytes-like
        A bare message, or a bundle holding exactly one such message.
    receive_time_us : int, optional
        Used as ``device_time_us`` for a bare message (or a bundle with the
        "immediately" timetag). Required in that case.
    prefix : str, optional
        Address prefix (default ``"/face"``).

    Returns
    -------
    MarkerFrame
        ``frame_number`` is the int32 argument's bits as u32;
        ``device_time_us`` is the bundle timetag as unix microseconds, or
        ``receive_time_us``.

    Raises
    ------
    RemoteProtocolError
        Malformed OSC, another address, wrong type tags, ids outside 0..65535
        or repeated, more than 255 markers, a timetag before 1970.
    LocalProtocolError
        A bare message arrived and no ``receive_time_us`` was given.
    """
    data = bytes(datagram)
    timetag: int | None = None
    if data.startswith(_BUNDLE_TAG):
        if len(data) < _BUNDLE_OVERHEAD + 4:
            raise RemoteProtocolError("OSC bundle too short", CorruptReason.LENGTH)
        (timetag,) = _U64.unpack_from(data, 8)
        (size,) = _U32.unpack_from(data, 16)
        if size % 4 or _BUNDLE_OVERHEAD + 4 + size != len(data):
            raise RemoteProtocolError(
                "an input bundle must hold exactly one message filling the datagram",
                CorruptReason.LENGTH,
            )
        data = data[_BUNDLE_OVERHEAD + 4 :]
        if data.startswith(b"#"):
            raise RemoteProtocolError(
                "nested bundles are not accepted as input", CorruptReason.FORMAT
            )
    address, off = _read_string(data, 0)
    expected = prefix + "/in/markers"
    if address != expected:
        raise RemoteProtocolError(
            f"OSC address {address!r} is not {expected!r}", CorruptReason.TYPE
        )
    tags, off = _read_string(data, off)
    body = tags[2:]
    if not tags.startswith(",i") or len(body) % 4 or body != "ifff" * (len(body) // 4):
        raise RemoteProtocolError(
            f"type tags {tags!r} are not ',i' followed by 'ifff' per marker", CorruptReason.TYPE
        )
    k = len(body) // 4
    if k > MAX_MARKERS:
        raise RemoteProtocolError(f"{k} markers exceed {MAX_MARKERS}", CorruptReason.TYPE)
    if len(data) - off != 4 + 16 * k:
        raise RemoteProtocolError(
            f"{len(data) - off} argument bytes, type tags need {4 + 16 * k}", CorruptReason.LENGTH
        )
    flat = struct.unpack_from(">I" + "ifff" * k, data, off)
    frame_number = flat[0]
    ids: tuple[int, ...] = flat[1::4]
    if any(not 0 <= i <= 0xFFFF for i in ids):
        raise RemoteProtocolError(
            f"frame {frame_number}: marker ids {ids} outside 0..65535", CorruptReason.TYPE
        )
    if len(set(ids)) != k:
        raise RemoteProtocolError(f"frame {frame_number} repeats a marker id", CorruptReason.TYPE)
    if timetag is not None and timetag != OSC_IMMEDIATELY:
        seconds = (timetag >> 32) - NTP_EPOCH_OFFSET_S
        if seconds < 0:
            raise RemoteProtocolError(
                f"bundle timetag 0x{timetag:016x} is before 1970", CorruptReason.FORMAT
            )
        device_time_us = seconds * 1_000_000 + (((timetag & 0xFFFFFFFF) * 1_000_000) >> 32)
    else:
        if receive_time_us is None:
            raise LocalProtocolError(
                "a bare /in/markers message carries no time: pass receive_time_us"
            )
        device_time_us = receive_time_us
    positions: tuple[Position, ...] = tuple(zip(flat[2::4], flat[3::4], flat[4::4], strict=False))
    return MarkerFrame._trusted(frame_number, device_time_us, ids, positions)
