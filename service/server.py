"""The streaming server: sources, the per-frame pipeline, sinks, the status line.

Composition. :class:`StreamServer` owns one :class:`Ingest` (record, decode,
reconstruct, fan out), the sources that feed it, and the sinks it feeds. Its
:meth:`StreamServer.run` starts everything in one ``asyncio.TaskGroup``: each
source, each sink's drain task, the recorder's flush task, the status printer
and a stopper that waits for a stop request. The server stops when

* SIGINT or SIGTERM arrives (handlers installed with ``loop.add_signal_handler``,
  so the signal only sets an event; no ``KeyboardInterrupt`` lands in the
  middle of a write);
* a replay source reaches the end of its log;
* :meth:`StreamServer.request_stop` is called (tests, embedding);
* a source fails in a way retrying cannot fix (a UDP port already in use):
  the error propagates, after the sinks are closed.

Shutdown always runs the same steps: stop the sources, drain what the OSC
queues still hold, flush and close the recorder (so the log is readable to its
last record), stop the renderer thread, close the sockets, and print the
summary. The exit code of ``facestream serve`` is 0 for every stop except an
error.

The hot path is :meth:`Ingest.on_data`, called synchronously from the
transports' callbacks: record raw bytes, decode, track the frame counter,
reconstruct, hand the result to each sink's ``offer`` (which never blocks).
Nothing in it awaits, so one loop tick can process every packet that arrived.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np
from facestream.service.blas import limit_blas_threads
from facestream.service.config import ServeConfig, ServeError, parse_host_port
from facestream.service.pipeline import FramePipeline, MarkerSetReport
from facestream.service.sinks import LslSink, OscFanout, OscTargetSink, RecorderSink, RendererSink
from facestream.service.sources import (
    ReplaySource,
    SerialSource,
    SourceSpec,
    UdpSource,
    parse_source_url,
)
from facestream.service.status import (
    LatencyRecorder,
    ServerStats,
    StatusSnapshot,
    format_status,
    format_summary,
)

__all__ = ["Ingest", "ServeSummary", "StreamServer", "build_server"]


class _StopServer(Exception):
    """Raised inside the task group to end it."""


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
    text: str = ""


class _ArrayFrame:
    """A decoded frame as the pipeline reads it: ids tuple, positions (m, 3) array (reused)."""

    __slots__ = ("frame_number", "device_time_us", "marker_ids", "positions_mm")

    def __init__(self) -> None:
        self.frame_number = 0
        self.device_time_us = 0
        self.marker_ids: tuple[int, ...] = ()
        self.positions_mm: Any = None


class Ingest:
    """Record, decode and process every received packet; feed the sinks.

    Parameters
    ----------
    pipeline : FramePipeline
        The reconstruction engine.
    stats : ServerStats
        Counters.
    recorder : RecorderSink, optional
        Records raw packets before anything else happens to them.
    fanout : OscFanout, optional
        The OSC targets.
    sinks : list
        Other sinks with ``offer(result, receive_ns)``.
    say : callable
        Prints an operator message.
    """

    def __init__(
        self,
        pipeline: FramePipeline,
        stats: ServerStats,
        *,
        recorder: RecorderSink | None = None,
        fanout: OscFanout | None = None,
        sinks: list[Any] | None = None,
        say: Callable[[str], None] = print,
    ) -> None:
        from facestream.protocol.sequence import FrameSequenceTracker
        from facestream.protocol.stream import CorruptFrame, StreamDecoder, decode_datagram
        from facestream.service.fastpath import (
            RECORD_DTYPE,
            PacketBatchDecoder,
            RawPacket,
            stack_run,
        )
        from facestream.service.protocol_adapters import decode_osc_event

        self.pipeline = pipeline
        self.stats = stats
        self.recorder = recorder
        self.fanout = fanout
        self.sinks = list(sinks or [])
        self.say = say
        self._decoders: dict[str, Any] = {}
        self._trackers: dict[str, Any] = {}
        self._stream_decoder = StreamDecoder
        self._tracker_cls = FrameSequenceTracker
        self._corrupt_cls = CorruptFrame
        self._decode_datagram = decode_datagram
        self._decode_osc = decode_osc_event
        self._batch_decoder_cls = PacketBatchDecoder
        self._raw_cls = RawPacket
        self._stack_run = stack_run
        self._record_dtype = RECORD_DTYPE
        self._np_frombuffer = np.frombuffer
        self._ids_cache: dict[bytes, tuple[int, ...]] = {}
        self._frame: _ArrayFrame | None = None
        self._now_ns = time.perf_counter_ns
        self._t0_ns = time.perf_counter_ns()
        self._last_error = ""

    def receive_time_us(self, receive_ns: int) -> int:
        """Microseconds since the server started (the recorder's clock)."""
        return (receive_ns - self._t0_ns) // 1000

    def on_source_state(self, source: str, state: str) -> None:
        self.stats.source_state = state.split(": ", 1)[-1] if ": " in state else state
        self.say(state)

    def warm(self) -> None:
        """Run the last frame's per-frame work again, sending, counting and recording nothing.

        A source that knows when its next packet is due (the replay) calls this
        a moment before the deadline. On a machine that idles between 120 Hz
        frames, the first frame after a sleep runs on cold caches and branch
        predictors: measured here, the same reconstruction took ~110 us after
        an 8 ms sleep and ~15 us when warmed 1.5 ms before. The result buffers
        are rewritten with the values they already hold.
        """
        frame = self._frame
        if frame is None:
            return
        pipeline = self.pipeline
        counters = (
            pipeline.frames,
            pipeline.filled_frames,
            pipeline.held_frames,
            pipeline.head_frames,
        )
        # The OSC encoder's clock (device time -> wall time offset) must not see
        # an old frame again at a later wall time.
        encode = self.fanout.encode if self.fanout is not None else None
        clock_state = getattr(encode, "_offset_s", None)
        try:
            result = pipeline.process(frame)
            if encode is not None:
                encode(result)
        except Exception:  # warming is best effort; the real frame reports errors
            pass
        finally:
            (
                pipeline.frames,
                pipeline.filled_frames,
                pipeline.held_frames,
                pipeline.head_frames,
            ) = counters
            if clock_state is not None:
                encode._offset_s = clock_state  # type: ignore[union-attr]

    def on_data(self, kind: str, payload: bytes, receive_ns: int, source: str) -> None:
        """One transport callback's bytes: record, decode, process, fan out."""
        self.on_batch(kind, [payload], receive_ns, source)

    def on_batch(
        self, kind: str, payloads: list[bytes], receive_ns: int | list[int], source: str
    ) -> None:
        """Several payloads at once (a replay at speed 0); the same as ``on_data`` for each.

        Every payload is recorded first. Runs of consecutive valid packets
        with one marker set are then reconstructed and encoded as one batch
        (:meth:`FramePipeline.process_batch`); a lone packet takes the
        single-frame path, whose latency is lower.
        """
        stats = self.stats
        stats.packets_in += len(payloads)
        recorder = self.recorder
        t0 = self._t0_ns
        nbytes = 0
        for j, payload in enumerate(payloads):
            nbytes += len(payload)
            if recorder is not None:
                rns = receive_ns if isinstance(receive_ns, int) else receive_ns[j]
                recorder.record((rns - t0) // 1000, payload)
        stats.bytes_in += nbytes
        try:
            if kind == "osc":
                for j, payload in enumerate(payloads):
                    rns = receive_ns if isinstance(receive_ns, int) else receive_ns[j]
                    try:
                        event = self._decode_osc(payload, max(0, (rns - t0) // 1000))
                        self._event(event, rns, source)
                    except Exception as exc:
                        self._processing_error(exc)
                return
            dec = self._decoders.get(source)
            if dec is None:
                dec = self._decoders[source] = self._batch_decoder_cls(kind)
            self._dispatch(dec.decode(payloads, receive_ns), source)
        except Exception as exc:  # a bug in processing must not lose the stream
            self._processing_error(exc)

    def _processing_error(self, exc: Exception) -> None:
        self.stats.processing_errors += 1
        text = f"{type(exc).__name__}: {exc}"
        if text != self._last_error:
            self._last_error = text
            self.say(f"processing error (frame skipped, stream continues): {text}")

    def _dispatch(self, items: list[Any], source: str) -> None:
        # Each item (or run of raw packets) has its own guard: a processing bug
        # costs the frames it is in, never the rest of the chunk.
        raw_cls = self._raw_cls
        pending: list[Any] = []
        for item in items:
            if type(item) is raw_cls:
                pending.append(item)
                continue
            if pending:
                self._raw_frames_guarded(pending, source)
                pending = []
            try:
                self._event(item, getattr(item, "receive_ns", 0) or self._now_ns(), source)
            except Exception as exc:
                self._processing_error(exc)
        if pending:
            self._raw_frames_guarded(pending, source)

    def _raw_frames_guarded(self, packets: list[Any], source: str) -> None:
        try:
            self._raw_frames(packets, source)
        except Exception as exc:  # runs of several packets have their own guard inside
            self._processing_error(exc)

    def _raw_frames(self, packets: list[Any], source: str) -> None:
        if len(packets) == 1:
            p = packets[0]
            k = p.k
            rec = self._np_frombuffer(p.data, self._record_dtype, k, 16)
            key = rec["id"].tobytes()
            ids = self._ids_cache.get(key)
            if ids is None:
                as_tuple = tuple(rec["id"].tolist())
                if len(set(as_tuple)) != k:  # a repeated id: the protocol's report
                    self._event(self._decode_datagram(p.data), p.receive_ns, source)
                    return
                if len(self._ids_cache) > 256:
                    self._ids_cache.clear()
                ids = self._ids_cache[key] = as_tuple
            self._frame = frame = self._frame or _ArrayFrame()
            frame.frame_number = p.frame_number
            frame.device_time_us = p.device_time_us
            frame.marker_ids = ids
            frame.positions_mm = rec["xyz"]
            self._event(frame, p.receive_ns, source)
            return
        for run in self._stack_run(packets):
            if type(run) is not tuple:
                self._event(run, self._now_ns(), source)
                continue
            try:
                self._batch(run[0], run[1], run[2], source)
            except Exception as exc:
                self._processing_error(exc)

    def _batch(self, ids: tuple[int, ...], packets: list[Any], xyz: Any, source: str) -> None:
        stats = self.stats
        count = len(packets)
        stats.frames_in += count
        tracker = self._trackers.get(source)
        if tracker is None:
            tracker = self._trackers[source] = self._tracker_cls()
        frame_numbers = [p.frame_number for p in packets]
        observe = tracker.observe
        for fn in frame_numbers:
            seq = observe(fn)
            if seq is not None:
                self._sequence_event(seq)
        pipeline = self.pipeline
        batch = pipeline.process_batch(
            frame_numbers, [p.device_time_us for p in packets], ids, xyz
        )
        receive_ns = [p.receive_ns for p in packets]
        view = pipeline.frame_view
        fanout = self.fanout
        if fanout is not None:
            fanout.offer_batch(batch, receive_ns, view)
        for sink in self.sinks:
            offer_batch = getattr(sink, "offer_batch", None)
            if offer_batch is not None:
                offer_batch(batch, receive_ns, view)
            else:
                for i in range(count):
                    sink.offer(view(batch, i), receive_ns[i])
        stats.frames_out += count

    def _sequence_event(self, seq: Any) -> None:
        kind = seq.kind.value
        text = f"{kind} at frame {seq.frame_number} (previous {seq.previous}"
        text += f", {seq.missing} missing)" if seq.missing else ")"
        self.stats.count_sequence(kind, text)

    def _event(self, event: Any, receive_ns: int, source: str) -> None:
        stats = self.stats
        if type(event) is self._corrupt_cls:
            stats.count_corrupt(event.reason.value)
            return
        stats.frames_in += 1
        tracker = self._trackers.get(source)
        if tracker is None:
            tracker = self._trackers[source] = self._tracker_cls()
        seq = tracker.observe(event.frame_number)
        if seq is not None:
            self._sequence_event(seq)
        result = self.pipeline.process(event)
        fanout = self.fanout
        if fanout is not None:
            fanout.offer(result, receive_ns)
        for sink in self.sinks:
            sink.offer(result, receive_ns)
        stats.frames_out += 1


class StreamServer:
    """The running service (see the module docstring).

    Parameters
    ----------
    config : ServeConfig
        Merged options.
    model : RegionModelFile
        The loaded model.
    out : text stream
        Where status lines, messages and the summary go (default stderr).
    """

    def __init__(self, config: ServeConfig, model: Any, *, out: TextIO | None = None) -> None:
        self.config = config
        self.model = model
        self.out = out if out is not None else sys.stderr
        self.stats = ServerStats()
        self.latency = LatencyRecorder()
        self.messages: list[str] = []
        self.pipeline = FramePipeline(
            model,
            compute_mesh=config.mesh,
            min_observed_fraction=config.min_observed_fraction,
            on_marker_set=self._on_marker_set,
            mesh_every_frame=config.mesh_every_frame,
        )
        self.osc_targets: list[OscTargetSink] = []
        for i, text in enumerate(config.osc):
            host, port = parse_host_port(text, what="--osc")
            self.osc_targets.append(
                OscTargetSink(
                    host,
                    port,
                    queue_size=config.queue_size,
                    latency=self.latency if i == 0 else None,
                )
            )
        self.fanout: OscFanout | None = None
        if self.osc_targets:
            from facestream.service.protocol_adapters import make_frame_encoder

            encode = make_frame_encoder(
                model,
                layout=config.osc_layout,
                prefix=config.osc_prefix,
                bundles=config.osc_bundles,
                regions=config.osc_regions,
            )
            self.fanout = OscFanout(encode, self.osc_targets)
        self.recorder: RecorderSink | None = None
        self.renderer: RendererSink | None = None
        self.lsl: LslSink | None = None
        extra_sinks: list[Any] = []
        if config.render:
            self.renderer = RendererSink(
                model,
                config.render,
                fps=float(model.rate_hz),
                size=config.render_size,
                on_message=self._say_threadsafe,
            )
            extra_sinks.append(self.renderer)
        if config.lsl:
            try:
                self.lsl = LslSink(
                    self.pipeline.results_labels(),
                    float(model.rate_hz),
                    name=config.lsl_name,
                    model_id=str(getattr(model, "model_id", "")),
                    queue_size=config.queue_size,
                )
                extra_sinks.append(self.lsl)
            except Exception as exc:  # liblsl missing: run without it
                self.say(
                    f"LSL outlet unavailable ({type(exc).__name__}: {exc}); running without it"
                )
        self.specs = [parse_source_url(s) for s in config.source]
        self.sources: list[Any] = []
        self._extra_sinks = extra_sinks
        self.ingest = Ingest(
            self.pipeline, self.stats, fanout=self.fanout, sinks=extra_sinks, say=self.say
        )
        for spec in self.specs:
            self.sources.append(self._make_source(spec))
        self._record_kind = self._recorded_kind()
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._t_start = time.perf_counter()
        self.summary: ServeSummary | None = None
        self.running = asyncio.Event()

    # -------------------------------------------------------------- messages
    def say(self, text: str) -> None:
        self.messages.append(text)
        if len(self.messages) > 200:
            del self.messages[:100]
        print(f"facestream serve: {text}", file=self.out, flush=True)

    def _say_threadsafe(self, text: str) -> None:
        loop = self._loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(self.say, text)
        else:
            self.say(text)

    def _on_marker_set(self, report: MarkerSetReport) -> None:
        text = report.message(str(getattr(self.model, "model_id", "")))
        self.stats.marker_set_message = text
        if report.missing_selected:
            text = "WRONG MODEL OR MISSING MARKERS? " + text
        self.say(text)

    # --------------------------------------------------------------- sources
    def _make_source(self, spec: SourceSpec) -> Any:
        cfg = self.config
        if spec.kind == "serial":
            return SerialSource(spec, self.ingest, self.stats, reconnect_max_s=cfg.reconnect_max_s)
        if spec.kind in ("udp", "osc"):
            return UdpSource(
                spec,
                self.ingest,
                self.stats,
                allow_remote=cfg.allow_remote,
                allow_senders=cfg.allow_sender,
            )
        from facestream.service.protocol_adapters import read_replay

        if cfg.speed is not None:
            spec = SourceSpec(spec.kind, spec.target, speed=cfg.speed, text=spec.text)
        replay = read_replay(spec.target)
        for note in replay.notes:
            self.say(note)
        return ReplaySource(
            spec, self.ingest, replay.records, kind=replay.kind, repeat=cfg.loop_replay
        )

    def _recorded_kind(self) -> str:
        kinds = {getattr(s, "kind", None) or s.spec.kind for s in self.sources}
        kinds.discard("replay")
        return kinds.pop() if len(kinds) == 1 else "udp"

    # --------------------------------------------------------------- control
    def request_stop(self, reason: str) -> None:
        """Ask the server to stop (safe from any coroutine or loop callback)."""
        if not self._stop_reason:
            self._stop_reason = reason
        self._stop.set()

    def snapshot(self) -> StatusSnapshot:
        p50, p99, _ = self.latency.recent_percentiles()
        return self._snapshot(p50, p99)

    def _snapshot(self, p50: float, p99: float, rate_hz: float = 0.0) -> StatusSnapshot:
        sinks = []
        if self.recorder is not None:
            sinks.append(self.recorder.status())
        sinks.extend(t.status() for t in self.osc_targets)
        sinks.extend(s.status() for s in self._extra_sinks)
        state = self.stats.source_state
        if self.pipeline.last_report is not None and self.pipeline.last_report.missing_selected:
            state += f"; missing {', '.join(self.pipeline.last_report.missing_selected)}"
        if self.stats.last_sequence_event:
            state += f"; last seq event: {self.stats.last_sequence_event}"
        if self.fanout is not None and self.fanout.encode_errors:
            state += f"; OSC encode errors {self.fanout.encode_errors} ({self.fanout.last_error})"
        return StatusSnapshot(
            elapsed_s=time.perf_counter() - self._t_start,
            frames_in=self.stats.frames_in,
            frames_out=self.stats.frames_out,
            rate_in_hz=rate_hz,
            corrupt=self.stats.corrupt,
            sequence_events=dict(self.stats.sequence_events),
            filled=self.pipeline.filled_frames,
            held=self.pipeline.held_frames,
            latency_p50_us=p50,
            latency_p99_us=p99,
            sinks=tuple(sinks),
            source_state=state,
            rejected_senders=self.stats.rejected_senders,
            processing_errors=self.stats.processing_errors,
        )

    async def _status_printer(self) -> None:
        interval = self.config.status_interval
        if interval <= 0 or self.config.quiet:
            await asyncio.Event().wait()
        last_frames = 0
        last_t = time.perf_counter()
        while True:
            await asyncio.sleep(interval)
            now = time.perf_counter()
            p50, p99, _ = self.latency.recent_percentiles()
            frames = self.stats.frames_in
            rate = (frames - last_frames) / max(now - last_t, 1e-9)
            last_frames, last_t = frames, now
            print(format_status(self._snapshot(p50, p99, rate)), file=self.out, flush=True)

    async def _stopper(self) -> None:
        await self._stop.wait()
        raise _StopServer

    async def _run_source(self, source: Any) -> None:
        await source.run()
        if isinstance(source, ReplaySource):
            # Let queued datagrams go out before the group is torn down.
            await asyncio.sleep(0)
            self.request_stop("end of replay")

    # ------------------------------------------------------------------- run
    async def start_sinks(self) -> None:
        """Open the OSC endpoints and the recorder (before any source)."""
        for t in self.osc_targets:
            try:
                await t.start()
            except OSError as exc:
                raise ServeError(
                    f"OSC target {t.host}:{t.port}: cannot create the endpoint ({exc})"
                ) from None
        if self.config.record:
            from facestream.service.protocol_adapters import open_log_writer

            writer = open_log_writer(
                self.config.record,
                model=self.model,
                source=",".join(s.text for s in self.specs),
                kind=self._record_kind,
            )
            # Record times count from the header's start_unix_ns, taken just now.
            self.ingest._t0_ns = time.perf_counter_ns()
            self.recorder = RecorderSink(writer, self.config.record)
            self.ingest.recorder = self.recorder
            self.say(f"recording every received packet to {self.config.record}")
        if self.renderer is not None:
            self.renderer.start()

    async def run(self, *, install_signals: bool = True) -> ServeSummary:
        """Run until stopped; return (and print) the summary."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._t_start = time.perf_counter()
        # Small products on one BLAS thread: faster and steadier here (service.blas).
        blas_before = limit_blas_threads(1)
        installed: list[signal.Signals] = []
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                    loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
                    installed.append(sig)
        error: BaseException | None = None
        try:
            await self.start_sinks()
            self.say(
                f"model {getattr(self.model, 'model_id', '?')}: {self.pipeline.k} selected of "
                f"{self.pipeline.n} markers"
                + (
                    f", mesh {self.pipeline.result.mesh_vertices_mm.shape[0]} vertices"
                    if self.pipeline.has_mesh and self.pipeline.result.mesh_vertices_mm is not None
                    else ", markers only"
                )
                + f"; OSC to {', '.join(self.config.osc) or 'nobody'}"
            )
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._stopper())
                    for source in self.sources:
                        tg.create_task(self._run_source(source))
                    for t in self.osc_targets:
                        tg.create_task(t.run())
                    if self.recorder is not None:
                        tg.create_task(self.recorder.run())
                    if self.lsl is not None:
                        tg.create_task(self.lsl.run())
                    tg.create_task(self._status_printer())
                    self.running.set()
            except* _StopServer:
                pass
        except* ServeError as eg:
            error = eg.exceptions[0]
            self._stop_reason = self._stop_reason or f"error: {error}"
        finally:
            for sig in installed:
                with contextlib.suppress(Exception):
                    loop.remove_signal_handler(sig)
            await self._shutdown()
            if blas_before is not None:
                limit_blas_threads(blas_before)
        if error is not None:
            raise error
        assert self.summary is not None
        return self.summary

    async def _shutdown(self) -> None:
        # Drain the OSC queues briefly (end of replay: the last frames matter).
        deadline = time.perf_counter() + 0.5
        for t in self.osc_targets:
            while t.queue and t.transport is not None and time.perf_counter() < deadline:
                if t.paused:
                    await asyncio.sleep(0.002)
                    continue
                datagrams, receive_ns = t.queue.popleft()
                t._send(t.transport, datagrams, receive_ns)
        if self.recorder is not None:
            self.recorder.close()
        if self.renderer is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.renderer.close)
        if self.lsl is not None:
            self.lsl.close()
        await asyncio.sleep(0)
        for t in self.osc_targets:
            t.close()
        self.summary = self._make_summary()
        print(self.summary.text, file=self.out, flush=True)

    def _make_summary(self) -> ServeSummary:
        p50, p99 = self.latency.session_percentiles()
        snap = self._snapshot(p50, p99)
        extra: list[str] = []
        timing: dict[str, float] = {}
        for s in self.sources:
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
        if self.pipeline.head_frames:
            extra.append(f"head pose removed in {self.pipeline.head_frames} frames")
        if self.stats.processing_errors:
            extra.append(f"processing errors {self.stats.processing_errors}")
        if self.stats.rejected_senders:
            extra.append(f"datagrams from senders not allowed: {self.stats.rejected_senders}")
        text = format_summary(
            snap,
            reason=self._stop_reason or "stopped",
            session_p50_us=p50,
            session_p99_us=p99,
            max_us=self.latency.max_us if self.latency.count else float("nan"),
            corrupt_by_reason=dict(self.stats.corrupt_by_reason),
            outages=self.stats.outages,
            extra=extra,
        )
        return ServeSummary(
            reason=self._stop_reason or "stopped",
            elapsed_s=snap.elapsed_s,
            frames_in=snap.frames_in,
            frames_out=snap.frames_out,
            corrupt=snap.corrupt,
            sequence_events=dict(snap.sequence_events),
            filled=snap.filled,
            held=snap.held,
            latency_p50_ms=p50 / 1000.0,
            latency_p99_ms=p99 / 1000.0,
            latency_max_ms=(self.latency.max_us / 1000.0) if self.latency.count else float("nan"),
            sinks={
                s.name: {"sent": s.sent, "dropped": s.dropped, "errors": s.errors}
                for s in snap.sinks
            },
            replay_timing_error_ms=timing,
            outages=self.stats.outages,
            text=text,
        )


def build_server(config: ServeConfig, *, out: TextIO | None = None) -> StreamServer:
    """Load the model and assemble a :class:`StreamServer` (nothing runs yet).

    Raises
    ------
    ServeError
        The model cannot be loaded, or an option is invalid.
    """
    from facestream.service.protocol_adapters import load_model_for_serving

    assert config.model is not None
    model = load_model_for_serving(config.model)
    return StreamServer(config, model, out=out)
