"""One error family for every wire format, with the direction of the fault.

Following h11, an error says *whose* fault it is. :class:`LocalProtocolError`
means the caller of this package broke a rule (built a frame with 300 markers,
asked the encoder for an address with a space in it); fixing it means fixing
the calling code. :class:`RemoteProtocolError` means the bytes that came from
the peer (a device, a bridge, a file on disk) are not valid; the caller's code
is fine and the right reaction is to count, report and resynchronise.

Both derive from :class:`ProtocolError`, so ``except ProtocolError`` catches
everything this package raises on purpose. Anything else escaping from
``protocol`` is a bug.

Remote errors carry a :class:`CorruptReason` so that the stream decoder can
turn an exception from :func:`facestream.protocol.marker_packet.decode_packet` into a
``CorruptFrame`` event without parsing the message text.
"""

from __future__ import annotations

import enum

__all__ = [
    "CorruptReason",
    "LocalProtocolError",
    "ProtocolError",
    "RemoteProtocolError",
]


class CorruptReason(enum.Enum):
    """Why a packet or record was rejected (the ``reason`` of a corrupt event)."""

    CRC = "crc"
    """The CRC-32 does not match the bytes it covers."""
    LENGTH = "length"
    """The byte count does not match the one implied by the header (or is too short)."""
    VERSION = "version"
    """Unknown format version."""
    TYPE = "type"
    """Unknown packet type, or a field out of its legal range (k > 255, duplicate ids)."""
    COBS = "cobs"
    """The serial frame is not valid COBS."""
    OVERFLOW = "overflow"
    """No delimiter within the longest legal encoded packet: the bytes were discarded."""
    SYNC = "sync"
    """Bytes that are not the start of a record (replay logs, OSC)."""
    FORMAT = "format"
    """Structurally invalid content (OSC type tags, JSON header, ...)."""


class ProtocolError(Exception):
    """Base class of every error this package raises on purpose."""


class LocalProtocolError(ProtocolError, ValueError):
    """The local caller broke a rule of the protocol (a bad frame, a bad option)."""


class RemoteProtocolError(ProtocolError):
    """The peer (device, bridge or file) sent bytes that break the protocol.

    Parameters
    ----------
    message : str
        What is wrong, naming the field and the offending value.
    reason : CorruptReason
        Machine-readable category of the fault.
    """

    def __init__(self, message: str, reason: CorruptReason = CorruptReason.FORMAT) -> None:
        super().__init__(message)
        self.reason = reason
