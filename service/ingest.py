"""The per-frame path, bytes in to datagrams out, in one place.

Every source hands its payloads to :meth:`Ingest.on_batch` from its transport
callback (a live packet is a batch of one; a replay at speed 0 hands over
thousands). The path, top to bottom:

1. **record** every payload as it arrived, before anything can fail on it;
2. **decode** with the protocol's one decoder: runs of consecutive valid
   packets that share a marker set (:class:`facestream.protocol.FrameRun`),
   and a corrupt-packet report for everything else;
3. for each run: **track** the frame counter, **reconstruct** with
   :meth:`facestream.service.pipeline.FramePipeline.process_batch`, and
   **offer** the batch to every sink (``offer_batch`` never blocks).

Nothing here awaits, so one loop tick processes every packet that arrived.
Each run has its own guard: a processing bug costs the frames it is in, never
the rest of the stream.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
from facestream.calibration.marker_units import unit_warning
from facestream.protocol.batch import decode_datagrams
from facestream.protocol.clock import CaptureClock
from facestream.protocol.errors import RemoteProtocolError
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet, packet_size
from facestream.protocol.osc import decode_osc_input
from facestream.protocol.sequence import FrameSequenceTracker, SequenceEvent, SequenceEventKind
from facestream.protocol.stream import CorruptFrame, StreamDecoder
from facestream.service.osc_output import OscFanout
from facestream.service.pipeline import ArrayRun, FramePipeline, MarkerRun, run_of_frame
from facestream.service.results import BatchResult
from facestream.service.sinks import BatchSink, RecorderSink
from facestream.service.status import LatencyRecorder, ServerStats
from numpy.typing import NDArray

__all__ = ["Ingest"]

TimesNs = NDArray[np.int64]


class IndexedRun(MarkerRun, Protocol):
    """A run that knows which input payload completed each of its frames."""

    @property
    def payload_index(self) -> NDArray[np.intp]: ...


class Ingest:
    """Record, decode and reconstruct every received payload; feed the sinks.

    Parameters
    ----------
    pipeline : FramePipeline
        The reconstruction engine.
    stats : ServerStats
        The server's one counters record.
    recorder : RecorderSink, optional
        Records raw payloads before anything else happens to them.
    fanout : OscFanout, optional
        The OSC receivers.
    sinks : sequence of BatchSink
        The other sinks (more with :meth:`add_sink`).
    say : callable
        Writes an operator message (never blocks).
    """

    def __init__(
        self,
        pipeline: FramePipeline,
        stats: ServerStats,
        *,
        recorder: RecorderSink | None = None,
        fanout: OscFanout | None = None,
        sinks: Sequence[BatchSink] = (),
        say: Callable[[str], None] = print,
    ) -> None:
        self.pipeline = pipeline
        self.stats = stats
        self.recorder = recorder
        self.fanout = fanout
        self.sinks: tuple[BatchSink, ...] = ()
        # The warm_batch of each sink that has its own (not the protocol's
        # no-op), looked up once here and not at every replay deadline.
        self._warm_batches: tuple[Callable[[BatchResult], None], ...] = ()
        for sink in sinks:
            self.add_sink(sink)
        self.say = say
        self._serial: dict[str, StreamDecoder] = {}
        self._trackers: dict[str, FrameSequenceTracker] = {}
        self._last_run: MarkerRun | None = None
        self._last_batch: BatchResult | None = None  # the pipeline's buffers: the last run's
        self._last_payload: tuple[str, bytes] | None = None
        self._t0_ns = time.perf_counter_ns()
        self._last_error = ""
        # Device time mapped to this machine's clock (the least-delayed frame
        # defines the offset): now - capture shows a queue in front of the
        # server (a bridge, the kernel's socket buffer), which the
        # receive -> send latency cannot see.
        self.device_clock = CaptureClock()
        self.device_latency = LatencyRecorder(resolution_us=100)  # spans 10 s

    def add_sink(self, sink: BatchSink) -> None:
        """Offer every batch to ``sink`` too, after the sinks before it."""
        self.sinks += (sink,)
        # Looked up on the sink itself, not its class: a duck-typed sink or a
        # mock may set warm_batch on the instance. Only the protocol's no-op is left out.
        warm_batch = getattr(sink, "warm_batch", None)
        no_op = getattr(warm_batch, "__func__", None) is BatchSink.warm_batch
        if callable(warm_batch) and not no_op:
            self._warm_batches += (warm_batch,)

    def restart_clock(self) -> None:
        """Count receive times from now (the recorder's header is stamped now)."""
        self._t0_ns = time.perf_counter_ns()

    def receive_time_us(self, receive_ns: int) -> int:
        """Microseconds since the server started (the recorder's clock)."""
        return (receive_ns - self._t0_ns) // 1000

    def on_source_state(self, source: str, state: str) -> None:
        self.stats.source_state = state.split(": ", 1)[-1] if ": " in state else state
        self.say(state)

    def on_data(self, kind: str, payload: bytes, receive_ns: int, source: str) -> None:
        """One transport callback's bytes (a batch of one)."""
        self.on_batch(kind, (payload,), receive_ns, source)

    def on_batch(
        self,
        kind: str,
        payloads: Sequence[bytes],
        receive_ns: int | Sequence[int],
        source: str,
    ) -> None:
        """Record, decode, reconstruct and fan out payloads of one source.

        Parameters
        ----------
        kind : {"serial", "udp", "osc"}
            The framing: a COBS byte stream in chunks, one packet per
            datagram, or one OSC ``/face/in/markers`` message per datagram.
        payloads : sequence of bytes
        receive_ns : int or sequence of int
            ``perf_counter_ns`` of the callback that delivered them (one for
            all, or one per payload).
        source : str
            The source's name (one decoder and frame counter per source).
        """
        stats = self.stats
        count = len(payloads)
        times_ns: TimesNs = (
            np.full(count, receive_ns, dtype=np.int64)
            if isinstance(receive_ns, int)
            else np.asarray(receive_ns, dtype=np.int64)
        )
        stats.packets_in += count
        self._last_payload = (kind, payloads[-1])
        if self.recorder is not None:
            record = self.recorder.record
            for t_us, payload in zip(
                ((times_ns - self._t0_ns) // 1000).tolist(), payloads, strict=True
            ):
                record(t_us, payload)
        stats.bytes_in += sum(map(len, payloads))
        items: Sequence[IndexedRun | CorruptFrame]
        try:
            if kind == "osc":
                items = self._decode_osc(payloads, times_ns)
            elif kind == "serial":
                decoder = self._serial.get(source)
                if decoder is None:
                    decoder = self._serial[source] = StreamDecoder()
                items = decoder.decode_chunks(payloads)
            else:
                items = decode_datagrams(payloads)
        except Exception as exc:  # a decoder bug must not lose the stream
            self._processing_error(exc)
            return
        for item in items:
            if isinstance(item, CorruptFrame):
                stats.count_corrupt(item.reason.value, item.detail, source)
                continue
            try:
                if source not in self._trackers:  # a new stream: is it in mm?
                    self._check_units(item, source)
                self._process_run(item, times_ns[item.payload_index], source)
            except Exception as exc:
                self._processing_error(exc)

    def on_runs(self, source: str, runs: Sequence[MarkerRun], receive_ns: int) -> None:
        """Runs a source decoded itself (QTM, NatNet): record, then the same path.

        The recorder gets each frame as the version-1 UDP packet it would have
        been (``encode_packet``), so a recording of such a source replays with
        ``replay://`` like any other.
        """
        stats = self.stats
        recorder = self.recorder
        t_us = self.receive_time_us(receive_ns)
        for run in runs:
            n = int(run.frame_numbers.shape[0])
            stats.packets_in += n
            # What a v1 packet of these frames would be (header, records, CRC).
            stats.bytes_in += n * packet_size(len(run.marker_ids))
            packet = b""
            try:
                if recorder is not None:
                    ids = np.asarray(run.marker_ids)
                    for i in range(n):
                        packet = encode_packet(
                            MarkerFrame.from_arrays(
                                int(run.frame_numbers[i]),
                                int(run.device_times_us[i]),
                                ids,
                                run.positions_mm[i],
                            )
                        )
                        recorder.record(t_us, packet)
                self._last_payload = ("decoded", packet)
                self._process_run(run, np.full(n, receive_ns, dtype=np.int64), source)
            except Exception as exc:
                self._processing_error(exc)

    def _process_run(self, run: MarkerRun, receive_ns: TimesNs, source: str) -> None:
        stats = self.stats
        n = int(run.frame_numbers.shape[0])
        stats.frames_in += n
        tracker = self._trackers.get(source)
        if tracker is None:
            tracker = self._trackers[source] = FrameSequenceTracker()
        observe = tracker.observe
        for frame_number in run.frame_numbers.tolist():
            seq = observe(frame_number)
            if seq is not None:
                self._sequence_event(seq)
        batch = self.pipeline.process_batch(run)
        # Kept together, before any sink can raise: warm() re-runs this run
        # and hands this batch to the sinks' warm_batch.
        self._last_run, self._last_batch = run, batch
        if self.fanout is not None:
            self.fanout.offer_batch(batch, receive_ns)
        for sink in self.sinks:
            sink.offer_batch(batch, receive_ns)
        stats.frames_out += n
        now_ns = time.perf_counter_ns()
        if n == 1:  # a live frame: the scalar forms of the same two steps
            capture = self.device_clock.capture_time_s(int(run.device_times_us[0]), now_ns * 1e-9)
            self.device_latency.add_ns(now_ns - int(capture * 1e9))
        else:
            capture_s = self.device_clock.capture_times_s(run.device_times_us, now_ns * 1e-9)
            self.device_latency.add_many_ns(now_ns, (capture_s * 1e9).astype(np.int64))

    def _decode_osc(
        self, payloads: Sequence[bytes], times_ns: TimesNs
    ) -> list[ArrayRun | CorruptFrame]:
        items: list[ArrayRun | CorruptFrame] = []
        for j, payload in enumerate(payloads):
            receive_us = max(0, self.receive_time_us(int(times_ns[j])))
            try:
                frame = decode_osc_input(payload, receive_time_us=receive_us)
            except RemoteProtocolError as exc:
                items.append(CorruptFrame(exc.reason, len(payload), str(exc)))
                continue
            items.append(run_of_frame(frame, j))
        return items

    def warm(self) -> None:
        """Run the last run's work again, sending, counting and recording nothing.

        A source that knows when its next packet is due (the replay) calls this
        a moment before the deadline. On a machine that idles between 120 Hz
        frames, the first frame after a sleep runs on cold caches: measured
        here, the same reconstruction took ~110 µs after an 8 ms sleep and
        ~15 µs when warmed 1.5 ms before. The last payload is decoded again
        by a throwaway decoder, the pipeline's buffers are rewritten with the
        values they already hold (its counters go to a scratch record), and
        the OSC clock and the head-pose filter are restored, so that neither
        sees the last frame twice. Sinks with a ``warm_batch`` of their own
        (the avatar output's rig solve and encoders) warm on the last batch
        and restore their own state. They go first: the frame runs them last, and what
        it runs first (decoder, pipeline, OSC) is then the freshest in the
        caches when it comes.
        """
        run = self._last_run
        if run is None or self._last_payload is None or self._last_batch is None:
            return
        try:
            for warm_batch in self._warm_batches:
                warm_batch(self._last_batch)
        except Exception:  # warming is best effort; the real frame reports errors
            pass
        fanout = self.fanout
        clock_state = fanout.encoder.clock.snapshot() if fanout is not None else None
        head_filter = self.pipeline.head_filter
        filter_state = head_filter.snapshot() if head_filter is not None else None
        kind, payload = self._last_payload
        try:
            # The decoder's code too, on a throwaway decoder: the source's own
            # decoder state (a half-received packet) is left alone.
            if kind == "serial":
                StreamDecoder().decode_chunks((payload,))
            elif kind == "udp":
                decode_datagrams((payload,))
            batch = self.pipeline.process_batch(run, ServerStats())
            if fanout is not None:
                fanout.encoder.encode_batch(batch)
        except Exception:  # warming is best effort; the real frame reports errors
            pass
        finally:
            if fanout is not None and clock_state is not None:
                fanout.encoder.clock.restore(clock_state)
            if head_filter is not None and filter_state is not None:
                head_filter.restore(filter_state)  # it saw the last frame once, not twice

    def _check_units(self, run: MarkerRun, source: str) -> None:
        # QTM and NatNet check their own first frames (on_runs); a v1 or OSC
        # bridge sending metres would otherwise give garbage without a word.
        warning = unit_warning(np.asarray(run.positions_mm[0], dtype=np.float64))
        if warning:
            self.say(f"{source}: UNITS? {warning}")

    def _processing_error(self, exc: Exception) -> None:
        self.stats.processing_errors += 1
        text = f"{type(exc).__name__}: {exc}"
        if text != self._last_error:
            self._last_error = text
            self.say(f"processing error (frame skipped, stream continues): {text}")

    def _sequence_event(self, seq: SequenceEvent) -> None:
        # Missing frames are counted from the frame numbers, not as events: a
        # gap of 12 is 12 frames; a frame that turns up late was not lost.
        stats = self.stats
        if seq.kind is SequenceEventKind.GAP:
            stats.frames_missing += seq.missing
        elif seq.kind is SequenceEventKind.OUT_OF_ORDER and stats.frames_missing:
            stats.frames_missing -= 1
        kind = seq.kind.value
        text = f"{kind} at frame {seq.frame_number} (previous {seq.previous}"
        text += f", {seq.missing} missing)" if seq.missing else ")"
        self.stats.count_sequence(kind, text)
