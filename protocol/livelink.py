"""Unreal Live Link Face packets: what the iPhone app sends to port 11111.

``docs/protocol.md`` section 8 is normative. One UDP datagram per frame,
big-endian throughout (Unreal's byte-swapped ``FArchive``):

======  ==========================  ==========================================
bytes   field                       facestream sends
======  ==========================  ==========================================
1       u8 packet version           6
4 + D   i32 D, then D ASCII bytes   device id (Unreal's ``FString``, no NUL)
4 + L   i32 L, then L ASCII bytes   subject name
4       i32 frame number            frames since midnight UTC at the rate
4       f32 sub-frame               fraction of a frame, [0, 1)
4 + 4   i32 numerator, denominator  the frame rate, e.g. 120 / 1
1       u8 value count              61
244     61 x f32                    the 52 ARKit weights (Apple's order), head
                                    yaw, pitch, roll, left eye yaw, pitch,
                                    roll, right eye yaw, pitch, roll
======  ==========================  ==========================================

The frame time is a time-of-day timecode, as the app's system-clock
timecode is, so that Take Recorder lines it up with other sources. The head
yaw, pitch and roll are the caller's (radians; the service sends the head's
rotation since its first tracked frame, docs/protocol.md section 8); the six
eye rotations are 0, since markers cannot see the eyes.

:class:`LiveLinkFaceEncoder` builds the header once; a frame packs 4 ints
and 61 floats.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from numpy.typing import ArrayLike

from .errors import LocalProtocolError

__all__ = [
    "LIVELINK_FACE_PORT",
    "LIVELINK_PACKET_VERSION",
    "LIVELINK_VALUE_COUNT",
    "LiveLinkFaceEncoder",
]

LIVELINK_FACE_PORT = 11111
"""Where Unreal's Live Link Face source listens by default."""
LIVELINK_PACKET_VERSION = 6
LIVELINK_VALUE_COUNT = 61
"""52 blendshapes, then head yaw, pitch, roll, then each eye's yaw, pitch, roll."""
N_BLENDSHAPES = 52
_SECONDS_PER_DAY = 86_400
_TIME = struct.Struct(">ifii")
_COUNT = bytes([LIVELINK_VALUE_COUNT])
_ZERO_ROTATIONS = b"\x00" * 4 * (LIVELINK_VALUE_COUNT - N_BLENDSHAPES)
_ZERO_EYES = b"\x00" * 4 * (LIVELINK_VALUE_COUNT - N_BLENDSHAPES - 3)


def _fstring(text: str, what: str) -> bytes:
    if not text or not text.isascii() or not text.isprintable() or len(text) > 255:
        raise LocalProtocolError(f"{what} {text!r} must be 1..255 printable ASCII characters")
    raw = text.encode("ascii")
    return struct.pack(">i", len(raw)) + raw


class LiveLinkFaceEncoder:
    """ARKit-52 weights as Live Link Face datagrams.

    Parameters
    ----------
    device_id : str
        Identifies the sender (the app sends a UUID).
    subject_name : str
        The Live Link subject Unreal shows.
    rate_numerator, rate_denominator : int
        The frame rate of the frame numbers, frames per second as a fraction.

    Examples
    --------
    >>> enc = LiveLinkFaceEncoder("dev", "face", 120, 1)
    >>> len(enc.encode_batch([[0.0] * 52], times_s=[0.5])[0])
    277
    """

    def __init__(
        self, device_id: str, subject_name: str, rate_numerator: int, rate_denominator: int = 1
    ) -> None:
        if not (0 < rate_numerator < 2**31 and 0 < rate_denominator < 2**31):
            raise LocalProtocolError(
                f"frame rate {rate_numerator}/{rate_denominator} must be positive int32s"
            )
        self.rate_numerator = int(rate_numerator)
        self.rate_denominator = int(rate_denominator)
        self._header = (
            bytes([LIVELINK_PACKET_VERSION])
            + _fstring(device_id, "device id")
            + _fstring(subject_name, "subject name")
        )

    def encode_batch(
        self,
        weights: ArrayLike,
        *,
        times_s: ArrayLike,
        head_rotations_rad: ArrayLike | None = None,
    ) -> list[bytes]:
        """One datagram per frame.

        Parameters
        ----------
        weights : array_like, shape (N, 52)
            Finite ARKit weights in Apple's order.
        times_s : array_like, shape (N,)
            Capture times, unix s; the frame time is their time of day (UTC).
        head_rotations_rad : array_like, shape (N, 3), optional
            Head yaw, pitch and roll, radians; default 0.
        """
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(t), N_BLENDSHAPES):
            raise LocalProtocolError(f"weights must have shape ({len(t)}, 52), got {w.shape}")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(t))):
            raise LocalProtocolError("weights and times contain NaN or infinity")
        values = w.astype(">f4")
        head: list[bytes] | None = None
        if head_rotations_rad is not None:
            r = np.asarray(head_rotations_rad, dtype=np.float64)
            if r.shape != (len(t), 3) or not np.all(np.isfinite(r)):
                raise LocalProtocolError(
                    f"head_rotations_rad must be finite with shape ({len(t)}, 3), got {r.shape}"
                )
            head = [row.tobytes() + _ZERO_EYES for row in r.astype(">f4")]
        rate = self.rate_numerator / self.rate_denominator
        out: list[bytes] = []
        for i in range(len(t)):
            frames = (float(t[i]) % _SECONDS_PER_DAY) * rate
            whole = math.floor(frames)
            time = _TIME.pack(whole, frames - whole, self.rate_numerator, self.rate_denominator)
            rotations = _ZERO_ROTATIONS if head is None else head[i]
            out.append(self._header + time + _COUNT + values[i].tobytes() + rotations)
        return out
