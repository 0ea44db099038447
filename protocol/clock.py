"""The capture clock: device timestamps to unix time, for OSC timetags.

An OSC bundle's timetag must be the frame's capture time, and never in the
future. The device clock has its own epoch (time since power-on is fine), so
the capture time is ``device_time + offset``, where the offset is learned
from the frames as they arrive:

* ``seen = receive_time - device_time`` is the offset plus the transport
  delay of that frame; the smallest ``seen`` (the least-delayed frame) is the
  best estimate, so the offset follows every new minimum down at once;
* between minima it slews up by at most 10 µs per frame, so that a device
  clock slower than the host's cannot drag timetags ever further into the past;
* when ``seen`` exceeds the offset by more than 0.5 s the device clock has
  jumped (a reset, a new device) and the offset is re-based on that frame;
* the result is clamped to the receive time, because a timetag in the future
  would make receivers hold the bundle back.

The class is sans-IO like the rest of this package: the caller passes the
receive time (``now_s``) in; nothing here reads a clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import LocalProtocolError

__all__ = ["CaptureClock"]

SLEW_S_PER_FRAME = 1e-5
"""How far the offset may rise per frame, seconds (10 µs)."""
REBASE_JUMP_S = 0.5
"""A ``seen`` offset this much above the estimate re-bases it, seconds."""


@dataclass(frozen=True, slots=True)
class _State:
    """An opaque, immutable snapshot of a :class:`CaptureClock`."""

    offset_s: float


class CaptureClock:
    """Map device times (µs, device epoch) to capture times (unix seconds).

    Examples
    --------
    >>> clock = CaptureClock()
    >>> clock.capture_time_s(1_000_000, now_s=1_700_000_000.25)  # the first frame
    1700000000.25
    >>> clock.capture_times_s([1_008_333, 1_016_667], now_s=1_700_000_000.3).round(6).tolist()
    [1700000000.258343, 1700000000.266687]
    """

    __slots__ = ("_offset_s",)

    def __init__(self) -> None:
        self._offset_s = math.inf  # no frame yet: the first one sets it

    def capture_time_s(self, device_time_us: int, now_s: float) -> float:
        """The capture time of one frame, and update the offset.

        Parameters
        ----------
        device_time_us : int
            The frame's device time, microseconds.
        now_s : float
            When it was received, unix seconds.

        Returns
        -------
        float
            Capture time, unix seconds, at most ``now_s``.
        """
        dev_s = device_time_us * 1e-6
        seen = now_s - dev_s
        offset = self._offset_s + SLEW_S_PER_FRAME
        if seen < offset or seen - offset > REBASE_JUMP_S:
            offset = seen
        self._offset_s = offset
        capture = dev_s + offset
        return now_s if capture > now_s else capture

    def capture_times_s(
        self, device_times_us: ArrayLike | Sequence[int], now_s: float
    ) -> NDArray[np.float64]:
        """Capture times of consecutive frames received together.

        Calls :meth:`capture_time_s` for each frame in order: the offset is a
        running minimum with a slew, so each frame depends on the one before.

        Parameters
        ----------
        device_times_us : array_like of int, shape (n_frames,)
            Device times, microseconds (u64 or int64).
        now_s : float
            When they were received, unix seconds.

        Returns
        -------
        ndarray of float64, shape (n_frames,)
            Capture times, unix seconds, each at most ``now_s``.
        """
        times = np.asarray(device_times_us)
        if times.ndim != 1 or (times.size and times.dtype.kind not in "iu"):
            raise LocalProtocolError(
                f"device_times_us must be a 1-D integer array, got {times.dtype}{times.shape}"
            )
        update = self.capture_time_s  # the one rule, frame by frame (about 0.3 µs each)
        return np.array([update(t, now_s) for t in times.tolist()], dtype=np.float64)

    def snapshot(self) -> object:
        """The clock's state, opaque and immutable, for :meth:`restore`."""
        return _State(self._offset_s)

    def restore(self, state: object) -> None:
        """Go back to a state from :meth:`snapshot` (of this or another clock)."""
        if not isinstance(state, _State):
            raise LocalProtocolError(
                f"restore() needs a CaptureClock.snapshot(), got {type(state).__name__}"
            )
        self._offset_s = state.offset_s
