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
error (1) or a recording that lost data (3).

The hot path is :class:`facestream.service.ingest.Ingest`, called
synchronously from the transports' callbacks: record the raw bytes, decode,
track the frame counter, reconstruct, hand the batch to each sink's
``offer_batch`` (which never blocks).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import signal
import sys
import time
from pathlib import Path
from typing import TextIO

from facestream.calibration.model_file import ModelFileError, RegionModelFile, load_model
from facestream.calibration.pose_filter import OneEuroPoseFilter
from facestream.protocol.replay_log import LogHeader
from facestream.service.annotations import (
    AnnotationHub,
    LslMarkerSource,
    OscEventTap,
    ReplayAnnotationTap,
)
from facestream.service.avatar_output import AvatarOutput
from facestream.service.blas import limit_blas_threads
from facestream.service.capture_gate import CaptureGate
from facestream.service.config import ServeConfig, ServeError, parse_host_port, parse_web_address
from facestream.service.console import OperatorConsole
from facestream.service.gc_freeze import frozen_heap
from facestream.service.ingest import Ingest
from facestream.service.logfile import LogFileError, read_replay
from facestream.service.lsl_output import LslSink
from facestream.service.osc_output import ModelOscEncoder, OscFanout, OscTargetSink
from facestream.service.pipeline import FramePipeline
from facestream.service.rate_check import StreamRateMonitor, announced_rate_hz
from facestream.service.recording_files import create_recording, replay_model_note
from facestream.service.replay_source import ReplaySource
from facestream.service.results import MarkerSetReport
from facestream.service.sinks import RecorderSink, RendererSink
from facestream.service.sources import (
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
)
from facestream.service.summary import ServeSummary, serve_summary
from facestream.service.web_console import WebConsoleSink

__all__ = ["ServeSummary", "StreamServer", "build_server", "load_model_for_serving"]


class _StopServer(Exception):
    """Raised inside the task group to end it."""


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

    def __init__(
        self, config: ServeConfig, model: RegionModelFile, *, out: TextIO | None = None
    ) -> None:
        self.config = config
        self.model = model
        self.out = out if out is not None else sys.stderr
        # Every line goes through the console: a stalled terminal or pipe
        # costs dropped operator lines, never a frame.
        self.console = OperatorConsole(self.out)
        self.stats = ServerStats()
        self.latency = LatencyRecorder()
        self.messages: list[str] = []
        self.pipeline = FramePipeline(
            model,
            stats=self.stats,
            compute_mesh=config.mesh,
            min_observed_fraction=config.min_observed_fraction,
            on_marker_set=self._on_marker_set,
            mesh_every_frame=config.mesh_every_frame,
            head_filter=(
                OneEuroPoseFilter(float(model.rate_hz))
                if config.head_filter == "one-euro"
                else None
            ),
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
            encoder = ModelOscEncoder(
                model,
                layout=config.osc_layout,
                prefix=config.osc_prefix,
                bundles=config.osc_bundles,
                regions=config.osc_regions,
                frame_number=config.osc_frame_number,
            )
            self.fanout = OscFanout(encoder, self.osc_targets)
        self.recorder: RecorderSink | None = None
        self.renderer: RendererSink | None = None
        self.lsl: LslSink | None = None
        extra_sinks: list[RendererSink | LslSink] = []
        if config.render:
            self.renderer = RendererSink(
                model,
                config.render,
                fps=float(model.rate_hz),
                size=config.render_size,
                on_message=self._say_threadsafe,
            )
            extra_sinks.append(self.renderer)
        # LSL's nominal rate: the replayed logs' device rate, or the model's; None
        # for a live source, whose rate the sink measures (or QTM says) once it streams.
        lsl_hz, lsl_note = announced_rate_hz(model.rate_hz, config.source if config.lsl else ())
        if config.lsl:
            try:
                self.lsl = LslSink.for_model(
                    model,
                    self.pipeline.channel_labels(),
                    lsl_hz,
                    name=config.lsl_name,
                    model_id=model.model_id,
                    queue_size=config.queue_size,
                    allow_remote=config.allow_remote,
                    say=self.say,
                )
                extra_sinks.append(self.lsl)
                self.say(f"LSL outlet {config.lsl_name}: {self.lsl.config_note}")
                if lsl_note:
                    self.say(lsl_note)
            except Exception as exc:  # liblsl missing: run without it
                self.say(
                    f"LSL outlet unavailable ({type(exc).__name__}: {exc}); running without it"
                )
        self.specs = [parse_source_url(s) for s in config.source]
        self.sources: list[SerialSource | UdpSource | ReplaySource] = []
        self._extra_sinks = extra_sinks
        self.ingest = Ingest(
            self.pipeline, self.stats, fanout=self.fanout, sinks=extra_sinks, say=self.say
        )
        # Experiment annotations (--lsl-markers, OSC /face/in/event): one hub for both.
        self.annotations = AnnotationHub(
            self.stats,
            self.ingest.receive_time_us,
            targets=self.osc_targets,
            prefix=config.osc_prefix,
            say=self.say,
        )
        self.capture_gate = CaptureGate.from_config(
            config, (self.ingest, self.annotations), self.say
        )
        self.lsl_markers = (
            LslMarkerSource(
                config.lsl_markers, self.annotations, say=self.say, allow_remote=config.allow_remote
            )
            if config.lsl_markers
            else None
        )
        # The stream's rate from its device times, against the model's (said once).
        self.rate_monitor = StreamRateMonitor(model.rate_hz, say=self.say, announced_hz=lsl_hz)
        self.ingest.add_sink(self.rate_monitor)
        self.avatar = AvatarOutput.from_config(config, model, latency=self.latency)
        if self.avatar is not None:
            self.ingest.add_sink(self.avatar)
        self.web: WebConsoleSink | None = None
        if config.web is not None:
            web_host, web_port = parse_web_address(config.web)
            self.web = WebConsoleSink(
                web_host,
                web_port,
                model=model,
                pipeline=self.pipeline,
                stats=self.stats,
                latency=self.latency,
                token=config.web_token,
                recording=config.record,
                sink_statuses=lambda: self.snapshot_at(math.nan, math.nan).sinks,
                sources=config.source,
            )
            self.ingest.add_sink(self.web)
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
    def say(self, text: str, *, key: str | None = None) -> None:
        """An operator message (never blocks); with a key, at most one line a second."""
        self.messages.append(text)
        if len(self.messages) > 200:
            del self.messages[:100]
        self.console.say(f"facestream serve: {text}", key=key)

    def _say_threadsafe(self, text: str) -> None:
        loop = self._loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(self.say, text)
        else:
            self.say(text)

    def _on_marker_set(self, report: MarkerSetReport) -> None:
        text = report.message(self.model.model_id)
        self.stats.marker_set_message = text
        if report.missing_selected:
            text = "WRONG MODEL OR MISSING MARKERS? " + text
        # A device that leaves out an occluded marker changes its marker set
        # every frame: one line a second, with a count, is what an operator reads.
        self.say(text, key="marker-set")

    # --------------------------------------------------------------- sources
    def _make_source(self, spec: SourceSpec) -> SerialSource | UdpSource | ReplaySource:
        cfg = self.config
        if spec.kind == "serial":
            return SerialSource(
                spec,
                self.ingest,
                self.stats,
                reconnect_max_s=cfg.reconnect_max_s,
                reconnect_min_s=cfg.reconnect_min_s,
            )
        if spec.kind in ("udp", "osc"):
            return UdpSource(
                spec,
                self.ingest if spec.kind == "udp" else OscEventTap(self.ingest, self.annotations),
                self.stats,
                allow_remote=cfg.allow_remote,
                allow_senders=cfg.allow_sender,
                receive_buffer_bytes=cfg.udp_receive_buffer_kib * 1024,
            )
        if spec.kind in ("qtm", "natnet"):
            from facestream.service.natnet_source import NatNetSource
            from facestream.service.qtm_source import QtmSource

            model = self.model
            qtm = functools.partial(  # udp=ADDR:PORT; QTM says its rate to the LSL outlet
                QtmSource,
                allow_remote=cfg.allow_remote,
                on_rate=self.lsl.announce_rate if self.lsl else None,
            )
            return (qtm if spec.kind == "qtm" else NatNetSource)(  # type: ignore[return-value]
                spec.text,
                self.ingest,
                model.layout,
                needed={"selected": model.selected_ids, "head": model.head_marker_ids},
                reconnect_min_s=cfg.reconnect_min_s,
                reconnect_max_s=cfg.reconnect_max_s,
                on_capture=self.capture_gate.on_capture if self.capture_gate else None,
                stats=self.stats,
            )
        if cfg.speed is not None:
            spec = SourceSpec(spec.kind, spec.target, speed=cfg.speed, text=spec.text)
        try:
            replay = read_replay(spec.target)
        except LogFileError as exc:
            raise ServeError(f"cannot replay {spec.target}: {exc}") from None
        for note in replay.notes:
            self.say(note)
        model_note = replay_model_note(spec.target, replay.header, self.model.model_id)
        if model_note is not None:
            self.say(model_note)
        handler: Ingest | ReplayAnnotationTap = self.ingest
        if replay.annotations:  # announced again as the replay reaches them
            handler = ReplayAnnotationTap(
                self.ingest, self.annotations, [t for t, _p in replay.records], replay.annotations
            )
        return ReplaySource(spec, handler, replay.records, kind=replay.kind, repeat=cfg.loop_replay)

    def _annotation_sources(self) -> bool:
        return (
            self.lsl_markers is not None
            or any(s.kind == "osc" for s in self.specs)
            or any(
                isinstance(getattr(s, "handler", None), ReplayAnnotationTap) for s in self.sources
            )
        )

    def _recorded_kind(self) -> str:
        # Sources that decode their own wire (QTM, NatNet) are recorded as v1 UDP packets.
        kinds = {"udp" if s.kind in ("qtm", "natnet") else s.kind for s in self.sources}
        kinds.discard("replay")
        return kinds.pop() if len(kinds) == 1 else "udp"

    # --------------------------------------------------------------- control
    def request_stop(self, reason: str) -> None:
        """Ask the server to stop (safe from any coroutine or loop callback)."""
        if not self._stop_reason:
            self._stop_reason = reason
        self._stop.set()

    @property
    def stop_reason(self) -> str:
        """Why the server stops: the first reason asked for (or its error); "" until then."""
        return self._stop_reason

    def snapshot(self) -> StatusSnapshot:
        p50, p99, _ = self.latency.recent_percentiles()
        return self.snapshot_at(p50, p99)

    def snapshot_at(self, p50: float, p99: float, rate_hz: float = 0.0) -> StatusSnapshot:
        """The status with the given latency percentiles (µs) and input rate (Hz)."""
        sinks = []
        if self.recorder is not None:
            sinks.append(self.recorder.status())
        sinks.extend(t.status() for t in self.osc_targets)
        sinks.extend(s.status() for s in self._extra_sinks)
        if self.avatar is not None:
            sinks.extend(self.avatar.statuses())
        if self.web is not None:
            sinks.append(self.web.status())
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
            filled=self.stats.filled,
            held=self.stats.held,
            latency_p50_us=p50,
            latency_p99_us=p99,
            sinks=tuple(sinks),
            source_state=state,
            rejected_senders=self.stats.rejected_senders,
            processing_errors=self.stats.processing_errors,
            frames_missing=self.stats.frames_missing,
            corrupt_note=self.stats.corrupt_note(),
            rate_note=self.rate_monitor.note(),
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
            for source in self.sources:
                if isinstance(source, UdpSource):
                    source.refresh_drops()
            self.console.flush_repeats()
            self.console.write_line(format_status(self.snapshot_at(p50, p99, rate)))

    async def _stopper(self) -> None:
        await self._stop.wait()
        raise _StopServer

    async def _run_source(self, source: SerialSource | UdpSource | ReplaySource) -> None:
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
        if self.avatar is not None:
            await self.avatar.start()
        if self.config.record:
            layout = self.model.layout
            header = LogHeader(
                layout_name=layout.name,
                rate_hz=float(self.model.rate_hz),
                source=",".join(s.text for s in self.specs),
                framing=self._record_kind,
                start_unix_ns=time.time_ns(),
                model_id=self.model.model_id or None,
                layout_csv=layout.to_csv_text(),
                extra={
                    "recorder": "facestream serve",
                    **({"note": self.config.note} if self.config.note else {}),
                },
                # Version 2 (annotation records) only where annotations can arrive.
                format_version=2 if self._annotation_sources() else 1,
            )
            # A pattern ({date}, {time}, {counter}) names a new file every session.
            writer, record_path = create_recording(
                self.config.record, header, force=self.config.force
            )
            # Record times count from the header's start_unix_ns, taken just now.
            self.ingest.restart_clock()
            self.recorder = RecorderSink(writer, str(record_path), on_message=self.say)
            self.ingest.recorder = self.recorder
            self.annotations.recorder = self.recorder
            self.say(f"recording every received packet to {record_path}")
            if self.capture_gate is not None:
                self.capture_gate.attach(self.recorder)
        if self.renderer is not None:
            self.renderer.start()
        if self.web is not None:
            try:
                await self.web.start()
            except OSError as exc:
                raise ServeError(f"--web {self.config.web}: cannot listen ({exc})") from None
            token = " (token required)" if self.config.web_token else ""
            self.say(f"operator console at {self.web.url}{token}")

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
                f"model {self.model.model_id}: {self.pipeline.k} selected of "
                f"{self.pipeline.n} markers"
                + (
                    f", mesh {self.pipeline.n_vertices} vertices"
                    if self.pipeline.has_mesh
                    else ", markers only"
                )
                + f"; OSC to {', '.join(self.config.osc) or 'nobody'}"
            )
            try:
                # No full collection of the start-up heap mid-stream (service.gc_freeze).
                with frozen_heap():
                    async with asyncio.TaskGroup() as tg:
                        tg.create_task(self._stopper())
                        for source in self.sources:
                            tg.create_task(self._run_source(source))
                        for t in self.osc_targets:
                            tg.create_task(t.run())
                        if self.avatar is not None:
                            tg.create_task(self.avatar.run())
                        if self.recorder is not None:
                            tg.create_task(self.recorder.run())
                        if self.lsl is not None:
                            tg.create_task(self.lsl.run())
                        if self.lsl_markers is not None:
                            tg.create_task(self.lsl_markers.run())
                        tg.create_task(self._status_printer())
                        self.running.set()
            except* _StopServer:
                pass
        except* ServeError as eg:
            error = eg.exceptions[0]
            self._stop_reason = self._stop_reason or f"error: {error}"
            # Through the console, like every line: a stalled output must not
            # keep a failed server from exiting.
            self.say(f"error: {error}")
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
                t.send_queued()
        if self.avatar is not None:
            self.avatar.drain(deadline)
        if self.recorder is not None:
            self.recorder.close()
        if self.renderer is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.renderer.close)
        if self.lsl is not None:
            try:
                await self.lsl.drain()  # the last samples reach connected consumers
            finally:
                self.lsl.close()  # its outlets and config file, even if drain was cut short
        await asyncio.sleep(0)
        for t in self.osc_targets:
            t.close()
        if self.avatar is not None:
            self.avatar.close()
        if self.web is not None:
            await self.web.close()
        self.summary = serve_summary(self)
        self.console.flush_repeats()  # on the loop, where say() runs
        self.console.write_line(self.summary.text)
        # Off the loop: a stalled stream may take the whole timeout.
        await asyncio.get_running_loop().run_in_executor(None, self.console.close)


def build_server(config: ServeConfig, *, out: TextIO | None = None) -> StreamServer:
    """Load the model and assemble a :class:`StreamServer` (nothing runs yet).

    Raises
    ------
    ServeError
        The model cannot be loaded, or an option is invalid.
    """
    assert config.model is not None
    model = load_model_for_serving(config.model)
    return StreamServer(config, model, out=out)


def load_model_for_serving(path: str | Path) -> RegionModelFile:
    """Load a model file, with a clear :class:`ServeError` on any problem."""
    p = Path(path)
    if not p.is_file():
        raise ServeError(f"model file {p} not found")
    try:
        return load_model(p)
    except ModelFileError as exc:
        raise ServeError(f"cannot load model: {exc}") from None
    except (OSError, ValueError, KeyError) as exc:
        raise ServeError(f"cannot load model {p}: {type(exc).__name__}: {exc}") from None
