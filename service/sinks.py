"""Where reconstructed frames go besides OSC: the recorder and the renderer.

Rules every sink follows
------------------------
* **One interface** (:class:`BatchSink`). ``offer_batch(batch, receive_ns)``
  with a :class:`facestream.service.results.BatchResult` of N >= 1 frames; it
  is synchronous, O(N), and never awaits or blocks. ``warm_batch(batch)``
  runs that work again before a replay deadline, sending and changing
  nothing; a sink with nothing to warm inherits the protocol's no-op.
* **Its own bounded queue** (:class:`facestream.service.queues.DropOldestQueue`):
  when a sink cannot keep up, the oldest frames are dropped and counted.
* **Read-only: copy what you keep, never write.** The pipeline reuses its
  buffers; a sink that keeps data past ``offer_batch`` keeps its own copy.
  No sink writes into a batch's arrays (nor into :meth:`wire_flags`): a
  held frame repeats the last good frame from those buffers, and the other
  sinks read them after you, so a write would change frames still to come.
  The pipeline's batches hold read-only views (``BatchResult.seal``): a
  write raises ``ValueError``. Compute into your own arrays instead.
* **Faults are counted, never raised.** A renderer without GL, a full disk:
  the sink counts the error, notes the last one for the status line, and
  keeps going.

Recorder. It is the one sink that must not drop: every received raw payload
is written (:class:`facestream.service.logfile.LogWriter`) *before* it is
decoded, so a decoding or processing bug cannot lose data. The writer is
unbuffered (each record reaches the OS at once, so a killed process loses no
appended record); a periodic task fsyncs every 0.5 s, in an executor since
fsync can block.

Renderer. :class:`facestream.renderer.face.FaceRenderer` needs its own GL
context, which is bound to the thread that made it, so the sink runs one
dedicated thread and hands frames over through a one-slot mailbox: the
latest frame wins and every overwritten frame is counted as dropped. If no GL
context can be made the sink reports it and the server runs without it.

LSL lives in :mod:`facestream.service.lsl_output`.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
from facestream.calibration.model_file import RegionModelFile
from facestream.service.results import BatchResult
from facestream.service.status import SinkStatus
from numpy.typing import NDArray

__all__ = [
    "BatchSink",
    "RecordWriter",
    "RecorderSink",
    "RendererSink",
]


class BatchSink(Protocol):
    """Anything that takes reconstructed batches (the renderer, LSL, the avatar output).

    The project's sinks subclass it, so that they inherit the no-op
    :meth:`warm_batch`; a test's probe with ``offer_batch`` alone is taken
    too (:class:`facestream.service.ingest.Ingest` warms only sinks that
    define their own).
    """

    def offer_batch(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> None:
        """Take the batch's N frames (``receive_ns``: their receive times, shape (N,) or ()).

        ``batch`` is read-only: copy what you keep, never write into it.
        """
        ...

    def warm_batch(self, batch: BatchResult) -> None:
        """Do ``offer_batch``'s work on ``batch`` again, sending, counting and keeping nothing.

        :meth:`facestream.service.ingest.Ingest.warm` calls it a moment before
        a replay deadline, so that the frame then runs on warm caches. The
        default has nothing to warm.
        """
        return None  # a body: the default, not an abstract member


class RecordWriter(Protocol):
    """What the recorder writes to (:class:`facestream.service.logfile.LogWriter`)."""

    def append(self, receive_time_us: int, payload: bytes) -> None: ...
    def flush(self) -> None: ...
    def sync(self) -> None: ...
    def close(self) -> None: ...


class RecorderSink:
    """Record every received raw packet into a replay log, before processing.

    Parameters
    ----------
    writer : RecordWriter
        An open log writer (:func:`facestream.service.logfile.open_recording`).
    path : str
        The log path (for messages).
    flush_interval_s : float
        Longest time between flushes and fsyncs, s.
    """

    def __init__(
        self,
        writer: RecordWriter,
        path: str,
        *,
        flush_interval_s: float = 0.5,
        on_message: Callable[[str], None] | None = None,
    ) -> None:
        self.writer = writer
        self.path = path
        self.name = f"record {Path(path).name}"
        self.flush_interval_s = flush_interval_s
        self.records = 0
        self.errors = 0
        self.last_error = ""
        self.lost = 0  # payloads that could not be written
        self.failing = False  # the last write failed; an alert was said
        self._closed = False
        self._on_message = on_message or (lambda _m: None)

    def record(self, receive_time_us: int, payload: bytes) -> None:
        if self._closed:
            return
        try:
            self.writer.append(receive_time_us, payload)
        except Exception as exc:  # a full disk must not stop the stream
            self.errors += 1
            self.lost += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            if not self.failing:  # one alert when it starts, one when it clears
                self.failing = True
                self._on_message(
                    f"RECORDING FAILED: {self.path}: {self.last_error}; frames keep flowing "
                    "to the outputs but are NOT being recorded"
                )
            return
        if self.failing:
            self.failing = False
            self._on_message(
                f"recording resumed: {self.path}; {self.lost} received payload(s) "
                "are missing from the log"
            )
        self.records += 1

    async def run(self) -> None:
        # Records reach the OS on every write; this timer makes them durable
        # (fsync) every flush_interval_s (0.5 s), in an executor since fsync can block.
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(self.flush_interval_s)
            self.flush()
            if not self._closed:
                try:
                    await loop.run_in_executor(None, self.writer.sync)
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

    @property
    def failed(self) -> bool:
        """Recording lost data during the run (the exit code of serve says so)."""
        return self.errors > 0

    def status(self) -> SinkStatus:
        note = f"last error: {self.last_error}" if self.errors else ""
        if self.lost:
            note = f"{self.lost} payload(s) NOT recorded; " + note
        return SinkStatus(self.name, self.records, self.lost, self.errors, note)


# ---------------------------------------------------------------------- renderer


class RendererSink(BatchSink):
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
        model: RegionModelFile,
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
        # Buffers swapped under the lock; a new one only when the renderer holds both.
        self._spare = np.zeros((k, 3))

    def start(self) -> None:
        if self.model.mesh is None:
            self.available = False
            self.state = "off: the model has no mesh (calibrate with --mesh)"
            self._on_message(f"renderer off: model has no dense mesh; {self.path} not written")
            return
        self._thread = threading.Thread(target=self._run, name="facestream-render", daemon=True)
        self._thread.start()

    def offer_batch(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> None:
        """Only the batch's last frame can win the mailbox; the others count as dropped."""
        if not self.available or batch.count == 0:
            return
        with self._cond:
            self.dropped += batch.count - 1
            buf = self._spare
            buf[...] = batch.disp_selected_mm[batch.count - 1]
            if self._slot is not None:
                self.dropped += 1
                self._spare = self._slot
            else:
                self._spare = np.empty_like(buf)
            self._slot = buf
            self._cond.notify()

    def _run(self) -> None:
        # The renderer is optional (moderngl and an EGL driver): imported only
        # when a render sink runs, so a server without GL still starts.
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
            mesh = self.model.mesh
            assert mesh is not None  # start() runs no thread for a model without a mesh
            face = FaceRenderer(ctx, mesh, size=(self.size, self.size))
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
                writer.write(image)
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
