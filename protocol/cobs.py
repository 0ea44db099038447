"""Consistent Overhead Byte Stuffing (COBS), as used by the serial framing.

COBS (Cheshire and Baker, IEEE/ACM Trans. Networking 7(2), 1999) rewrites a
byte string so that it contains no 0x00, at a cost of at most one byte per
254 bytes plus one. The encoded packet is then followed by a single 0x00, so a
receiver that joins the stream anywhere finds the start of the next packet at
the next 0x00.

Encoding splits the input at its zero bytes. Each piece of length ``L`` is
written as the code byte ``L + 1`` followed by the piece; the zero after it is
implied. A piece of 254 or more bytes is written as full blocks of code 0xFF
(254 data bytes, *no* implied zero) followed by the rest. We emit the
canonical (shortest) form: a full 0xFF block that ends the input is not
followed by an extra 0x01 code. Decoders accept both forms.

Both directions are built on ``bytes.split``/``join`` and slicing rather than
a Python loop over every byte: a 160-byte marker packet has about 20 blocks,
so the loop runs 20 times, not 160.
"""

from __future__ import annotations

from .errors import CorruptReason, RemoteProtocolError

__all__ = ["cobs_decode", "cobs_encode", "max_encoded_length"]

_CODE = [bytes((i,)) for i in range(256)]


def max_encoded_length(n: int) -> int:
    """Largest COBS encoding of ``n`` bytes (without the 0x00 delimiter)."""
    return n + n // 254 + 1


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """COBS-encode ``data`` (the result contains no 0x00 and no delimiter).

    Parameters
    ----------
    data : bytes-like
        Any bytes, zeros included.

    Returns
    -------
    bytes
        The encoding, ``len(data) + 1`` bytes long when no piece between zeros
        reaches 254 bytes.
    """
    parts = bytes(data).split(b"\x00")
    if len(data) < 254 or max(map(len, parts)) < 254:
        code = _CODE
        return b"".join([code[len(p) + 1] + p for p in parts])
    out = bytearray()
    last = len(parts) - 1
    for n, p in enumerate(parts):
        while len(p) >= 254:
            out += b"\xff"
            out += p[:254]
            p = p[254:]
            if not p and n == last:
                return bytes(out)  # canonical: no 0x01 after a final full block
        out.append(len(p) + 1)
        out += p
    return bytes(out)


def cobs_decode(encoded: bytes | bytearray | memoryview) -> bytes:
    """Decode one COBS frame (the bytes between two 0x00 delimiters).

    Parameters
    ----------
    encoded : bytes-like
        The encoded frame without its delimiter.

    Returns
    -------
    bytes
        The original bytes.

    Raises
    ------
    RemoteProtocolError
        (reason ``COBS``) if the frame is empty, contains 0x00, or a code byte
        points past the end of the frame.
    """
    n = len(encoded)
    if n == 0:
        raise RemoteProtocolError("empty COBS frame", CorruptReason.COBS)
    zero_at = bytes(encoded).find(0) if not isinstance(encoded, bytes) else encoded.find(0)
    if zero_at >= 0:
        raise RemoteProtocolError(
            f"zero byte inside COBS frame at offset {zero_at}", CorruptReason.COBS
        )
    return _decode_no_zeros(encoded)


def _decode_no_zeros(encoded: bytes | bytearray | memoryview) -> bytes:
    """Decode a frame already known to be non-empty and free of 0x00."""
    n = len(encoded)
    buf = bytearray(encoded)
    # Fast path: walk the code chain, turning each code byte after the first
    # into the zero it stands for. Valid whenever no block is a full 0xFF one.
    i = 0
    code = buf[0]
    while True:
        if code == 0xFF:
            return _decode_general(encoded)
        i += code
        if i >= n:
            break
        code = buf[i]
        buf[i] = 0
    if i > n:
        raise RemoteProtocolError(
            f"COBS code at offset {i - code} points {i - n} byte(s) past the end "
            f"of a {n}-byte frame",
            CorruptReason.COBS,
        )
    del buf[0]
    return bytes(buf)


def _decode_general(encoded: bytes | bytearray | memoryview) -> bytes:
    data = bytes(encoded)
    n = len(data)
    out = bytearray()
    i = 0
    while i < n:
        code = data[i]
        if code == 0:
            raise RemoteProtocolError(
                f"zero byte inside COBS frame at offset {i}", CorruptReason.COBS
            )
        j = i + code
        if j > n:
            raise RemoteProtocolError(
                f"COBS code at offset {i} points {j - n} byte(s) past the end of a {n}-byte frame",
                CorruptReason.COBS,
            )
        out += data[i + 1 : j]
        if code != 0xFF and j < n:
            out.append(0)
        i = j
    return bytes(out)
