"""OSC input: ``/face/in/markers``, a marker frame sent by a bridge over OSC.

``,i(ifff)*``: frame_number, then for each marker its layout id and x, y, z
in mm (``docs/protocol.md`` section 3.5). The frame number may also come as
an int64 (``,h``: python-osc sends ints >= 2**31 so) when it fits u32. The
usual mistakes of bridges are refused with a reason in the sender's terms
(:func:`_tag_problem`): doubles, floats where an int32 belongs (Pd and Max
send every number as a float), another address. In a bundle, the bundle's timetag
is the capture time; a bare message is stamped with the receive time the
caller passes. :func:`decode_osc_input` returns the same
:class:`~facestream.protocol.frames.MarkerFrame` as the serial decoder.
"""

from __future__ import annotations

import struct

from .errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from .frames import MAX_MARKERS, MarkerFrame, Position
from .osc_wire import (
    _BUNDLE_OVERHEAD,
    _BUNDLE_TAG,
    NTP_EPOCH_OFFSET_S,
    OSC_IMMEDIATELY,
    _unpack_u32_from,
    _unpack_u64_from,
    osc_string,
)

__all__ = ["decode_osc_event", "decode_osc_input", "encode_osc_input", "is_osc_event"]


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


def _tag_problem(tags: str) -> str | None:
    """Why ``tags`` are not ``,i(ifff)*`` or ``,h(ifff)*``, in the sender's terms; None if they are.

    The common mistakes of bridges get their own words: doubles (``d``, which
    some OSC libraries send for Python floats), named by the argument they
    stand for (the frame number, a marker id or the coordinates); floats where
    an int32 belongs (Pd and Max send every number as a 32-bit float); an int64
    (``h``) where none is accepted.
    """
    body = tags[2:]
    if tags[:2] in (",i", ",h") and len(body) % 4 == 0 and body == "ifff" * (len(body) // 4):
        return None
    # A double is named by the argument it stands for: the first is the frame
    # number, then each marker's id comes before its three coordinates.
    if tags[1:2] == "d":
        return (
            "the frame number is a double ('d'): send it as int32 ('i'), or as int64 ('h') "
            "when it is 2**31 or more"
        )
    if any(body[j] == "d" for j in range(0, len(body), 4)):
        return "the marker ids are doubles ('d'): send each id as int32 ('i')"
    if "d" in tags:
        return "doubles ('d') are not accepted: send the coordinates as float32 ('f')"
    if tags[1:2] == "f":
        return (
            "the frame number is a float ('f'): send it as int32 ('i'); a Pd or Max float is "
            "exact only up to 2**24"
        )
    if (
        len(tags) >= 3
        and len(body) % 4 == 0
        and all(body[j] == "f" and body[j + 1 : j + 4] == "fff" for j in range(0, len(body), 4))
    ):
        return (
            "the marker ids are floats ('f', as Pd and Max send numbers): send each id as "
            "int32 ('i'), e.g. Pd's [oscformat] with the type string 'i' for ids"
        )
    if "h" in body:
        return "marker ids must be int32 ('i'), not int64 ('h')"
    return "not ',i' (or ',h') followed by 'ifff' per marker"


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
        (timetag,) = _unpack_u64_from(data, 8)
        (size,) = _unpack_u32_from(data, 16)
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
            f"OSC address {address!r} is not {expected!r}: check the bridge's address "
            "(and serve --osc-prefix)",
            CorruptReason.TYPE,
        )
    tags, off = _read_string(data, off)
    problem = _tag_problem(tags)
    if problem is not None:
        raise RemoteProtocolError(f"type tags {tags!r}: {problem}", CorruptReason.TYPE)
    wide = tags[1] == "h"  # python-osc sends ints >= 2**31 as int64
    k = (len(tags) - 2) // 4
    if k > MAX_MARKERS:
        raise RemoteProtocolError(f"{k} markers exceed {MAX_MARKERS}", CorruptReason.TYPE)
    number_bytes = 8 if wide else 4
    if len(data) - off != number_bytes + 16 * k:
        raise RemoteProtocolError(
            f"{len(data) - off} argument bytes, type tags need {number_bytes + 16 * k}",
            CorruptReason.LENGTH,
        )
    flat = struct.unpack_from((">q" if wide else ">I") + "ifff" * k, data, off)
    if wide and not 0 <= flat[0] <= 0xFFFFFFFF:
        raise RemoteProtocolError(
            f"frame number {flat[0]} (int64 'h') does not fit the u32 counter (0..4294967295)",
            CorruptReason.TYPE,
        )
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


# ------------------------------------------------- /face/in/event (annotations)

EVENT_ADDRESS = "/in/event"
"""``/face/in/event s``: an experiment annotation (a trial label), UTF-8 text."""
_event_heads: dict[str, bytes] = {}


def _event_head(prefix: str) -> bytes:
    head = _event_heads.get(prefix)
    if head is None:
        head = _event_heads[prefix] = osc_string(prefix + EVENT_ADDRESS)
    return head


def is_osc_event(datagram: bytes | bytearray | memoryview, *, prefix: str = "/face") -> bool:
    """Whether a datagram is a bare ``/face/in/event`` message (its address only: cheap)."""
    head = _event_head(prefix)
    if isinstance(datagram, bytes):
        return datagram.startswith(head)
    return bytes(datagram[: len(head)]) == head


def decode_osc_event(datagram: bytes | bytearray | memoryview, *, prefix: str = "/face") -> str:
    """The text of a bare ``/face/in/event`` message, type tags ``,s``.

    The string is read as UTF-8 (OSC 1.0 strings are ASCII; PsychoPy and
    python-osc send UTF-8), NUL-terminated and padded to 4 bytes.

    Raises
    ------
    RemoteProtocolError
        Another address, type tags other than ``,s``, an unterminated or
        unpadded string, text that is not UTF-8, or trailing bytes.
    """
    data = bytes(datagram)
    head = _event_head(prefix)
    if not data.startswith(head):
        raise RemoteProtocolError(
            f"not an OSC {prefix + EVENT_ADDRESS!r} message", CorruptReason.TYPE
        )
    tags, off = _read_string(data, len(head))
    if tags != ",s":
        raise RemoteProtocolError(
            f"{prefix + EVENT_ADDRESS} type tags {tags!r} are not ',s' (send the annotation "
            "as one string)",
            CorruptReason.TYPE,
        )
    end = data.find(b"\x00", off)
    if end < 0:
        raise RemoteProtocolError(
            f"{prefix + EVENT_ADDRESS}: the string is not terminated", CorruptReason.FORMAT
        )
    if (end + 4) & ~3 != len(data):
        raise RemoteProtocolError(
            f"{prefix + EVENT_ADDRESS}: {len(data) - ((end + 4) & ~3)} byte(s) after the "
            "padded string",
            CorruptReason.LENGTH,
        )
    try:
        return data[off:end].decode("utf-8")
    except UnicodeDecodeError:
        raise RemoteProtocolError(
            f"{prefix + EVENT_ADDRESS}: the string is not UTF-8", CorruptReason.FORMAT
        ) from None
