"""OSC 1.0 on the wire: strings, timetags, messages and bundles, with ``struct``.

OSC 1.0 in three sentences: a string is ASCII, NUL-terminated and padded with
NULs to a multiple of 4 bytes; a message is its address string, its type-tag
string (``","`` then one letter per argument), then the arguments, big-endian
(``i`` int32, ``f`` float32, ``s`` string, ``b`` u32 length + bytes padded to 4);
a bundle is ``"#bundle"``, a u64 NTP timetag (seconds since 1900 in the high
32 bits, fraction in the low 32), then elements, each a u32 size and a message.
Only ``i f s b`` are used, so every OSC 1.0 receiver can parse us.

These are the building blocks of :mod:`facestream.protocol.osc_output` and
:mod:`facestream.protocol.osc_input`; :mod:`facestream.protocol.osc` is the
front door that re-exports them.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Sequence

from .errors import LocalProtocolError

__all__ = [
    "DEFAULT_MAX_DATAGRAM_BYTES",
    "NTP_EPOCH_OFFSET_S",
    "OSC_IMMEDIATELY",
    "encode_osc_bundle",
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
# Bound methods for the sibling modules: a method call on an imported name
# compiles to a slower attribute load + call (CPython treats it as a module).
_pack_u32 = _U32.pack
_pack_u64 = _U64.pack
_unpack_u32_from = _U32.unpack_from
_unpack_u64_from = _U64.unpack_from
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
