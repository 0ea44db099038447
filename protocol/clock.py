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

:class:`DriftClock` is the same idea for outputs that must carry the
device's timing *and* follow the host clock over hours (LSL time stamps on
``local_clock()``): the running minimum of ``seen`` becomes a lower envelope
(the least-delayed frame of each ``block_s`` of device time), and a straight
line fitted through the envelope of the last ``window_s`` gives the offset
and its drift (the device's crystal against the host's, in ppm). A frame's
time is ``device_time + line(device_time)``: consecutive frames are spaced
by the device's own intervals scaled by ``1 + drift``, so the host's
scheduling jitter does not reach them. The same jump rule re-bases the fit.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import LocalProtocolError

__all__ = ["CaptureClock", "DriftClock"]

SLEW_S_PER_FRAME = 1e-5
"""How far the offset may rise per frame, seconds (10 µs)."""
REBASE_JUMP_S = 0.5
"""A ``seen`` offset this much above the estimate re-bases it, seconds."""
ENVELOPE_TOL_S = 0.002
"""DriftClock: envelope points this far above the fitted line (or 4 MADs) are left out, s."""
LATE_CONFIRM_S = 2.0
"""DriftClock: device time frames must stay this late before the fit is redone, seconds.
Shorter runs of late frames are a stall on the way (their stamps keep the fit)."""
MAX_DRIFT_PPM = 1000.0
"""Largest drift :class:`DriftClock` believes, ppm: crystals are within
±100 ppm; a steeper envelope (a replay faster or slower than real time) is
not a clock, and the running minimum is used instead."""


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


class DriftClock:
    """Map device times (µs) onto a host clock (s) with an online offset and drift fit.

    Parameters
    ----------
    block_s : float
        Device time per envelope point, s: the least-delayed frame of each
        block is kept (0.25 s holds 30 frames at 120 Hz).
    window_s : float
        Device time the line is fitted over, s.
    min_span_s : float
        Span of envelope points needed before a drift is fitted, s; until
        then the offset is the running minimum of ``seen`` and the drift 0.

    Attributes
    ----------
    offset_s : float
        The offset at the last mapped frame, s (``host - device``).
    drift_ppm : float
        The fitted drift of the host clock against the device's, ppm.

    Examples
    --------
    >>> clock = DriftClock()
    >>> clock.host_time_s(0, now_s=100.002)  # the first frame: 2 ms in transit
    100.002
    >>> round(clock.host_time_s(8333, now_s=100.0131), 6)  # 2.8 ms later than that
    100.010333
    """

    __slots__ = (
        "_block",
        "_block_dev_s",
        "_block_seen_s",
        "_fit",
        "_last_dev_s",
        "_last_host_s",
        "_late_since_dev_s",
        "_min_seen_s",
        "_points",
        "block_s",
        "drift_ppm",
        "min_span_s",
        "offset_s",
    )

    def __init__(
        self, *, block_s: float = 0.25, window_s: float = 30.0, min_span_s: float = 1.0
    ) -> None:
        if not (block_s > 0 and window_s >= 2 * block_s and min_span_s >= 0):
            raise LocalProtocolError(
                f"DriftClock needs block_s > 0, window_s >= 2 block_s and min_span_s >= 0, "
                f"got {block_s}, {window_s}, {min_span_s}"
            )
        self.block_s = float(block_s)
        self.min_span_s = float(min_span_s)
        self._points: deque[tuple[float, float]] = deque(maxlen=max(2, round(window_s / block_s)))
        self.offset_s = math.nan
        self.drift_ppm = 0.0
        self._last_host_s = -math.inf  # stamps never go back, across re-bases too
        self._reset()

    def _reset(self) -> None:
        self._points.clear()
        self._block = -(1 << 62)
        self._block_dev_s = 0.0
        self._block_seen_s = math.inf
        self._min_seen_s = math.inf
        self._fit: tuple[float, float, float] | None = None  # (ref_dev_s, offset_s, slope)
        self.drift_ppm = 0.0
        self._last_dev_s = -math.inf
        self._late_since_dev_s = math.nan  # first frame of the current run of late frames

    def _offset_at(self, dev_s: float) -> float:
        fit = self._fit
        if fit is None:
            return self._min_seen_s
        ref, offset, slope = fit
        return offset + slope * (dev_s - ref)

    def _refit(self) -> None:
        pts = self._points
        if len(pts) < 2 or pts[-1][0] - pts[0][0] < self.min_span_s:
            self._fit = None
            return
        dev = np.fromiter((p[0] for p in pts), dtype=np.float64, count=len(pts))
        seen = np.fromiter((p[1] for p in pts), dtype=np.float64, count=len(pts))
        keep = np.ones(dev.shape[0], dtype=bool)
        for _ in range(3):
            ref = float(dev[keep].mean())
            x = dev[keep] - ref
            if x.shape[0] < 2 or not np.dot(x, x) > 0:
                self._fit = None
                return
            y = seen[keep]
            slope = float(np.dot(x, y - y.mean()) / np.dot(x, x))
            mean = float(y.mean())
            # Blocks whose least-delayed frame was still held up (a stall on
            # the way) sit far above the others and would tilt the line for
            # the whole window: fit again without them.
            used = keep
            resid = seen - (mean + slope * (dev - ref))
            centre = float(np.median(resid))
            spread = float(np.median(np.abs(resid - centre)))
            again = resid <= centre + max(ENVELOPE_TOL_S, 4.0 * spread)
            if np.array_equal(again, keep):
                break
            keep = again
        line = mean + slope * (dev[used] - ref)
        # Down to the envelope: the line passes under every least-delayed
        # frame it was fitted on, so a frame is never placed after it was
        # received.
        offset = mean - float(np.max(line - seen[used]))
        if abs(slope) * 1e6 > MAX_DRIFT_PPM:
            self._fit = None
            return
        self._fit = (ref, offset, slope)
        self.drift_ppm = slope * 1e6

    def host_time_s(self, device_time_us: int, now_s: float) -> float:
        """The host time of one frame, and update the fit.

        Parameters
        ----------
        device_time_us : int
            The frame's device time, microseconds (device epoch).
        now_s : float
            When it was received, host seconds.

        Returns
        -------
        float
            The frame's capture time on the host clock, at most ``now_s``.
        """
        dev_s = device_time_us * 1e-6
        seen = now_s - dev_s
        predicted = self._offset_at(dev_s)
        late = False
        if math.isfinite(predicted):
            if dev_s < self._last_dev_s - REBASE_JUMP_S or seen < predicted - REBASE_JUMP_S:
                self._reset()  # the device clock went back or leapt ahead: a reset, a new device
            elif dev_s < self._last_dev_s:
                # A datagram reordered on the way (NatNet, QTM over UDP pass
                # them on): stamped by the fit, which it leaves alone.
                return self._stamp(dev_s + predicted, now_s)
            elif seen > predicted + REBASE_JUMP_S:
                # Late: a stall on the way (the frames are stamped by the fit,
                # which is what they were) unless it lasts; then the device
                # clock itself has stopped or slowed, and the fit is redone.
                if math.isnan(self._late_since_dev_s):
                    self._late_since_dev_s = dev_s
                if dev_s - self._late_since_dev_s >= LATE_CONFIRM_S:
                    self._reset()
                else:
                    late = True
            else:
                self._late_since_dev_s = math.nan
        self._last_dev_s = dev_s
        if late:  # kept out of the envelope and the minimum
            return self._stamp(dev_s + predicted, now_s)
        block = math.floor(dev_s / self.block_s)
        if block != self._block:
            if math.isfinite(self._block_seen_s):
                self._points.append((self._block_dev_s, self._block_seen_s))
                self._refit()
            self._block = block
            self._block_seen_s = math.inf
        if seen < self._block_seen_s:
            self._block_seen_s = seen
            self._block_dev_s = dev_s
        if seen < self._min_seen_s:
            self._min_seen_s = seen
        offset = self._offset_at(dev_s)
        self.offset_s = offset
        return self._stamp(dev_s + offset, now_s)

    def estimate_s(self, device_time_us: int) -> float:
        """The host time the current estimate gives ``device_time_us``; nothing is updated.

        For frames that were held back while the estimate settled: mapped
        afterwards, they get the offset learned from the frames after them
        too (NaN before the first frame).
        """
        dev_s = device_time_us * 1e-6
        offset = self._offset_at(dev_s)
        return dev_s + offset if math.isfinite(offset) else math.nan

    def _stamp(self, host_s: float, now_s: float) -> float:
        # Never after the frame was received, never before the last stamp
        # (LSL consumers and XDF readers assume non-decreasing times): a
        # first frame that arrived late is followed by stamps equal to it
        # until the estimate catches up.
        if host_s > now_s:
            host_s = now_s
        if host_s < self._last_host_s:
            host_s = self._last_host_s
        self._last_host_s = host_s
        return host_s

    def host_times_s(
        self, device_times_us: ArrayLike | Sequence[int], now_s: float
    ) -> NDArray[np.float64]:
        """Host times of consecutive frames received together (shape (n_frames,)).

        Calls :meth:`host_time_s` for each frame in order.

        Parameters
        ----------
        device_times_us : array_like of int, shape (n_frames,)
            Device times, microseconds.
        now_s : float
            When they were received, host seconds.
        """
        times = np.asarray(device_times_us)
        if times.ndim != 1 or (times.size and times.dtype.kind not in "iu"):
            raise LocalProtocolError(
                f"device_times_us must be a 1-D integer array, got {times.dtype}{times.shape}"
            )
        update = self.host_time_s
        return np.array([update(t, now_s) for t in times.tolist()], dtype=np.float64)
