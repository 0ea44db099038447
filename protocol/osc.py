"""OSC: every OSC byte facestream sends or accepts, without python-osc.

Perception-experiment software (Max, Pure Data, PsychoPy) and avatar apps
listen to facestream over OSC. ``docs/protocol.md`` section 3 is normative;
this package implements it without python-osc (which the service and tests
may use, but ``protocol`` must not import) and much faster than its builders,
because the address strings, type tags and ``struct`` formats of a layout are
built once, at construction, and each frame only packs numbers. This module
is the front door; the code lives in three parts:

* :mod:`facestream.protocol.osc_wire`: OSC 1.0 strings, NTP timetags,
  messages and bundles;
* :mod:`facestream.protocol.osc_output`: :class:`OscOutputLayout` and
  :class:`OscFrameEncoder`, frame by frame or a batch at a time;
* :mod:`facestream.protocol.osc_input`: the ``/face/in/markers`` input.

**Output, compact layout (the default)**, one bundle per frame whose timetag
is the frame's capture time (never in the future: the caller passes the
capture time, e.g. from :class:`facestream.protocol.clock.CaptureClock`):

* ``/face/frame  ii``   frame_number (u32 bits as int32), flags (the frame's
  state: filled, held, head pose valid or lost, the unobserved count; see
  facestream.protocol.frame_flags);
* ``/face/markers 3n·f`` x, y, z of every layout marker in layout order, mm;
* ``/face/features ffff`` lip aperture, lip width, jaw opening, lip protrusion, mm;
* ``/face/head 7f``      head position (mm) and quaternion (w, x, y, z), only
  when the pose is known;
* ``/face/regions 3k·f`` optional, the k driver markers' displacements, mm.

Other layouts: per-marker messages ``/face/marker/<name> fff``, features
only, no bundles, any prefix, and the frame number for Pd/Max, whose numbers
are 32-bit floats exact only to 2**24 (``OscOutputLayout.frame_number``:
``/face/frame iii`` with its high and low 16 bits, or ``si`` with ten
digits). When a frame does not fit in one datagram of
``max_datagram_bytes`` (1472, the UDP payload of a 1500-byte Ethernet MTU),
messages are packed in order into several bundles with the same timetag, and
a ``/face/markers`` or ``/face/regions`` message too big for any datagram is
replaced by ``<address>/chunk ,iii f...`` messages: frame_number, index of the
first marker (or region) in the chunk, total count, then 3 floats per item.
The 57-marker default layout (1024 bytes; 1196 with k = 10 regions) fits in one datagram.

**Input**: ``/face/in/markers ,i(ifff)*``: frame_number, then for each marker
its layout id and x, y, z in mm (an int64 ``h`` frame number is accepted when
it fits u32; doubles, float ids and another address are refused with a reason
that says what to send). In a bundle, the bundle's timetag is the capture
time; a bare message is stamped with the receive time the caller passes.
:func:`decode_osc_input` returns the same :class:`MarkerFrame` as the serial
decoder.
"""

from __future__ import annotations

from .osc_input import decode_osc_input, encode_osc_input
from .osc_output import OscFrameEncoder, OscOutputLayout
from .osc_wire import (
    DEFAULT_MAX_DATAGRAM_BYTES,
    NTP_EPOCH_OFFSET_S,
    OSC_IMMEDIATELY,
    encode_osc_bundle,
    encode_osc_message,
    ntp_to_unix,
    osc_string,
    unix_to_ntp,
)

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
