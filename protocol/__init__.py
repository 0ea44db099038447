"""facestream wire formats, sans-IO: bytes in, frames out, and back.

This package defines and implements every byte format facestream speaks
(``docs/protocol.md`` is the normative text):

* the version-1 **marker packet** a device sends per frame
  (:mod:`~facestream.protocol.marker_packet`), its serial framing
  (:mod:`~facestream.protocol.cobs`) and the one decoder for both framings:
  :mod:`~facestream.protocol.stream` (serial) and
  :mod:`~facestream.protocol.batch` (UDP, and runs of frames as numpy
  arrays); frame-counter bookkeeping in :mod:`~facestream.protocol.sequence`;
* **replay logs**, the append-only, CRC-checked files of received bytes:
  :mod:`~facestream.protocol.replay_log`;
* **OSC** output and input, batches included: :mod:`~facestream.protocol.osc`;
  the capture clock that gives OSC its timetags:
  :mod:`~facestream.protocol.clock`; the four articulatory **features**:
  :mod:`~facestream.protocol.features`.

What it must never do: perform or import IO. No sockets, serial ports,
asyncio, files, clocks or threads, and no python-osc: the service owns those
and passes bytes and times in. Every decoder here is a state machine that
buffers bytes, caps its buffer, and returns events; errors come from one
family (:mod:`~facestream.protocol.errors`) that says whether the local
caller or the remote peer is at fault. A test imports this package in a fresh
interpreter and checks that no IO module was loaded.
"""

from __future__ import annotations

if not __name__.startswith("facestream."):
    # The folder sits at the top of the repository, but the package is
    # installed as facestream.protocol: a bare "import protocol" (from a source
    # checkout on sys.path) would load a second copy under a generic name.
    raise ImportError(f"import facestream.protocol, not {__name__}")

from .batch import decode_datagrams
from .clock import CaptureClock
from .cobs import cobs_decode, cobs_encode
from .errors import CorruptReason, LocalProtocolError, ProtocolError, RemoteProtocolError
from .frames import MAX_MARKERS, CorruptFrame, FrameRun, MarkerFrame, frames_equal
from .marker_packet import (
    MAX_PACKET_SIZE,
    MAX_SERIAL_FRAME_SIZE,
    decode_packet,
    decode_serial,
    encode_packet,
    encode_serial,
)
from .sequence import FrameSequenceTracker, SequenceEvent, SequenceEventKind
from .stream import StreamDecoder, decode_datagram

__all__ = [
    "MAX_MARKERS",
    "MAX_PACKET_SIZE",
    "MAX_SERIAL_FRAME_SIZE",
    "CaptureClock",
    "CorruptFrame",
    "CorruptReason",
    "FrameRun",
    "FrameSequenceTracker",
    "LocalProtocolError",
    "MarkerFrame",
    "ProtocolError",
    "RemoteProtocolError",
    "SequenceEvent",
    "SequenceEventKind",
    "StreamDecoder",
    "cobs_decode",
    "cobs_encode",
    "decode_datagram",
    "decode_datagrams",
    "decode_packet",
    "decode_serial",
    "encode_packet",
    "encode_serial",
    "frames_equal",
]
