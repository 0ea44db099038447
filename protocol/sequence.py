"""Frame-number continuity: gaps, repeats, wraps and device resets.

The frame counter is a u32 that increments by one per device frame and wraps
from 4294967295 to 0. :class:`FrameSequenceTracker` watches the counter of the
frames that arrive and reports everything that is not "previous + 1":

========== ===================================================================
GAP        ``missing`` frames were lost (forward jump of 2 .. 2**31 - 1, mod 2**32).
           ``wrapped`` tells whether the jump crossed the u32 wrap.
REPEAT     the same frame number again (a duplicated datagram or packet).
WRAP       4294967295 followed by 0: continuity, reported once for the record.
OUT_OF_ORDER a small backward step (at most ``reorder_window`` frames): a late
           UDP datagram. The tracker keeps its high-water mark.
RESET      a backward jump larger than ``reorder_window``, or back to a frame
           number at most ``reset_max_start``: the device restarted. The
           tracker re-bases on the new number.
========== ===================================================================

Arithmetic is modulo 2**32 throughout, so a wrap in the middle of a gap is
still a gap and never a reset. Forward jumps of 2**31 or more are read as
backward jumps (the usual serial-number-arithmetic convention, RFC 1982).

The tracker is pure bookkeeping; what to do about a gap (hold the last
frame, interpolate, count) is the caller's decision.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from .errors import LocalProtocolError

__all__ = ["FrameSequenceTracker", "SequenceEvent", "SequenceEventKind"]

_MOD = 1 << 32
_HALF = 1 << 31


class SequenceEventKind(enum.Enum):
    """What happened to the frame counter."""

    GAP = "gap"
    REPEAT = "repeat"
    WRAP = "wrap"
    OUT_OF_ORDER = "out_of_order"
    RESET = "reset"


@dataclass(frozen=True, slots=True)
class SequenceEvent:
    """One discontinuity of the frame counter.

    Parameters
    ----------
    kind : SequenceEventKind
        What happened.
    frame_number : int
        The frame number just observed.
    previous : int
        The tracker's last in-order frame number before it.
    missing : int
        Frames lost (GAP only; 0 otherwise).
    wrapped : bool
        True when the step crossed the u32 wrap (WRAP, or a GAP across it).
    """

    kind: SequenceEventKind
    frame_number: int
    previous: int
    missing: int = 0
    wrapped: bool = False


class FrameSequenceTracker:
    """Classify each observed frame number against the previous one.

    Parameters
    ----------
    reorder_window : int, optional
        Largest backward step (frames) taken as a late datagram rather than a
        device reset. Default 32 (about 0.27 s at 120 Hz).
    reset_max_start : int, optional
        A backward step to a frame number at most this value is always a
        reset (devices restart counting at 0 or 1). Default 1.

    Attributes
    ----------
    frames, gaps, missing_frames, repeats, wraps, out_of_order, resets : int
        Running counts.
    last_frame_number : int or None
        High-water mark (``None`` before the first frame).
    """

    def __init__(self, *, reorder_window: int = 32, reset_max_start: int = 1) -> None:
        if not 0 <= reorder_window < _HALF:
            raise LocalProtocolError(f"reorder_window {reorder_window} must be in 0..2**31-1")
        if reset_max_start < 0:
            raise LocalProtocolError("reset_max_start must be >= 0")
        self.reorder_window = reorder_window
        self.reset_max_start = reset_max_start
        self.last_frame_number: int | None = None
        self.frames = 0
        self.gaps = 0
        self.missing_frames = 0
        self.repeats = 0
        self.wraps = 0
        self.out_of_order = 0
        self.resets = 0

    def reset(self) -> None:
        """Forget the previous frame (a new connection); counts are kept."""
        self.last_frame_number = None

    def observe(self, frame_number: int) -> SequenceEvent | None:
        """Account for one received frame number.

        Parameters
        ----------
        frame_number : int
            u32 counter of the frame just received.

        Returns
        -------
        SequenceEvent or None
            ``None`` when the number is exactly previous + 1 (or the first one).
        """
        if not 0 <= frame_number < _MOD:
            raise LocalProtocolError(f"frame_number {frame_number} is outside u32")
        self.frames += 1
        prev = self.last_frame_number
        if prev is None:
            self.last_frame_number = frame_number
            return None
        delta = (frame_number - prev) % _MOD
        if delta == 1:
            self.last_frame_number = frame_number
            if frame_number == 0:
                self.wraps += 1
                return SequenceEvent(SequenceEventKind.WRAP, frame_number, prev, 0, True)
            return None
        if delta == 0:
            self.repeats += 1
            return SequenceEvent(SequenceEventKind.REPEAT, frame_number, prev)
        if delta < _HALF:
            self.last_frame_number = frame_number
            wrapped = frame_number < prev
            if wrapped:
                self.wraps += 1
            self.gaps += 1
            self.missing_frames += delta - 1
            return SequenceEvent(SequenceEventKind.GAP, frame_number, prev, delta - 1, wrapped)
        back = _MOD - delta
        if back <= self.reorder_window and frame_number > self.reset_max_start:
            self.out_of_order += 1
            return SequenceEvent(SequenceEventKind.OUT_OF_ORDER, frame_number, prev)
        self.last_frame_number = frame_number
        self.resets += 1
        return SequenceEvent(SequenceEventKind.RESET, frame_number, prev)
