"""The stream's frame rate, measured from device times, against the model's.

A model is calibrated at one rate (``calibrate --rate native|HZ``), the
rate its filters assume and the renderer writes into a video. A 200 Hz
Qualisys stream served with a 120 Hz model still works frame by frame, but
a video's timing is then wrong, and so would be an XDF analysis if LSL
announced the model's rate (it announces the stream's; below). :class:`StreamRateMonitor` is a
sink like the others: it reads each batch's device times, keeps the last
intervals in a ring, and every few hundred frames takes their median (gaps,
resets and late frames do not move a median). When the measured rate
differs from the model's by more than 2 %, it says so once; the status line
and the summary give the measured rate.

What LSL announces is fixed when its outlet is made. For replays it is
known before the first frame: :func:`announced_rate_hz` gives the logs'
device rate where every source is a replay at one rate (measured on their
first records), and the model's otherwise. A live source's rate is known
only once it streams, so :func:`announced_rate_hz` gives None and the LSL
sink measures it from the first half second of device times with
:func:`device_rate_hz` (the same median of intervals as the monitor's),
snapped by :func:`nominal_rate_hz` to a common mocap rate when it is within
1 % of one (unless a source says its rate first, as QTM does).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from facestream.service.config import ConfigError
from facestream.service.recording_files import log_device_rate_hz
from facestream.service.results import BatchResult
from facestream.service.sinks import BatchSink
from facestream.service.sources import parse_source_url
from numpy.typing import NDArray

__all__ = [
    "COMMON_RATES_HZ",
    "StreamRateMonitor",
    "announced_rate_hz",
    "device_rate_hz",
    "nominal_rate_hz",
]

_MAX_INTERVAL_US = 1_000_000
"""Intervals longer than a second are outages or resets, not the frame period."""
_MIN_INTERVALS = 8
"""Fewer intervals than this at the end of a run give no measured rate."""
COMMON_RATES_HZ = (
    24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 72.0, 90.0, 96.0, 100.0, 120.0, 144.0, 150.0,
    180.0, 200.0, 240.0, 250.0, 300.0, 360.0, 400.0, 480.0, 500.0, 600.0, 960.0, 1000.0,
)  # fmt: skip
"""Frame rates of mocap systems and cameras (Vicon, Qualisys, OptiTrack, video)."""


def _periods(steps_us: NDArray[np.int64]) -> NDArray[np.int64]:
    """The intervals that are frame periods: positive, at most a second (not an outage)."""
    return steps_us[(steps_us > 0) & (steps_us <= _MAX_INTERVAL_US)]


def _rate_of_periods_hz(periods_us: Sequence[int] | NDArray[np.int64]) -> float:
    """1e6 over the median period (a median: gaps, resets and late frames do not move it)."""
    median_us = float(np.median(periods_us)) if len(periods_us) else 0.0
    return 1e6 / median_us if median_us > 0 else math.nan


def device_rate_hz(device_times_us: Sequence[int] | NDArray[np.int64]) -> float:
    """The rate that device times run at, Hz, as :class:`StreamRateMonitor` measures it.

    Parameters
    ----------
    device_times_us : sequence of int, shape (n,)
        Consecutive frames' device times, µs.

    Returns
    -------
    float
        1e6 over the median of the intervals that are frame periods (0 < dt
        <= 1 s); NaN with fewer than 8 of them.

    Examples
    --------
    >>> device_rate_hz([0, 5000, 10000, 15000, 20000, 25000, 30000, 35000, 40000])
    200.0
    """
    times = np.asarray(device_times_us, dtype=np.int64)
    periods = _periods(np.subtract(times[1:], times[:-1]))
    return _rate_of_periods_hz(periods) if len(periods) >= _MIN_INTERVALS else math.nan


def nominal_rate_hz(measured_hz: float, *, tolerance: float = 0.01) -> float:
    """The rate to announce for a measured one: a common mocap rate within ``tolerance``.

    Parameters
    ----------
    measured_hz : float
        A measured rate (:func:`device_rate_hz`), Hz.
    tolerance : float
        Relative distance to a rate of :data:`COMMON_RATES_HZ` within which
        that rate is taken (0.01).

    Returns
    -------
    float
        The nearest common rate when within the tolerance, else the measured
        rate to 0.01 Hz.

    Examples
    --------
    >>> nominal_rate_hz(199.6), nominal_rate_hz(173.04)
    (200.0, 173.04)
    """
    nearest = min(COMMON_RATES_HZ, key=lambda r: abs(r - measured_hz))
    if abs(nearest - measured_hz) <= tolerance * nearest:
        return nearest
    return round(float(measured_hz), 2)


def announced_rate_hz(
    model_rate_hz: float, sources: Sequence[str], *, tolerance: float = 0.02
) -> tuple[float | None, str | None]:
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
    rate_hz : float or None
        None where a source is live (the LSL sink measures its rate once it
        streams); the replays' device rate where every source is a replay,
        they agree and their rate differs from the model's; the model's rate
        otherwise.
    note : str or None
        A line for the operator when the replays' rate is announced.
    """
    model_rate_hz = float(model_rate_hz)
    rates: list[float] = []
    for text in sources:
        if not text.lower().startswith("replay://"):
            return None, None  # a live source: its rate is known only once it streams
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


class StreamRateMonitor(BatchSink):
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
        The rate LSL announces (:func:`announced_rate_hz`); None: the rate
        the LSL sink measures on a live stream.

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
        self.announced_hz = None if announced_hz is None else float(announced_hz)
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
            self._last_us = int(t[-1])
            self._push(_periods(steps))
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
        rate = _rate_of_periods_hz(self._ring[: self._filled])  # every check_every frames
        if rate != rate:
            return
        self.rate_hz = rate
        if self.differs and not self.mismatch_said:
            self.mismatch_said = True
            lsl = (
                "LSL announces the stream's rate"
                if self.announced_hz is None
                else f"LSL announces {self.announced_hz:g} Hz"
            )
            self.say(
                f"STREAM RATE {self.rate_hz:.1f} Hz (from the device times) differs from the "
                f"model's {self.model_rate_hz:g} Hz: {lsl} "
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
