"""Where reconstructed frames go: OSC targets, the recorder, the renderer, LSL.

Rules every sink follows
------------------------
* **Its own bounded queue.** Each sink owns a :class:`DropOldestQueue`. When a
  sink cannot keep up, the *oldest* queued frames are dropped and counted, so
  what it eventually sends is the most recent state of the face. A sink never
  blocks the source, the pipeline, or another sink: ``offer`` is synchronous,
  O(1) and never awaits.
* **Copies, not views.** The pipeline reuses its buffers; a sink that keeps
  data past ``offer`` keeps its own bytes or copy.
* **Faults are counted, never raised.** A receiver that is down (ICMP
  "connection refused"), an unreachable network, a renderer without GL: the
  sink counts the error, notes the last one for the status line, and keeps
  going.

OSC. Each target gets a *connected* UDP datagram endpoint
(``create_datagram_endpoint(remote_addr=...)``): on Linux only a connected
socket reports ICMP port-unreachable, which asyncio delivers to
``error_received`` and we count. The frame is encoded once
(:class:`OscFanout`, using :mod:`facestream.protocol.osc`'s encoder) and the same
datagrams go to every target. On the fast path (the target's queue is empty
and the transport is not paused) the datagrams are handed to
``transport.sendto`` right away, which is one ``sendto`` system call; only when
the kernel buffer is full (asyncio calls ``pause_writing``) do frames wait in
the bounded queue. No python-osc dispatcher is involved anywhere (its
``strict_timing`` sleeps inside the event loop).

Recorder. It is the one sink that must not drop: every received raw packet is
written (``facestream.service.logfile.LogWriter``) *before* the packet is decoded, so a
decoding or processing bug cannot lose data. Writes go to a buffered file (a
memory copy) and a periodic task flushes at least every second; close flushes
and closes, so SIGINT leaves a log readable to its last record.

Renderer. :class:`facestream.renderer.face.FaceRenderer` needs its own GL context, which
is bound to the thread that made it, so the sink runs one dedicated thread and
hands frames over through a one-slot mailbox: the latest frame wins and every
overwritten frame is counted as dropped. If no GL context can be made
(``RendererUnavailable``) the sink reports it and the server runs without it.

LSL. An optional pylsl outlet with one 3·n-channel float32 stream at the
model's rate, channels labelled ``NAME_x, NAME_y, NAME_z``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from facestream.service.status import LatencyRecorder, SinkStatus

__all__ = [
    "DropOldestQueue",
    "LslSink",
    "OscFanout",
    "OscTargetSink",
    "RecorderSink",
    "RendererSink",
]


class DropOldestQueue:
    """A bounded FIFO that drops its oldest item when full, and counts the drops.

    Parameters
    ----------
    maxlen : int
        Capacity, items.
    """

    __slots__ = ("_items", "maxlen", "dropped", "_wake")

    def __init__(self, maxlen: int) -> None:
        self._items: collections.deque[Any] = collections.deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.dropped = 0
        self._wake = asyncio.Event()

    def put(self, item: Any) -> None:
        """Append an item; drop (and count) the oldest when full. Never blocks."""
        items = self._items
        if len(items) == self.maxlen:
            self.dropped += 1  # deque(maxlen) evicts the left (oldest) item
        items.append(item)
        self._wake.set()

    def popleft(self) -> Any:
        return self._items.popleft()

    def __len__(self) -> int:
        return len(self._items)

    async def wait(self) -> None:
        """Wait until the queue is non-empty."""
        while not self._items:
            self._wake.clear()
            await self._wake.wait()

    def clear(self) -> None:
        self._items.clear()


# --------------------------------------------------------------------------- OSC


class _TargetProtocol(asyncio.DatagramProtocol):
    def __init__(self, sink: OscTargetSink) -> None:
        self.sink = sink

    def error_received(self, exc: Exception) -> None:
        self.sink.errors += 1
        self.sink.last_error = (
            f"{type(exc).__name__}: {exc.strerror or exc}" if isinstance(exc, OSError) else str(exc)
        )

    def pause_writing(self) -> None:
        self.sink.paused = True

    def resume_writing(self) -> None:
        self.sink.paused = False
        self.sink.queue._wake.set()

    def connection_lost(self, exc: Exception | None) -> None:
        self.sink.transport = None


class OscTargetSink:
    """One OSC receiver (``HOST:PORT``), fed with already-encoded datagrams.

    Parameters
    ----------
    host, port : str, int
        The receiver.
    queue_size : int
        Frames that may wait when the socket buffer is full.
    latency : LatencyRecorder, optional
        Where to record packet-received -> datagram-sent latencies (one
        target records them, so each frame counts once).
    """

    def __init__(
        self, host: str, port: int, *, queue_size: int = 256, latency: LatencyRecorder | None = None
    ) -> None:
        self.host = host
        self.port = port
        self.name = f"osc {host}:{port}"
        self.queue = DropOldestQueue(queue_size)
        self.latency = latency
        self.transport: asyncio.DatagramTransport | None = None
        self.paused = False
        self.sent = 0
        self.datagrams = 0
        self.errors = 0
        self.last_error = ""

    async def start(self) -> None:
        """Create the connected datagram endpoint (resolves the host)."""
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _TargetProtocol(self), remote_addr=(self.host, self.port)
        )
        self.transport = transport

    def offer(self, datagrams: Sequence[bytes], receive_ns: int) -> None:
        """Send now if possible, else queue (dropping the oldest when full)."""
        transport = self.transport
        if transport is None or self.paused or self.queue:
            self.queue.put((datagrams, receive_ns))
            return
        self._send(transport, datagrams, receive_ns)

    def _send(
        self, transport: asyncio.DatagramTransport, datagrams: Sequence[bytes], receive_ns: int
    ) -> None:
        try:
            for d in datagrams:
                transport.sendto(d)
        except (OSError, RuntimeError) as exc:  # closed transport: count it, keep going
            self.errors += 1
            self.last_error = str(exc)
            return
        self.sent += 1
        self.datagrams += len(datagrams)
        if self.latency is not None:
            self.latency.add_ns(time.perf_counter_ns() - receive_ns)

    def offer_batch(
        self, datagram_lists: Sequence[Sequence[bytes]], receive_ns: Sequence[int]
    ) -> None:
        """:meth:`offer` for consecutive frames, with one latency stamp for the batch."""
        transport = self.transport
        queue = self.queue
        n_dgrams = 0
        sent_ns: list[int] = []  # receive times of exactly the frames that went out
        for i, datagrams in enumerate(datagram_lists):
            if transport is None or self.paused or queue:
                queue.put((datagrams, receive_ns[i]))
                continue
            try:
                for d in datagrams:
                    transport.sendto(d)
            except (OSError, RuntimeError) as exc:
                self.errors += 1
                self.last_error = str(exc)
                continue
            sent_ns.append(receive_ns[i])
            n_dgrams += len(datagrams)
        if not sent_ns:
            return
        self.sent += len(sent_ns)
        self.datagrams += n_dgrams
        if self.latency is not None:
            self.latency.add_many_ns(time.perf_counter_ns(), sent_ns)

    async def run(self) -> None:
        """Drain the queue whenever the transport accepts data again."""
        queue = self.queue
        while True:
            await queue.wait()
            while queue and not self.paused and self.transport is not None:
                datagrams, receive_ns = queue.popleft()
                self._send(self.transport, datagrams, receive_ns)
            if queue:
                await asyncio.sleep(0.005)  # paused or no transport: retry shortly

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def status(self) -> SinkStatus:
        note = f"last error: {self.last_error}" if self.errors else ""
        return SinkStatus(self.name, self.sent, self.queue.dropped, self.errors, note)


class OscFanout:
    """Encode each frame once and offer the datagrams to every OSC target.

    Parameters
    ----------
    encode : callable
        ``encode(result) -> list[bytes]``, built by
        built by make_frame_encoder from facestream.protocol.osc.
    targets : sequence of OscTargetSink
        The receivers.
    """

    def __init__(
        self, encode: Callable[[Any], list[bytes]], targets: Sequence[OscTargetSink]
    ) -> None:
        self.encode = encode
        self.targets = list(targets)
        self.encode_errors = 0
        self.last_error = ""

    def offer(self, result: Any, receive_ns: int) -> None:
        try:
            datagrams = self.encode(result)
        except Exception as exc:  # an encoder bug must not stop the stream
            self.encode_errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        for t in self.targets:
            t.offer(datagrams, receive_ns)

    def offer_batch(
        self, batch: Any, receive_ns: Sequence[int], frame_view: Callable[..., Any]
    ) -> None:
        """Encode every frame of a batch once and offer the datagrams to every target."""
        encode = self.encode
        try:
            if getattr(encode, "batch_capable", False):
                lists = encode.encode_batch(batch)  # type: ignore[attr-defined]
            else:
                lists = [encode(frame_view(batch, i)) for i in range(batch.count)]
        except Exception as exc:  # an encoder bug must not stop the stream
            self.encode_errors += batch.count
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        for t in self.targets:
            t.offer_batch(lists, receive_ns)


# ---------------------------------------------------------------------- recorder


class RecorderSink:
    """Record every received raw packet into a replay log, before processing.

    Parameters
    ----------
    writer : object
        An open log writer with ``write(receive_time_us, payload)``,
        ``flush()``, ``close()`` and optionally ``sync()`` (fsync)
        (:func:`facestream.service.protocol_adapters.open_log_writer`).
    path : str
        The log path (for messages).
    flush_interval_s : float
        Longest time between flushes and fsyncs, s.
    """

    def __init__(self, writer: Any, path: str, *, flush_interval_s: float = 0.5) -> None:
        self.writer = writer
        self.path = path
        self.name = f"record {Path(path).name}"
        self.flush_interval_s = flush_interval_s
        self.records = 0
        self.errors = 0
        self.last_error = ""
        self._closed = False

    def record(self, receive_time_us: int, payload: bytes) -> None:
        if self._closed:
            return
        try:
            self.writer.write(receive_time_us, payload)
        except Exception as exc:  # a full disk must not stop the stream
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        self.records += 1

    async def run(self) -> None:
        # Records reach the OS on every write; this timer makes them durable
        # (fsync) at least once a second, in an executor since fsync can block.
        loop = asyncio.get_running_loop()
        sync = getattr(self.writer, "sync", None)
        while True:
            await asyncio.sleep(self.flush_interval_s)
            self.flush()
            if sync is not None and not self._closed:
                try:
                    await loop.run_in_executor(None, sync)
                except Exception as exc:
                    self.errors += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"

    def flush(self) -> None:
        if self._closed:
            return
        try:
            self.writer.flush()
        except Exception as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        self._closed = True
        try:
            self.writer.close()
        except Exception as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def status(self) -> SinkStatus:
        note = f"last error: {self.last_error}" if self.errors else ""
        return SinkStatus(self.name, self.records, 0, self.errors, note)


# ---------------------------------------------------------------------- renderer


class RendererSink:
    """Render the dense mesh in one dedicated thread; the latest frame wins.

    Parameters
    ----------
    model : RegionModelFile
        A model with a mesh.
    path : str
        ``.mp4`` file or a folder for PNG frames (``facestream.renderer.video.open_writer``).
    fps : float
        Frame rate written into the video.
    size : int
        Image size, pixels.
    on_message : callable
        Receives human-readable notes (unavailable GL, writer errors).
    """

    def __init__(
        self,
        model: Any,
        path: str,
        *,
        fps: float,
        size: int = 512,
        on_message: Callable[[str], None] | None = None,
    ) -> None:
        self.model = model
        self.path = path
        self.fps = fps
        self.size = size
        self.name = f"render {Path(path).name}"
        self._on_message = on_message or (lambda _m: None)
        self._cond = threading.Condition()
        self._slot: np.ndarray | None = None
        self._stop = False
        self.rendered = 0
        self.dropped = 0
        self.errors = 0
        self.state = "starting"
        self.available = True
        self._thread: threading.Thread | None = None
        k = len(model.selected_ids)
        # Two buffers swapped under the lock: offer never allocates.
        self._spare = np.zeros((k, 3))

    def start(self) -> None:
        if getattr(self.model, "mesh", None) is None:
            self.available = False
            self.state = "off: the model has no mesh (calibrate with --mesh)"
            self._on_message(f"renderer off: model has no dense mesh; {self.path} not written")
            return
        self._thread = threading.Thread(target=self._run, name="facestream-render", daemon=True)
        self._thread.start()

    def offer(self, result: Any, receive_ns: int) -> None:
        if not self.available:
            return
        with self._cond:
            buf = self._spare
            buf[...] = result.disp_selected_mm
            if self._slot is not None:
                self.dropped += 1
                self._spare = self._slot
            else:
                self._spare = np.empty_like(buf)
            self._slot = buf
            self._cond.notify()

    def offer_batch(
        self, batch: Any, receive_ns: Sequence[int], frame_view: Callable[..., Any]
    ) -> None:
        """Only the batch's last frame can win the mailbox; the others count as dropped."""
        if not self.available or batch.count == 0:
            return
        self.dropped += batch.count - 1
        self.offer(frame_view(batch, batch.count - 1), receive_ns[-1])

    def _run(self) -> None:
        try:
            from facestream.renderer.context import RendererUnavailable, create_context
            from facestream.renderer.face import FaceRenderer
            from facestream.renderer.video import open_writer
        except ImportError as exc:
            self._fail(f"renderer not available ({exc})")
            return
        try:
            ctx = create_context()
        except RendererUnavailable as exc:
            self._fail(f"renderer unavailable: {exc}")
            return
        except Exception as exc:
            self._fail(f"renderer unavailable: {type(exc).__name__}: {exc}")
            return
        writer = None
        face = None
        try:
            face = FaceRenderer(ctx, self.model.mesh, size=(self.size, self.size))
            writer = open_writer(self.path, self.fps)
            self.state = "rendering"
            while True:
                with self._cond:
                    while self._slot is None and not self._stop:
                        self._cond.wait()
                    if self._slot is None and self._stop:
                        break
                    disp = self._slot
                    self._slot = None
                assert disp is not None
                image = face.render(disp)
                _write_frame(writer, image)
                self.rendered += 1
                with self._cond:
                    self._spare = disp  # recycle the buffer
        except Exception as exc:
            self.errors += 1
            self._fail(f"renderer stopped: {type(exc).__name__}: {exc}")
        finally:
            if writer is not None:
                try:
                    writer.close()  # the MP4 is only complete after this
                except Exception as exc:
                    self.errors += 1
                    self._on_message(f"renderer: closing {self.path} failed: {exc}")
            if face is not None:
                with contextlib.suppress(Exception):
                    face.release()
            with contextlib.suppress(Exception):
                ctx.release()
            self.state = f"stopped after {self.rendered} frames"

    def _fail(self, message: str) -> None:
        self.available = False
        self.state = "off"
        self._on_message(message + "; the server keeps running without it")

    def close(self, timeout_s: float = 10.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def status(self) -> SinkStatus:
        return SinkStatus(self.name, self.rendered, self.dropped, self.errors, self.state)


def _write_frame(writer: Any, image: np.ndarray) -> None:
    for method in ("write", "append_data", "append"):
        fn = getattr(writer, method, None)
        if fn is not None:
            fn(image)
            return
    raise TypeError(f"video writer {type(writer).__name__} has no write/append_data method")


# --------------------------------------------------------------------------- LSL


class LslSink:
    """Publish all markers as one LSL stream of 3·n float32 channels.

    Parameters
    ----------
    labels : sequence of str
        Channel labels, ``NAME_x, NAME_y, NAME_z`` per marker.
    rate_hz : float
        Nominal rate (the model's).
    name : str
        Stream name; the source id is ``facestream-<model_id>``.
    model_id : str
        Identifies the model in the stream metadata.
    queue_size : int
        Bound of the queue, frames.
    """

    def __init__(
        self,
        labels: Sequence[str],
        rate_hz: float,
        *,
        name: str = "facestream",
        model_id: str = "",
        queue_size: int = 256,
    ) -> None:
        import pylsl

        self._pylsl = pylsl
        self.name = f"lsl {name}"
        n_channels = len(labels)
        info = pylsl.StreamInfo(
            name, "Mocap", n_channels, float(rate_hz), pylsl.cf_float32, f"facestream-{model_id}"
        )
        channels = info.desc().append_child("channels")
        for label in labels:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", "millimeters")
            ch.append_child_value("type", "Position")
        info.desc().append_child_value("model_id", model_id)
        self.outlet = pylsl.StreamOutlet(info)
        self.n_channels = n_channels
        self.queue = DropOldestQueue(queue_size)
        self.sent = 0
        self.errors = 0

    def offer(self, result: Any, receive_ns: int) -> None:
        self.queue.put(result.positions_mm.astype(np.float32).ravel())

    def offer_batch(
        self, batch: Any, receive_ns: Sequence[int], frame_view: Callable[..., Any]
    ) -> None:
        samples = batch.positions_mm[: batch.count].astype(np.float32).reshape(batch.count, -1)
        put = self.queue.put
        for row in samples:
            put(row)

    async def run(self) -> None:
        queue = self.queue
        while True:
            await queue.wait()
            while queue:
                sample = queue.popleft()
                try:
                    self.outlet.push_sample(sample)
                except Exception:
                    self.errors += 1
                    continue
                self.sent += 1

    def close(self) -> None:
        with contextlib.suppress(Exception):
            del self.outlet

    def status(self) -> SinkStatus:
        return SinkStatus(self.name, self.sent, self.queue.dropped, self.errors)
