"""The summary ``facestream serve`` prints when it stops, and the record it returns."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from facestream.service.console import OperatorConsole
from facestream.service.rate_check import StreamRateMonitor
from facestream.service.replay_source import ReplaySource
from facestream.service.sources import SerialSource, UdpSource
from facestream.service.status import LatencyRecorder, ServerStats

__all__ = ["ServeSummary", "summary_lines"]


@dataclass
class ServeSummary:
    """What a run did (also printed as text).

    Attributes
    ----------
    reason : str
        Why it stopped (``"SIGINT"``, ``"end of replay"``, ...).
    frames_in, frames_out : int
        Frames decoded, frames handed to the sinks.
    corrupt : int
        Corrupt packets.
    latency_p50_ms, latency_p99_ms : float
        Packet received -> datagram sent, whole run.
    sinks : dict
        Sink name -> ``{"sent", "dropped", "errors"}``.
    replay_timing_error_ms : dict
        ``{"p50", "p99", "max"}`` of replay dispatch minus deadline (replay only).
    text : str
        The printed summary.
    """

    reason: str = ""
    elapsed_s: float = 0.0
    frames_in: int = 0
    frames_out: int = 0
    corrupt: int = 0
    sequence_events: dict[str, int] = field(default_factory=dict)
    filled: int = 0
    held: int = 0
    latency_p50_ms: float = float("nan")
    latency_p99_ms: float = float("nan")
    latency_max_ms: float = float("nan")
    sinks: dict[str, dict[str, int]] = field(default_factory=dict)
    replay_timing_error_ms: dict[str, float] = field(default_factory=dict)
    outages: int = 0
    recording_failed: bool = False
    text: str = ""


def summary_lines(
    sources: Sequence[object],
    stats: ServerStats,
    device_latency: LatencyRecorder,
    console: OperatorConsole,
    *,
    rate_monitor: StreamRateMonitor | None = None,
) -> tuple[list[str], dict[str, float]]:
    """The summary's lines about sources, loss and delay, and the replay timing figures (ms).

    Corrupt packets get a line per source: the count of each reason and the
    last one in the decoder's words (what the sender should change).
    """
    extra: list[str] = []
    timing: dict[str, float] = {}
    for source, counts in stats.corrupt_by_source.items():
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
        extra.append(
            f"corrupt packets{' from ' + source if source else ''}: {reasons}; last: "
            f"{stats.last_corrupt_by_source.get(source, '')}"
        )
    if rate_monitor is not None:
        line = rate_monitor.summary_line()
        if line is not None:
            extra.append(line)
    for s in sources:
        if isinstance(s, ReplaySource) and s.timing_error.count:
            e50, e99 = s.timing_error.session_percentiles()
            timing = {
                "p50": e50 / 1000.0,
                "p99": e99 / 1000.0,
                "max": s.timing_error.max_us / 1000.0,
            }
            extra.append(
                f"replay timing error (dispatch - deadline): p50 {timing['p50']:.3f} ms, "
                f"p99 {timing['p99']:.3f} ms, max {timing['max']:.3f} ms over "
                f"{s.timing_error.count} records"
            )
        if isinstance(s, SerialSource):
            extra.append(f"{s.name}: {s.connections} connection(s), {s.outages} outage(s)")
        if isinstance(s, UdpSource) and s.granted_buffer_bytes:
            extra.append(
                f"{s.name}: receive buffer {s.granted_buffer_bytes // 1024} KiB granted, "
                f"{s.kernel_drops} datagram(s) dropped by the kernel (buffer full)"
            )
    if device_latency.count:
        d50, d99 = device_latency.session_percentiles()
        extra.append(
            f"latency against device time (capture -> sent, relative to the least-delayed "
            f"frame): p50 {d50 / 1000.0:.3f} ms, p99 {d99 / 1000.0:.3f} ms"
        )
    extra.append(
        f"frames missing (from the frame numbers) {stats.frames_missing}"
        + (f"; dropped by the kernel {stats.kernel_drops}" if stats.kernel_drops else "")
    )
    if console.dropped or console.suppressed:
        extra.append(
            f"operator lines dropped (slow output) {console.dropped}, "
            f"repeats folded {console.suppressed}"
        )
    if stats.head_frames:
        extra.append(f"head pose removed in {stats.head_frames} frames")
    if stats.processing_errors:
        extra.append(f"processing errors {stats.processing_errors}")
    if stats.rejected_senders:
        extra.append(f"datagrams from senders not allowed: {stats.rejected_senders}")
    return extra, timing
