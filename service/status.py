"""Counters, latency percentiles and the status line the server prints.

The server runs for hours, so everything here is bounded: counters are plain
ints, and latencies go into two fixed-size structures that never grow:

* a ring of the most recent latencies (float64 µs) for the periodic status
  line, so that p50/p99 describe the last few seconds, not the whole run;
* a histogram with 1 µs bins up to 100 ms (plus one overflow bin) for the
  end-of-run summary, so that session percentiles are exact to 1 µs without
  keeping every sample.

Latency is measured from the moment a packet was handed to the server by its
transport (``time.perf_counter_ns()`` in ``data_received`` /
``datagram_received``, or the replay dispatch time) to the moment the last OSC
datagram of that frame was passed to ``transport.sendto``.

The status line is built by :func:`format_status` from a :class:`StatusSnapshot`
so that tests can check its content without a running server.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "LatencyRecorder",
    "ServerStats",
    "SinkStatus",
    "StatusSnapshot",
    "format_status",
    "format_summary",
]

_HIST_MAX_US = 100_000


class LatencyRecorder:
    """Bounded latency statistics in microseconds.

    Parameters
    ----------
    window : int
        Size of the ring of recent samples used for the status line.
    resolution_us : int
        Width of a histogram bin; the histogram spans ``100,000 * resolution_us``
        (100 ms at the default 1 µs; a queue in front of the server needs
        seconds: 100 µs bins span 10 s).
    """

    def __init__(self, window: int = 8192, *, resolution_us: int = 1) -> None:
        self._res = float(resolution_us)
        self._inv_res = 1.0 / self._res
        self._ring = np.zeros(window)
        self._window = window
        self._pos = 0
        self._filled = 0
        self._since_status = 0
        self.hist = np.zeros(_HIST_MAX_US + 1, dtype=np.int64)
        self.count = 0
        self.max_us = 0.0

    def add_ns(self, latency_ns: int) -> None:
        """Record one latency given in nanoseconds."""
        us = latency_ns * 1e-3
        pos = self._pos
        self._ring[pos] = us
        pos += 1
        self._pos = 0 if pos == self._window else pos
        if self._filled < self._window:
            self._filled += 1
        self._since_status += 1
        b = int(us * self._inv_res)
        self.hist[b if b < _HIST_MAX_US else _HIST_MAX_US] += 1
        self.count += 1
        if us > self.max_us:
            self.max_us = us

    def add_many_ns(self, now_ns: int, receive_ns: NDArray[np.int64] | Sequence[int]) -> None:
        """Record ``now_ns - receive_ns[i]`` for each i (a batch sent at ``now_ns``)."""
        if len(receive_ns) == 1:  # a live frame: the scalar form, no array work
            self.add_ns(now_ns - int(receive_ns[0]))
            return
        lat_us = (now_ns - np.asarray(receive_ns, dtype=np.int64)) * 1e-3
        count = lat_us.shape[0]
        if count == 0:
            return
        w = self._window
        if count >= w:
            self._ring[:] = lat_us[-w:]
            self._pos = 0
        else:
            pos = self._pos
            first = min(count, w - pos)
            self._ring[pos : pos + first] = lat_us[:first]
            if first < count:
                self._ring[: count - first] = lat_us[first:]
            self._pos = (pos + count) % w
        self._filled = min(w, self._filled + count)
        self._since_status += count
        bins = np.minimum((lat_us * self._inv_res).astype(np.int64), _HIST_MAX_US)
        np.add.at(self.hist, bins, 1)
        self.count += count
        top = float(lat_us.max())
        if top > self.max_us:
            self.max_us = top

    def recent_percentiles(self) -> tuple[float, float, int]:
        """p50, p99 (µs) and count of the samples since the last call (at most ``window``).

        Returns NaNs when there were none.
        """
        n = min(self._since_status, self._filled)
        self._since_status = 0
        if n == 0:
            return math.nan, math.nan, 0
        end = self._pos
        if n <= end:
            vals = self._ring[end - n : end]
        else:
            vals = np.concatenate((self._ring[self._window - (n - end) :], self._ring[:end]))
        p50, p99 = np.percentile(vals, [50.0, 99.0])
        return float(p50), float(p99), n

    def session_percentiles(self, qs: tuple[float, ...] = (50.0, 99.0)) -> list[float]:
        """Percentiles (µs, at the histogram's resolution, upper bin edge) over the whole run."""
        return histogram_percentiles(self.hist, qs, resolution_us=self._res, max_us=self.max_us)

    def session_values(self) -> NDArray[np.int64]:
        """The histogram counts (bin i = [i, i+1) resolutions; the last bin is the overflow)."""
        return self.hist


def histogram_percentiles(
    hist: NDArray[np.int64],
    qs: tuple[float, ...] = (50.0, 99.0),
    *,
    resolution_us: float = 1.0,
    max_us: float = math.inf,
) -> list[float]:
    """Percentiles of a latency histogram (bin i = [i, i+1) resolutions), µs, upper bin edge.

    ``hist`` may be the recorder's whole run or a window of it (the
    difference of two snapshots, as the web console takes); NaN when empty.
    An edge is capped at ``max_us``, the largest latency seen, and the last
    bin (the overflow) reads as ``max_us``.
    """
    total = int(hist.sum())
    if total == 0:
        return [math.nan for _ in qs]
    cum = np.cumsum(hist)
    out = []
    for q in qs:
        b = int(np.searchsorted(cum, max(1, math.ceil(q / 100.0 * total))))
        edge = (b + 1) * resolution_us
        out.append(min(edge, max_us) if b < _HIST_MAX_US else max_us)
    return out


@dataclass
class ServerStats:
    """The server's one counters record, shared by sources, ingest, pipeline and status."""

    packets_in: int = 0
    bytes_in: int = 0
    frames_in: int = 0
    frames_out: int = 0
    corrupt: int = 0
    corrupt_by_reason: dict[str, int] = field(default_factory=dict)
    # Bounded: one entry per source, each with at most one per CorruptReason.
    corrupt_by_source: dict[str, dict[str, int]] = field(default_factory=dict)
    last_corrupt_by_source: dict[str, str] = field(default_factory=dict)
    rejected_senders: int = 0
    kernel_drops: int = 0
    frames_missing: int = 0
    # Frames a live source (QTM, NatNet) read but never sent on: their labels or
    # model definition were not (yet) known, or had changed.
    frames_held_back: int = 0
    processing_errors: int = 0
    filled: int = 0
    held: int = 0
    head_frames: int = 0
    sequence_events: dict[str, int] = field(default_factory=dict)
    last_sequence_event: str = ""
    source_state: str = "starting"
    outages: int = 0
    marker_set_message: str = ""
    notes: list[str] = field(default_factory=list)
    annotations: int = 0
    last_annotation: str = ""
    last_annotation_time_us: int = 0

    def count_corrupt(self, reason: str, detail: str = "", source: str = "") -> None:
        """A corrupt packet: counted by reason, per source, with the decoder's words kept.

        Parameters
        ----------
        reason : str
            The :class:`facestream.protocol.errors.CorruptReason` value.
        detail : str
            The decoder's message (``CorruptFrame.detail``): what is wrong and
            what the sender should change. The last one of each source is kept.
        source : str
            The source's name (empty: not known).
        """
        self.corrupt += 1
        self.corrupt_by_reason[reason] = self.corrupt_by_reason.get(reason, 0) + 1
        counts = self.corrupt_by_source.setdefault(source, {})
        counts[reason] = counts.get(reason, 0) + 1
        self.last_corrupt_by_source[source] = f"{reason}: {detail}" if detail else reason

    def corrupt_note(self) -> str:
        """Per source: the count of each reason and the last reason in the decoder's words.

        Examples
        --------
        >>> st = ServerStats()
        >>> st.count_corrupt("type", "OSC address '/x' is not '/face/in/markers'", "osc :9101")
        >>> st.corrupt_note()
        "osc :9101: type 1; last: type: OSC address '/x' is not '/face/in/markers'"
        """
        parts = []
        for source, counts in self.corrupt_by_source.items():
            text = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
            text += f"; last: {self.last_corrupt_by_source.get(source, '')}"
            parts.append(f"{source}: {text}" if source else text)
        return " / ".join(parts)  # never " | ", which separates the status line's fields

    def count_annotation(self, text: str, time_us: int) -> None:
        """An experiment annotation (a trial label, an event) arrived: it is the current one."""
        self.annotations += 1
        self.last_annotation = text
        self.last_annotation_time_us = int(time_us)

    def count_sequence(self, kind: str, text: str) -> None:
        self.sequence_events[kind] = self.sequence_events.get(kind, 0) + 1
        self.last_sequence_event = text


@dataclass(frozen=True)
class SinkStatus:
    """One sink's counters as shown on the status line."""

    name: str
    sent: int
    dropped: int
    errors: int
    note: str = ""


@dataclass(frozen=True)
class StatusSnapshot:
    """Everything one status line shows."""

    elapsed_s: float
    frames_in: int
    frames_out: int
    rate_in_hz: float
    corrupt: int
    sequence_events: dict[str, int]
    filled: int
    held: int
    latency_p50_us: float
    latency_p99_us: float
    sinks: tuple[SinkStatus, ...]
    source_state: str
    rejected_senders: int = 0
    processing_errors: int = 0
    frames_missing: int = 0
    corrupt_note: str = ""
    rate_note: str = ""


def _ms(us: float) -> str:
    return "-" if us != us else f"{us / 1000.0:.3f}"


def format_status(s: StatusSnapshot) -> str:
    """The periodic status line.

    Examples
    --------
    >>> snap = StatusSnapshot(2.0, 240, 240, 120.0, 0, {}, 0, 0, 210.0, 450.0, (), "replay")
    >>> format_status(snap).split(" | ")[0]
    '[serve 2.0s] in 240 (120.0/s) out 240'
    """
    seq = " ".join(f"{k} {v}" for k, v in sorted(s.sequence_events.items())) or "none"
    parts = [
        f"[serve {s.elapsed_s:.1f}s] in {s.frames_in} ({s.rate_in_hz:.1f}/s) out {s.frames_out}",
        f"corrupt {s.corrupt}",
        f"seq {seq}" + (f" missing {s.frames_missing}" if s.frames_missing else ""),
        f"filled {s.filled} held {s.held}",
        f"latency p50 {_ms(s.latency_p50_us)} ms p99 {_ms(s.latency_p99_us)} ms",
    ]
    for sink in s.sinks:
        text = f"{sink.name}: sent {sink.sent} dropped {sink.dropped} errors {sink.errors}"
        if sink.note:
            text += f" ({sink.note})"
        parts.append(text)
    if s.rejected_senders:
        parts.append(f"rejected senders {s.rejected_senders}")
    if s.processing_errors:
        parts.append(f"processing errors {s.processing_errors}")
    if s.corrupt and s.corrupt_note:
        parts.append(f"corrupt by reason: {s.corrupt_note}")
    if s.rate_note:
        parts.append(s.rate_note)
    parts.append(f"source {s.source_state}")
    return " | ".join(parts)


def format_summary(
    snapshot: StatusSnapshot,
    *,
    reason: str,
    session_p50_us: float,
    session_p99_us: float,
    max_us: float,
    corrupt_by_reason: dict[str, int],
    outages: int,
    extra: list[str] | None = None,
) -> str:
    """The multi-line summary printed when the server stops."""
    lines = [
        f"facestream serve stopped: {reason}",
        f"  ran {snapshot.elapsed_s:.2f} s; frames in {snapshot.frames_in}, "
        f"out {snapshot.frames_out}",
        f"  latency (packet received -> datagram sent): p50 {_ms(session_p50_us)} ms, "
        f"p99 {_ms(session_p99_us)} ms, max {_ms(max_us)} ms",
        f"  corrupt packets {snapshot.corrupt}"
        + (
            " (" + ", ".join(f"{k} {v}" for k, v in sorted(corrupt_by_reason.items())) + ")"
            if corrupt_by_reason
            else ""
        ),
        "  sequence events "
        + (" ".join(f"{k} {v}" for k, v in sorted(snapshot.sequence_events.items())) or "none"),
        f"  frames filled {snapshot.filled}, held {snapshot.held}; source outages {outages}",
    ]
    for sink in snapshot.sinks:
        line = f"  sink {sink.name}: sent {sink.sent}, dropped {sink.dropped}, errors {sink.errors}"
        if sink.note:
            line += f" ({sink.note})"
        lines.append(line)
    for e in extra or []:
        lines.append(f"  {e}")
    return "\n".join(lines)
