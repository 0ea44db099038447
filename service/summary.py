"""The summary ``facestream serve`` prints when it stops, and the record it returns."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from facestream.service.console import OperatorConsole
from facestream.service.rate_check import StreamRateMonitor
from facestream.service.replay_source import ReplaySource
from facestream.service.sources import SerialSource, UdpSource
from facestream.service.status import LatencyRecorder, ServerStats, format_summary

if TYPE_CHECKING:  # the server imports this module
    from facestream.service.server import StreamServer

__all__ = ["ServeSummary", "serve_summary", "summary_lines"]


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
    if stats.frames_held_back:
        extra.append(
            f"frames held back by the source (labels or model definition not known): "
            f"{stats.frames_held_back}"
        )
    return extra, timing


def serve_summary(server: StreamServer) -> ServeSummary:
    """The summary a server prints and returns when it stops."""
    p50, p99 = server.latency.session_percentiles()
    snap = server.snapshot_at(p50, p99)
    extra, timing = summary_lines(
        server.sources,
        server.stats,
        server.ingest.device_latency,
        server.console,
        rate_monitor=server.rate_monitor,
    )
    text = format_summary(
        snap,
        reason=server.stop_reason or "stopped",
        session_p50_us=p50,
        session_p99_us=p99,
        max_us=server.latency.max_us if server.latency.count else float("nan"),
        corrupt_by_reason=dict(server.stats.corrupt_by_reason),
        outages=server.stats.outages,
        extra=extra,
    )
    return ServeSummary(
        reason=server.stop_reason or "stopped",
        elapsed_s=snap.elapsed_s,
        frames_in=snap.frames_in,
        frames_out=snap.frames_out,
        corrupt=snap.corrupt,
        sequence_events=dict(snap.sequence_events),
        filled=snap.filled,
        held=snap.held,
        latency_p50_ms=p50 / 1000.0,
        latency_p99_ms=p99 / 1000.0,
        latency_max_ms=(server.latency.max_us / 1000.0) if server.latency.count else float("nan"),
        sinks={
            s.name: {"sent": s.sent, "dropped": s.dropped, "errors": s.errors} for s in snap.sinks
        },
        replay_timing_error_ms=timing,
        outages=server.stats.outages,
        recording_failed=server.recorder is not None and server.recorder.failed,
        text=text,
    )
