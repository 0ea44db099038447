"""Annotations from the experiment: trial labels and events, into the log and out over OSC.

An experiment marks its trials: PsychoPy pushes strings into an LSL
``Markers`` stream, a Max patch sends OSC. Two sources bring them in, one
hub handles them:

* ``serve --lsl-markers NAME`` (:class:`LslMarkerSource`): an LSL inlet on
  the stream called NAME, kept to this machine as ``--lsl``'s outlet is
  unless ``--allow-remote`` (:func:`use_local_lsl_config`, one file shared
  with the outlet). liblsl's calls block (resolving, opening, pulling),
  so they run in one daemon thread, which hands each sample to the loop with
  ``call_soon_threadsafe``; the loop never waits on liblsl. A sample's time
  is its LSL time stamp (plus the inlet's clock correction), moved onto the
  server's receive clock, so an annotation sits where the experiment put it,
  not where the thread happened to pull it.
* ``/face/in/event s`` on an ``osc://`` source (:class:`OscEventTap`): the
  source's handler is the tap, which takes these datagrams out of each batch
  before :class:`facestream.service.ingest.Ingest` (which would count them
  as corrupt marker frames) and passes every other datagram on unchanged.
* A replayed log's own annotation records (:class:`ReplayAnnotationTap`):
  each is announced again just before the first record received after it,
  so a replay sends ``/face/event`` where the session had it, and a
  recording of the replay keeps it.

:class:`AnnotationHub` does the same for both: it makes the annotation the
current one (:meth:`facestream.service.status.ServerStats.count_annotation`,
which the status line and the web console show), writes it into the replay
log being recorded as an annotation record (version-2 logs,
``docs/protocol.md`` section 2.1), on the clock of the log's records, and
sends ``/face/event s`` to every OSC receiver.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from facestream.protocol.errors import ProtocolError, RemoteProtocolError
from facestream.protocol.osc_input import decode_osc_event, is_osc_event
from facestream.protocol.osc_output import encode_osc_event
from facestream.protocol.replay_log import MAX_ANNOTATION_BYTES, LogAnnotation
from facestream.service.logfile import LogWriter
from facestream.service.lsl_config import release_local_lsl_config, use_local_lsl_config
from facestream.service.osc_output import OscTargetSink
from facestream.service.sinks import RecorderSink
from facestream.service.sources import PacketHandler
from facestream.service.status import ServerStats

__all__ = ["AnnotationHub", "LslMarkerSource", "OscEventTap", "ReplayAnnotationTap"]


class AnnotationHub:
    """Take an annotation from any source: count it, record it, forward it.

    Parameters
    ----------
    stats : ServerStats
        Holds the current annotation.
    receive_time_us : callable
        ``perf_counter_ns`` -> microseconds on the recorder's clock
        (:meth:`facestream.service.ingest.Ingest.receive_time_us`).
    targets : sequence of OscTargetSink
        The OSC receivers ``/face/event`` goes to.
    prefix : str
        OSC address prefix.
    say : callable
        Operator messages (``say(text, key=...)``).
    """

    def __init__(
        self,
        stats: ServerStats,
        receive_time_us: Callable[[int], int],
        *,
        targets: Sequence[OscTargetSink] = (),
        prefix: str = "/face",
        say: Callable[..., None] = lambda *_a, **_k: None,
    ) -> None:
        self.stats = stats
        self.receive_time_us = receive_time_us
        self.targets = list(targets)
        self.prefix = prefix
        self.say = say
        self.recorder: RecorderSink | None = None
        self.received = 0
        self.recorded = 0
        self.forwarded = 0
        self.errors = 0
        self.last_error = ""

    def annotate(self, text: str, receive_ns: int, source: str) -> None:
        """One annotation, received at ``receive_ns`` (``perf_counter_ns``) from ``source``."""
        raw = text.encode("utf-8")
        if len(raw) > MAX_ANNOTATION_BYTES:  # a log record holds 4096 bytes
            text = raw[:MAX_ANNOTATION_BYTES].decode("utf-8", "ignore")
        text = text.replace("\x00", "")
        time_us = max(0, self.receive_time_us(receive_ns))
        self.received += 1
        self.stats.count_annotation(text, time_us)
        self.say(f"annotation {text!r} from {source}", key="annotation")
        recorder = self.recorder
        writer = recorder.writer if recorder is not None else None
        if isinstance(writer, LogWriter) and not writer.closed:  # closed: the server stops
            try:
                writer.append_annotation(time_us, text)
                self.recorded += 1
            except Exception as exc:  # a full disk costs the annotation, not the stream
                self._error(f"annotation not recorded: {type(exc).__name__}: {exc}")
        if self.targets:
            try:
                datagram = encode_osc_event(text, prefix=self.prefix)
            except ProtocolError as exc:
                self._error(f"annotation not forwarded: {exc}")
                return
            for target in self.targets:
                transport = target.transport
                if transport is None:
                    continue
                try:
                    transport.sendto(datagram)
                    self.forwarded += 1
                except (OSError, RuntimeError) as exc:
                    self._error(f"/face/event to {target.name}: {exc}")

    def _error(self, text: str) -> None:
        self.errors += 1
        self.last_error = text
        self.say(text, key="annotation-error")


class OscEventTap:
    """The handler of an ``osc://`` source: annotations to the hub, the rest to ingest.

    Parameters
    ----------
    handler : PacketHandler
        The ingest.
    hub : AnnotationHub
    prefix : str
        OSC address prefix of ``/in/event``.
    """

    def __init__(self, handler: PacketHandler, hub: AnnotationHub, *, prefix: str = "/face"):
        self.handler = handler
        self.hub = hub
        self.prefix = prefix
        self.corrupt = 0

    def on_data(self, kind: str, payload: bytes, receive_ns: int, source: str) -> None:
        self.on_batch(kind, (payload,), receive_ns, source)

    def on_batch(
        self, kind: str, payloads: Sequence[bytes], receive_ns: int | Sequence[int], source: str
    ) -> None:
        prefix = self.prefix
        events = [i for i, p in enumerate(payloads) if is_osc_event(p, prefix=prefix)]
        if not events:  # the usual case: one check of each datagram's address
            self.handler.on_batch(kind, payloads, receive_ns, source)
            return
        times = np.broadcast_to(np.asarray(receive_ns, dtype=np.int64), (len(payloads),))
        for i in events:
            try:
                text = decode_osc_event(payloads[i], prefix=prefix)
            except RemoteProtocolError as exc:
                self.corrupt += 1
                self.hub.stats.count_corrupt(exc.reason.value)
                self.hub.say(f"{source}: bad annotation: {exc}", key="annotation-corrupt")
                continue
            self.hub.annotate(text, int(times[i]), source)
        taken = set(events)
        keep = [i for i in range(len(payloads)) if i not in taken]
        if keep:
            self.handler.on_batch(kind, [payloads[i] for i in keep], times[keep].tolist(), source)

    def warm(self) -> None:
        self.handler.warm()

    def on_source_state(self, source: str, state: str) -> None:
        self.handler.on_source_state(source, state)


class ReplayAnnotationTap:
    """The handler of a replay source whose log holds annotations.

    Parameters
    ----------
    handler : PacketHandler
        The ingest.
    hub : AnnotationHub
    record_times_us : sequence of int
        The log's records' receive times, file order (what the source plays).
    annotations : sequence of LogAnnotation
        The log's annotation records.
    """

    def __init__(
        self,
        handler: PacketHandler,
        hub: AnnotationHub,
        record_times_us: Sequence[int],
        annotations: Sequence[LogAnnotation],
    ) -> None:
        self.handler = handler
        self.hub = hub
        self._times = list(record_times_us)
        self._marks = sorted(annotations, key=lambda a: a.time_us)
        self._next_record = 0  # of this lap (a looped replay starts over)
        self._next_mark = 0

    def on_data(self, kind: str, payload: bytes, receive_ns: int, source: str) -> None:
        self.on_batch(kind, (payload,), receive_ns, source)

    def on_batch(
        self, kind: str, payloads: Sequence[bytes], receive_ns: int | Sequence[int], source: str
    ) -> None:
        # A batch is split where an annotation falls, so that each is announced
        # just before the first record received at or after its time.
        times, marks = self._times, self._marks
        n = len(payloads)
        ns = None if isinstance(receive_ns, int) else list(receive_ns)
        one_ns = receive_ns if isinstance(receive_ns, int) else 0
        start = 0
        while start < n:
            stop = n
            if self._next_mark < len(marks):
                t_us = marks[self._next_mark].time_us
                base = self._next_record
                for i in range(start, n):
                    if base + i - start >= len(times) or times[base + i - start] >= t_us:
                        stop = i
                        break
            if stop > start:
                part = payloads[start:stop]
                if ns is None:
                    self.handler.on_batch(kind, part, receive_ns, source)
                else:
                    self.handler.on_batch(kind, part, ns[start:stop], source)
                self._next_record += stop - start
                start = stop
            if stop < n:
                at = one_ns if ns is None else ns[stop]
                self.hub.annotate(marks[self._next_mark].text, int(at), source)
                self._next_mark += 1
        if self._next_record >= len(times):  # the lap's end: what came after its last record
            last = one_ns if ns is None else ns[-1]
            for mark in marks[self._next_mark :]:
                self.hub.annotate(mark.text, int(last), source)
            self._next_record = self._next_mark = 0

    def warm(self) -> None:
        self.handler.warm()

    def on_source_state(self, source: str, state: str) -> None:
        self.handler.on_source_state(source, state)


class LslMarkerSource:
    """Read an LSL ``Markers`` stream (``serve --lsl-markers NAME``) into the hub.

    Parameters
    ----------
    name : str
        The LSL stream's name (PsychoPy's outlet name).
    hub : AnnotationHub
    say : callable
        Operator messages.
    resolve_s : float
        How long each resolve attempt waits before trying again, s.
    allow_remote : bool
        Keep liblsl's own configuration (the lab's ``lsl_api.cfg``: a
        PsychoPy on another machine); by default the stream is looked for
        on this machine only (:func:`use_local_lsl_config`, from :meth:`run`
        until it ends).
    """

    def __init__(
        self,
        name: str,
        hub: AnnotationHub,
        *,
        say: Callable[[str], None] = lambda _t: None,
        resolve_s: float = 1.0,
        allow_remote: bool = False,
    ) -> None:
        self.stream_name = name
        self.allow_remote = allow_remote
        self.name = f"lsl-markers {name}"
        self.hub = hub
        self.say = say
        self.resolve_s = resolve_s
        self.received = 0
        self.state = "starting"
        self.connected = threading.Event()
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    async def run(self) -> None:
        """Run the reader thread until cancelled (a source task of the server's group)."""
        self._loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = self._loop.create_future()
        # Set here, before the thread's first liblsl call (liblsl reads its
        # configuration once, then); the --lsl outlet may share the file.
        config_path: str | None = None
        if self.allow_remote:
            note = "lab LSL config"
        else:
            note, config_path = use_local_lsl_config()
        self.say(f"{self.name}: {note}")
        thread = threading.Thread(
            target=self._thread, args=(done,), name="facestream-lsl-markers", daemon=True
        )
        try:
            thread.start()
            await done
        finally:
            self._stop.set()  # the thread notices within one pull timeout (0.1 s)
            # Let it close its inlet before the server goes on shutting down (bounded).
            with contextlib.suppress(BaseException):
                await asyncio.to_thread(thread.join, 1.0)
            release_local_lsl_config(config_path)

    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(fn, *args)

    def _finish(self, done: asyncio.Future[None], exc: BaseException | None) -> None:
        if done.done():
            return
        if exc is None:
            done.set_result(None)
        else:
            done.set_exception(exc)

    def _thread(self, done: asyncio.Future[None]) -> None:
        try:
            self._read()
        except Exception as exc:
            # liblsl missing or broken: say so; the server runs on without annotations.
            self._post(self.say, f"{self.name}: stopped ({type(exc).__name__}: {exc})")
            self.state = f"stopped: {exc}"
        self._post(self._finish, done, None)

    def _read(self) -> None:
        import pylsl  # optional: only --lsl-markers needs liblsl

        # A PsychoPy restarted between blocks, or its machine briefly gone:
        # the stream is looked for again, for as long as the server runs.
        while not self._stop.is_set():
            info = self._resolve(pylsl)
            if info is None:
                return
            try:
                self._pull(pylsl, info)
            except RuntimeError as exc:  # pylsl's LostError, TimeoutError
                self.state = "lost; waiting for the stream again"
                self.connected.clear()
                self._post(
                    self.say,
                    f"{self.name}: lost the LSL stream ({type(exc).__name__}: {exc}); "
                    "waiting for it again",
                )
                self._stop.wait(self.resolve_s)

    def _resolve(self, pylsl: Any) -> Any:
        said = False
        while not self._stop.is_set():
            found = pylsl.resolve_byprop("name", self.stream_name, 1, self.resolve_s)
            if found:
                return found[0]
            if not said:
                said = True
                self.state = "waiting for the stream"
                self._post(self.say, f"{self.name}: waiting for the LSL stream {self.stream_name}")
        return None

    def _pull(self, pylsl: Any, info: Any) -> None:
        inlet = pylsl.StreamInlet(info, max_buflen=60, recover=True)
        try:
            inlet.open_stream(5.0)
            self.state = "connected"
            self.connected.set()
            self._post(
                self.say,
                f"{self.name}: connected ({info.type()} stream from {info.hostname()}, "
                f"{info.channel_count()} channel(s))",
            )
            correction = 0.0
            next_correction = 0.0
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_correction:
                    # The clock offset of the outlet's host (0 on this machine), refreshed.
                    with contextlib.suppress(Exception):
                        correction = inlet.time_correction(1.0)
                    next_correction = now + 5.0
                samples, stamps = inlet.pull_chunk(timeout=0.1)
                if not stamps:
                    continue
                # LSL time -> perf_counter_ns: both monotonic; their distance read now.
                base_ns = time.perf_counter_ns() - pylsl.local_clock() * 1e9
                for sample, stamp in zip(samples, stamps, strict=True):
                    text = " ".join(str(v) for v in sample)
                    receive_ns = int(base_ns + (stamp + correction) * 1e9)
                    self.received += 1
                    self._post(self.hub.annotate, text, receive_ns, self.name)
        finally:
            with contextlib.suppress(Exception):
                inlet.close_stream()
