"""OptiTrack NatNet (Motive's streaming protocol), sans-IO: datagrams in, frames out.

Every NatNet datagram is ``<HH`` (message id, payload byte count) followed by
the payload, little-endian. The messages a marker client needs
(``docs/protocol.md`` section 6 gives the layouts and byte vectors):

* ``NAT_CONNECT`` (0), client -> server on the command port (1510); the
  answer ``NAT_SERVERINFO`` (1) carries the application name (256 bytes,
  NUL padded), its version and the **NatNet version** (4 bytes: major,
  minor, build, revision) that decides the frame layout;
* ``NAT_REQUEST_MODELDEF`` (4) -> ``NAT_MODELDEF`` (5): the data
  descriptions; a marker set (type 0) is its name and its marker labels;
* ``NAT_FRAMEOFDATA`` (7), on the data port (1511, multicast 239.255.42.99
  by default, or unicast): frame number, marker sets (name, positions),
  legacy markers, rigid bodies, skeletons, assets (4.1+), labelled markers
  (id, position, size, params whose bit 0 is *occluded*, residual), force
  plates, devices, then the suffix with the timestamp (f64 seconds).

From NatNet 4.1 on, every section's count is followed by its byte size, so
sections this parser does not read are skipped by size; before 4.1 (3.x,
4.0) they are walked. Motive streams metres: positions are returned in mm
(``MM_PER_M``). A model definition before 4.1 has no sizes either: the
marker sets are read up to the first description of another type
(:attr:`ModelDef.complete` says whether all were read; Motive lists marker
sets first).

Anything wrong with peer bytes is a
:class:`facestream.protocol.errors.RemoteProtocolError`, never anything else.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError

__all__ = [
    "COMMAND_PORT",
    "DATA_PORT",
    "MM_PER_M",
    "MULTICAST_GROUP",
    "NAT_CONNECT",
    "NAT_FRAMEOFDATA",
    "NAT_MODELDEF",
    "NAT_REQUEST_MODELDEF",
    "NAT_SERVERINFO",
    "LABELED_MARKER_DTYPE",
    "MarkerSetDescription",
    "ModelDef",
    "NatNetFrame",
    "ServerInfo",
    "decode_frame",
    "decode_message",
    "decode_model_def",
    "decode_server_info",
    "encode_frame",
    "encode_message",
    "encode_model_def",
    "encode_server_info",
]

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST_GROUP = "239.255.42.99"
MM_PER_M = 1000.0
_MAX_COUNT = 100_000  # more entries than any datagram (64 KiB) can hold
_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_RIGID_BODY_SIZE = 4 + 12 + 16 + 4 + 2  # id, position, quaternion, mean error, params (3.0+)
_II = struct.Struct("<ii")
# The frame suffix: timecode, sub, timestamp, 3 high-resolution stamps, (4.1+)
# precision timestamp seconds and fraction, params.
_SUFFIX_3 = struct.Struct("<iidqqqh")
_SUFFIX_41 = struct.Struct("<iidqqq8xh")
LABELED_MARKER_DTYPE = np.dtype(
    [("id", "<i4"), ("xyz", "<f4", (3,)), ("size", "<f4"), ("params", "<i2"),
     ("residual", "<f4")]
)
"""One labelled marker on the wire (3.0+): 26 bytes."""
OCCLUDED = 0x01
RECORDING = 0x01  # of the frame suffix's params
MODELS_CHANGED = 0x02


@dataclass(frozen=True)
class ServerInfo:
    """A ``NAT_SERVERINFO`` payload.

    Parameters
    ----------
    app_name : str
    app_version : tuple of 4 int
    natnet_version : tuple of 4 int
        Major, minor, build, revision: the frame layout.
    """

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]


@dataclass(frozen=True)
class MarkerSetDescription:
    """A marker set of the model definition: its name and marker labels, in stream order."""

    name: str
    labels: tuple[str, ...]


@dataclass(frozen=True)
class ModelDef:
    """What a ``NAT_MODELDEF`` says about markers.

    Parameters
    ----------
    marker_sets : tuple of MarkerSetDescription
    complete : bool
        False if reading stopped at a description it could not walk (before
        NatNet 4.1), so that later marker sets may be missing.
    labeled_names : tuple of (int, str)
        Labelled-marker ids (``model_id << 16 | marker_id``) and their names
        (``Model:Marker``), from the rigid bodies (NatNet 4.0+, which name
        their markers; marker ``j`` is id ``j + 1``) and the assets (4.1+,
        each marker with its own id).
    """

    marker_sets: tuple[MarkerSetDescription, ...]
    complete: bool = True
    labeled_names: tuple[tuple[int, str], ...] = ()


@dataclass(frozen=True)
class NatNetFrame:
    """One ``NAT_FRAMEOFDATA``.

    Parameters
    ----------
    frame_number : int
    timestamp_s : float
        Motive's timestamp, seconds.
    marker_sets : tuple of (str, ndarray of shape (n, 3))
        Each marker set's name and positions, mm (float64).
    labeled : ndarray, shape (m,), ``LABELED_MARKER_DTYPE``
        The labelled markers as on the wire (read-only; metres); the
        properties below convert them on first use, so that a reader of the
        marker sets does not pay for them.
    tracked_models_changed : bool
        Bit 1 of the suffix params: the model definition changed; ask for it again.
    recording : bool
        Bit 0 of the suffix params: Motive is recording a take.
    """

    frame_number: int
    timestamp_s: float
    marker_sets: tuple[tuple[str, NDArray[np.float64]], ...]
    labeled: NDArray[np.void] = field(repr=False)
    tracked_models_changed: bool = False
    recording: bool = False

    @cached_property
    def labeled_ids(self) -> NDArray[np.int32]:
        """``model_id << 16 | marker_id``, shape (m,)."""
        return self.labeled["id"].astype(np.int32)

    @cached_property
    def occluded(self) -> NDArray[np.bool_]:
        """Bit 0 of each labelled marker's params, shape (m,)."""
        flags: NDArray[np.bool_] = (self.labeled["params"] & OCCLUDED) != 0
        return flags

    @cached_property
    def labeled_mm(self) -> NDArray[np.float64]:
        """Labelled marker positions, mm, shape (m, 3); NaN where the marker is occluded."""
        xyz = self.labeled["xyz"].astype(np.float64)
        xyz *= MM_PER_M
        xyz[self.occluded] = np.nan
        return xyz


class _Reader:
    """Bounds-checked little-endian reads over one payload."""

    __slots__ = ("data", "offset", "what")

    def __init__(self, data: bytes, what: str) -> None:
        self.data = data
        self.offset = 0
        self.what = what

    def take(self, n: int) -> int:
        start = self.offset
        if n < 0 or start + n > len(self.data):
            raise RemoteProtocolError(
                f"{self.what}: needs {n} bytes at offset {start}, has {len(self.data) - start}",
                CorruptReason.LENGTH,
            )
        self.offset = start + n
        return start

    def i32(self) -> int:
        value: int = _I32.unpack_from(self.data, self.take(4))[0]
        return value

    def count(self, name: str) -> int:
        n = self.i32()
        if not 0 <= n <= _MAX_COUNT:
            raise RemoteProtocolError(f"{self.what}: {name} count {n}", CorruptReason.FORMAT)
        return n

    def section(self, name: str, sized: bool) -> tuple[int, int]:
        """A frame section's count and, from 4.1 on, its byte size (-1 before), in one read."""
        if not sized:
            return self.count(name), -1
        n, size = _II.unpack_from(self.data, self.take(8))
        if not (0 <= n <= _MAX_COUNT and 0 <= size <= len(self.data)):
            raise RemoteProtocolError(f"{self.what}: {name} count {n}, byte size {size}",
                                      CorruptReason.FORMAT)
        return n, size

    def text(self) -> str:
        end = self.data.find(b"\x00", self.offset)
        if end < 0:
            raise RemoteProtocolError(f"{self.what}: unterminated name", CorruptReason.LENGTH)
        raw = self.data[self.offset:end]
        self.offset = end + 1
        return raw.decode("utf-8", "replace")

    def positions_mm(self, n: int) -> NDArray[np.float64]:
        """``n`` positions of 3 f32 in metres, as mm (one float64 array)."""
        start = self.take(12 * n)
        xyz = np.frombuffer(self.data, dtype="<f4", count=3 * n, offset=start).astype(np.float64)
        xyz *= MM_PER_M
        return xyz.reshape(n, 3)


def decode_message(datagram: bytes) -> tuple[int, bytes]:
    """Split a datagram into ``(message_id, payload)``.

    Raises
    ------
    RemoteProtocolError
        Shorter than its header, or a payload size that is not the rest of the datagram.
    """
    if len(datagram) < _HEADER.size:
        raise RemoteProtocolError(f"NatNet datagram of {len(datagram)} bytes", CorruptReason.LENGTH)
    message_id, size = _HEADER.unpack_from(datagram)
    if size != len(datagram) - _HEADER.size:
        raise RemoteProtocolError(
            f"NatNet message {message_id}: payload size {size}, datagram carries "
            f"{len(datagram) - _HEADER.size}",
            CorruptReason.LENGTH,
        )
    return message_id, bytes(datagram[_HEADER.size:])


def encode_message(message_id: int, payload: bytes) -> bytes:
    """``<HH`` header + payload."""
    if len(payload) > 0xFFFF:
        raise LocalProtocolError(f"NatNet payload of {len(payload)} bytes (at most 65535)")
    return _HEADER.pack(message_id, len(payload)) + payload


def decode_server_info(payload: bytes) -> ServerInfo:
    """A ``NAT_SERVERINFO`` payload (the fields after the versions are ignored)."""
    if len(payload) < 264:
        raise RemoteProtocolError(
            f"NAT_SERVERINFO of {len(payload)} bytes (at least 264)", CorruptReason.LENGTH
        )
    name = payload[:256].split(b"\x00", 1)[0].decode("utf-8", "replace")
    app = tuple(payload[256:260])
    natnet = tuple(payload[260:264])
    return ServerInfo(name, (app[0], app[1], app[2], app[3]),
                      (natnet[0], natnet[1], natnet[2], natnet[3]))


def encode_server_info(app_name: str, app_version: tuple[int, int, int, int],
                       natnet_version: tuple[int, int, int, int]) -> bytes:
    name = app_name.encode()[:255]
    return name + b"\x00" * (256 - len(name)) + bytes(app_version) + bytes(natnet_version)


def _sized(version: tuple[int, int]) -> bool:
    return version >= (4, 1)


def decode_model_def(payload: bytes, version: tuple[int, int]) -> ModelDef:
    """The marker sets and marker names of a ``NAT_MODELDEF`` for NatNet (major, minor).

    Marker sets (type 0), rigid bodies (1), skeletons (2) and, from 4.1 on,
    assets (6) are read; from 4.1 on every other description is skipped by
    its size (and so is a rigid body or asset this reader cannot walk).
    Before 4.1 reading stops at any other type (``complete`` False).
    """
    r = _Reader(payload, "NAT_MODELDEF")
    n = r.count("description")
    sets: list[MarkerSetDescription] = []
    names: list[tuple[int, str]] = []
    for _ in range(n):
        kind = r.i32()
        size = r.count("description byte") if _sized(version) else -1
        start = r.offset
        if kind == 0:
            name = r.text()
            labels = tuple(r.text() for _ in range(r.count("marker")))
            if size >= 0 and r.offset - start != size:
                raise RemoteProtocolError(
                    f"NAT_MODELDEF: marker set {name!r} is {r.offset - start} bytes, "
                    f"size says {size}",
                    CorruptReason.LENGTH,
                )
            sets.append(MarkerSetDescription(name, labels))
            continue
        if size < 0 and kind not in (1, 2):
            return ModelDef(tuple(sets), False, tuple(names))
        body = _Reader(payload[start:start + size] if size >= 0 else payload[start:],
                       "NAT_MODELDEF")
        try:
            if kind == 1:
                names += _rigid_body_names(body, version)
            elif kind == 2:
                body.text()
                body.i32()
                for _ in range(body.count("skeleton bone")):
                    _rigid_body_names(body, version)
            elif kind == 6 and version >= (4, 1):
                names += _asset_names(body, version)
        except RemoteProtocolError:
            if size < 0:  # no size to skip it by: what follows cannot be found
                return ModelDef(tuple(sets), False, tuple(names))
        r.take(size if size >= 0 else body.offset)
    return ModelDef(tuple(sets), True, tuple(names))


def _rigid_body_names(r: _Reader, version: tuple[int, int]) -> list[tuple[int, str]]:
    """Walk a rigid-body description; its named markers as (labelled id, ``Body:Marker``)."""
    name = r.text()
    body_id = r.i32()
    r.take(4 + 12 + (16 if version >= (4, 2) else 0))  # parent id, offset, (4.2+) rotation
    n = r.count("rigid body marker")
    r.take(12 * n + 4 * n)  # marker offsets, active labels
    if version < (4, 0):
        return []  # 3.x rigid bodies do not name their markers
    return [((body_id & 0xFFFF) << 16 | (j + 1), f"{name}:{r.text()}") for j in range(n)]


def _asset_names(r: _Reader, version: tuple[int, int]) -> list[tuple[int, str]]:
    """Walk an asset description (4.1+); its markers as (labelled id, ``Asset:Marker``)."""
    name = r.text()
    r.i32()  # asset type
    asset_id = r.i32()
    for _ in range(r.count("asset rigid body")):
        _rigid_body_names(r, version)
    out = []
    for _ in range(r.count("asset marker")):
        marker = r.text()
        marker_id = r.i32()
        r.take(12 + 4 + 2)  # initial position, size, params
        out.append(((asset_id & 0xFFFF) << 16 | (marker_id & 0xFFFF), f"{name}:{marker}"))
    return out


def encode_model_def(marker_sets: Sequence[MarkerSetDescription],
                     version: tuple[int, int],
                     assets: Sequence[tuple[str, int, Sequence[str]]] = ()) -> bytes:
    """A ``NAT_MODELDEF`` payload: the marker sets, then ``assets`` (4.1+).

    Each asset is ``(name, asset_id, marker labels)``: no rigid bodies, marker
    ``j`` with id ``j + 1`` (labelled-marker id ``asset_id << 16 | j + 1``).
    """
    if assets and not _sized(version):
        raise LocalProtocolError("NatNet assets need version 4.1 or later")
    sized = _sized(version)
    out = _I32.pack(len(marker_sets) + len(assets))
    for ms in marker_sets:
        body = ms.name.encode() + b"\x00" + _I32.pack(len(ms.labels))
        body += b"".join(lab.encode() + b"\x00" for lab in ms.labels)
        out += _I32.pack(0) + (_I32.pack(len(body)) if sized else b"") + body
    for name, asset_id, labels in assets:
        body = name.encode() + b"\x00" + struct.pack("<iii", 0, asset_id, 0)
        body += _I32.pack(len(labels)) + b"".join(
            lab.encode() + b"\x00" + struct.pack("<i3ffh", j + 1, 0.0, 0.0, 0.0, 0.01, 0)
            for j, lab in enumerate(labels))
        out += _I32.pack(6) + _I32.pack(len(body)) + body
    return out


def _skip_channels(r: _Reader, name: str, sized: bool) -> None:
    """Force plates and devices: id, channels, each channel's frames of f32."""
    n, size = r.section(name, sized)
    if sized:
        r.take(size)
        return
    for _ in range(n):
        r.take(4)
        for _ in range(r.count("channel")):
            r.take(4 * r.count("channel frame"))


def decode_frame(payload: bytes, version: tuple[int, int]) -> NatNetFrame:
    """A ``NAT_FRAMEOFDATA`` payload for NatNet (major, minor) >= (3, 0).

    Raises
    ------
    RemoteProtocolError
        A truncated payload, a count out of range, or an unsupported version.
    """
    if not (3, 0) <= version < (5, 0):
        raise RemoteProtocolError(f"NatNet {version[0]}.{version[1]} frames are not supported",
                                  CorruptReason.VERSION)
    sized = _sized(version)
    r = _Reader(payload, "NAT_FRAMEOFDATA")
    frame_number = r.i32()
    n_sets, _ = r.section("marker set", sized)
    sets = []
    for _ in range(n_sets):
        name = r.text()
        sets.append((name, r.positions_mm(r.count("marker"))))
    n_legacy, _ = r.section("legacy marker", sized)
    r.take(12 * n_legacy)
    if sized:
        for name in ("rigid body", "skeleton", "asset"):
            r.take(r.section(name, sized)[1])
    else:
        r.take(_RIGID_BODY_SIZE * r.count("rigid body"))
        for _ in range(r.count("skeleton")):
            r.take(4)
            r.take(_RIGID_BODY_SIZE * r.count("skeleton rigid body"))
    n_labeled, _ = r.section("labeled marker", sized)
    start = r.take(LABELED_MARKER_DTYPE.itemsize * n_labeled)
    labeled = np.frombuffer(payload, dtype=LABELED_MARKER_DTYPE, count=n_labeled, offset=start)
    _skip_channels(r, "force plate", sized)
    _skip_channels(r, "device", sized)
    suffix = _SUFFIX_41 if sized else _SUFFIX_3
    _, _, timestamp_s, _, _, _, params = suffix.unpack_from(payload, r.take(suffix.size))
    return NatNetFrame(frame_number, float(timestamp_s), tuple(sets), labeled,
                       bool(params & MODELS_CHANGED), bool(params & RECORDING))


def encode_frame(frame_number: int, timestamp_s: float,
                 marker_sets: list[tuple[str, NDArray[np.float64]]],
                 labeled: Sequence[tuple[int, Sequence[float], bool]],
                 version: tuple[int, int], *, models_changed: bool = False,
                 recording: bool = False) -> bytes:
    """A ``NAT_FRAMEOFDATA`` payload (no rigid bodies, skeletons, plates or devices).

    Positions are given in mm and written in metres, as Motive streams them.
    ``labeled`` holds ``(id, xyz_mm, occluded)``.
    """
    sized = _sized(version)

    def section(count: int, body: bytes) -> bytes:
        return _I32.pack(count) + (_I32.pack(len(body)) if sized else b"") + body

    sets_body = b""
    for name, xyz in marker_sets:
        metres = np.asarray(xyz, dtype="<f4").reshape(-1, 3) / np.float32(MM_PER_M)
        sets_body += name.encode() + b"\x00" + _I32.pack(metres.shape[0]) + metres.tobytes()
    rec = np.zeros(len(labeled), dtype=LABELED_MARKER_DTYPE)
    if labeled:  # column by column: an emulator encodes a frame of 100 markers 120 times a second
        rec["id"] = [mid for mid, _, _ in labeled]
        rec["xyz"] = np.asarray([xyz for _, xyz, _ in labeled], dtype=np.float64) / MM_PER_M
        rec["size"] = 0.01
        rec["params"] = [OCCLUDED if occ else 0 for _, _, occ in labeled]
    out = _I32.pack(frame_number) + section(len(marker_sets), sets_body) + section(0, b"")
    out += section(0, b"") + section(0, b"") + (section(0, b"") if sized else b"")
    out += section(len(labeled), rec.tobytes()) + section(0, b"") + section(0, b"")
    params = (MODELS_CHANGED if models_changed else 0) | (RECORDING if recording else 0)
    return out + (_SUFFIX_41 if sized else _SUFFIX_3).pack(0, 0, timestamp_s, 0, 0, 0, params)
