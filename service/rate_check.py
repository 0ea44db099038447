"""The stream's frame rate, measured from device times, against the model's.

A model is calibrated at one rate (``calibrate --rate native|HZ``) and its
rate is what LSL announces as the nominal rate and what the renderer writes
into a video. A 200 Hz Qualisys stream served with a 120 Hz model still
works frame by frame, but anything that trusts the nominal rate (an XDF
analysis, a video's timing) is then wrong. :class:`StreamRateMonitor` is a
sink like the others: it reads each batch's device times, keeps the last
intervals in a ring, and every few hundred frames takes their median (gaps,
resets and late frames do not move a median). When the measured rate
differs from the model's by more than 2 %, it says so once; the status line
and the summary give the measured rate.

What LSL announces is fixed when its outlet is made, before the first
frame. :func:`announced_rate_hz` picks it: the model's rate, unless every
source is a replay whose device times run at one other rate (measured on
their first records), which is then the stream's real rate.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from facestream.service.config import ConfigError
from facestream.service.recording_files import log_device_rate_hz
from facestream.service.results import BatchResult
from facestream.service.sources import parse_source_url
from numpy.typing import NDArray

__all__ = ["StreamRateMonitor", "announced_rate_hz"]

_MAX_INTERVAL_US = 1_000_000
"""Intervals longer than a second are outages or resets, not the frame period."""
_MIN_INTERVALS = 8
"""Fewer intervals than this at the end of a run give no measured rate."""


def announced_rate_hz(
    model_rate_hz: float, sources: Sequence[str], *, tolerance: float = 0.02
) -> tuple[float, str | None]:
    """The nominal rate for LSL, and what to tell the operator when it is not the model's.

    Parameters
    ----------
    model_rate_hz : float
        The model's rate, Hz.
    sources : sequence of str
        The ``--source`` URLs.
    tolerance : float
        Relative difference below which the model's rate is kept.

    Returns
    -------
    rate_hz : float
        The replays' device rate where every source is a replay, they agree
        and their rate differs from the model's; the model's rate otherwise.
    note : str or None
        A line for the operator when the replays' rate is announced.
    """
    model_rate_hz = float(model_rate_hz)
    rates: list[float] = []
    for text in sources:
        if not text.lower().startswith("replay://"):
            return model_rate_hz, None  # a live source: its rate is known only once it runs
        try:
            rate = log_device_rate_hz(parse_source_url(text).target)
        except ConfigError:  # the source reports a bad URL itself, later
            return model_rate_hz, None
        if rate is None:
            return model_rate_hz, None
        rates.append(rate)
    if not rates:
        return model_rate_hz, None
    lo, hi = min(rates), max(rates)
    if hi - lo > tolerance * lo or abs(lo - model_rate_hz) <= tolerance * model_rate_hz:
        return model_rate_hz, None
    rate_hz = round(lo, 3)
    return rate_hz, (
        f"LSL announces {rate_hz:g} Hz, the replayed log's device rate, not the model's "
        f"{model_rate_hz:g} Hz"
    )


class StreamRateMonitor:
    """Measure the frame rate from device times; report a mismatch with the model's rate.

    Parameters
    ----------
    model_rate_hz : float
        The rate the model was calibrated at, Hz.
    say : callable
        Writes an operator message (never blocks).
    tolerance : float
        Relative difference above which the rates are said to differ (0.02).
    window : int
        Intervals kept for the median.
    check_every : int
        Intervals between two measurements.
    announced_hz : float, optional
        The rate LSL announces (:func:`announced_rate_hz`); the model's by default.

    Attributes
    ----------
    rate_hz : float
        The last measured rate, Hz (NaN before the first measurement).
    mismatch_said : bool
        The mismatch message was said (it is said once).
    """

    def __init__(
        self,
        model_rate_hz: float,
        *,
        say: Callable[[str], None],
        tolerance: float = 0.02,
        window: int = 512,
        check_every: int = 120,
        announced_hz: float | None = None,
    ) -> None:
        self.model_rate_hz = float(model_rate_hz)
        self.announced_hz = self.model_rate_hz if announced_hz is None else float(announced_hz)
        self.say = say
        self.tolerance = tolerance
        self.check_every = check_every
        self.rate_hz = math.nan
        self.mismatch_said = False
        # Plain ints: a live frame's few scalar steps cost less than numpy element access.
        self._ring = [0] * window
        self._window = window
        self._pos = 0
        self._filled = 0
        self._since_check = 0
        self._last_us: int | None = None

    def offer_batch(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> None:
        n = batch.count
        times = batch.device_times_us
        last = self._last_us
        if n == 1:  # a live frame: scalar work only
            now = times.item(0)
            self._last_us = now
            if last is not None and 0 < now - last <= _MAX_INTERVAL_US:
                pos = self._pos
                self._ring[pos] = now - last
                pos += 1
                self._pos = 0 if pos == self._window else pos
                if self._filled < self._window:
                    self._filled += 1
                self._since_check += 1
        else:
            t = times[:n]
            steps = np.diff(t) if last is None else np.diff(t, prepend=last)
            steps = steps[(steps > 0) & (steps <= _MAX_INTERVAL_US)]
            self._last_us = int(t[-1])
            self._push(steps)
        if self._since_check >= self.check_every:
            self._measure()

    def _push(self, steps: NDArray[np.int64]) -> None:
        w = self._window
        values = steps[-w:].tolist()
        for v in values:  # at most one window of ints per batch
            self._ring[self._pos] = v
            self._pos = (self._pos + 1) % w
        self._filled = min(self._filled + len(values), w)
        self._since_check += len(values)

    def _measure(self) -> None:
        self._since_check = 0
        median_us = float(np.median(self._ring[: self._filled]))  # every check_every frames
        if median_us <= 0:
            return
        self.rate_hz = 1e6 / median_us
        if self.differs and not self.mismatch_said:
            self.mismatch_said = True
            self.say(
                f"STREAM RATE {self.rate_hz:.1f} Hz (from the device times) differs from the "
                f"model's {self.model_rate_hz:g} Hz: LSL announces {self.announced_hz:g} Hz "
                f"and a render is timed at {self.model_rate_hz:g} Hz; calibrate on this "
                "system's data with 'facestream calibrate --rate native'"
            )

    @property
    def differs(self) -> bool:
        """The measured rate differs from the model's by more than the tolerance."""
        rate = self.rate_hz
        return rate == rate and abs(rate - self.model_rate_hz) > self.tolerance * self.model_rate_hz

    def note(self) -> str:
        """The status line's part: empty while the rates agree (or nothing was measured)."""
        if not self.differs:
            return ""
        return f"STREAM RATE {self.rate_hz:.1f} Hz, model {self.model_rate_hz:g} Hz"

    def summary_line(self) -> str | None:
        """The summary's line (measuring what came since the last check), or None."""
        if self._since_check and self._filled >= _MIN_INTERVALS:
            self._measure()
        if self.rate_hz != self.rate_hz:
            return None
        verdict = "DIFFERS from" if self.differs else "matches"
        return (
            f"stream rate (device times) {self.rate_hz:.1f} Hz; {verdict} the model's "
            f"{self.model_rate_hz:g} Hz"
        )
