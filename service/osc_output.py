"""OSC output: encode each batch once, send the datagrams to every receiver.

Every OSC byte comes from :class:`facestream.protocol.osc.OscFrameEncoder`
(batches included); this module only chooses the layout for a model, maps
device time to capture time for the bundle timetags
(:class:`facestream.protocol.clock.CaptureClock`, fed with the wall clock
here) and hands the bytes to the transports.

Each receiver gets a *connected* UDP datagram endpoint
(``create_datagram_endpoint(remote_addr=...)``): on Linux only a connected
socket reports ICMP port-unreachable, which asyncio delivers to
``error_received`` and we count. On the fast path (the receiver's queue is
empty and the transport is not paused) the datagrams go to
``transport.sendto`` at once; only when the kernel buffer is full (asyncio
calls ``pause_writing``) do frames wait in the bounded queue, where the
oldest is dropped and counted.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence

import numpy as np
from facestream.calibration.model_file import RegionModelFile
from facestream.protocol.clock import CaptureClock
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.features import FeatureExtractor
from facestream.protocol.osc import OscFrameEncoder, OscOutputLayout
from facestream.service.config import ServeError
from facestream.service.queues import DropOldestQueue
from facestream.service.results import FLAG_HEAD_POSE, BatchResult
from facestream.service.status import LatencyRecorder, SinkStatus
from numpy.typing import NDArray

__all__ = ["OSC_LAYOUTS", "ModelOscEncoder", "OscFanout", "OscTargetSink"]

OSC_LAYOUTS = {
    "compact": OscOutputLayout.compact,
    "per-marker": OscOutputLayout.per_marker,
    "features": OscOutputLayout.features_only,
}
"""The CLI's layout names and the protocol layouts they build."""


class ModelOscEncoder:
    """``encode_batch(batch) -> datagrams per frame`` for one model and one layout.

    Parameters
    ----------
    model : RegionModelFile
        Supplies the marker names, the region count and the feature markers.
    layout : {"compact", "per-marker", "features"}
        The OSC output layout.
    prefix : str
        Address prefix.
    bundles : bool
        One bundle per frame, or bare messages.
    regions : bool
        Also send ``/face/regions`` with the k driver displacements (mm).
    frame_number : {"int", "split", "string"}
        How ``/face/frame`` carries the frame number (``--osc-frame-number``;
        ``split`` and ``string`` stay exact in Pd/Max's 32-bit floats).
    wall_clock_s : callable
        The wall clock (unix s) that bounds the timetags; tests pass a fixed one.

    Attributes
    ----------
    clock : CaptureClock
        Device time -> capture time (unix s) for the timetags; the replay's
        cache warming saves and restores it with ``snapshot()``/``restore()``.
    """

    def __init__(
        self,
        model: RegionModelFile,
        *,
        layout: str = "compact",
        prefix: str = "/face",
        bundles: bool = True,
        regions: bool = False,
        frame_number: str = "int",
        wall_clock_s: Callable[[], float] = time.time,
    ) -> None:
        try:
            factory = OSC_LAYOUTS[layout]
        except KeyError:
            raise ServeError(f"unknown OSC layout {layout!r} ({', '.join(OSC_LAYOUTS)})") from None
        features: FeatureExtractor | None
        try:
            features = FeatureExtractor(model.layout.names, model.rest_positions_mm)
        except LocalProtocolError:
            if layout == "features":
                raise ServeError(
                    "OSC layout 'features' needs the lip and jaw markers, "
                    "which this model's layout lacks"
                ) from None
            features = None  # a layout without the lip/jaw markers: no /face/features
        try:
            out_layout = factory(
                prefix=prefix,
                bundle=bundles,
                features=features is not None,
                regions=regions,
                frame_number=frame_number,
            )
            self.encoder = OscFrameEncoder(out_layout, model.layout.names, n_regions=model.k)
        except LocalProtocolError as exc:
            raise ServeError(f"OSC layout {layout!r}: {exc}") from None
        self.features = features
        self.send_head = out_layout.head and bool(model.head_marker_ids)
        self.send_regions = regions
        self.clock = CaptureClock()
        self._wall_clock_s = wall_clock_s

    def encode_batch(self, batch: BatchResult) -> list[list[bytes]]:
        """The datagrams of every frame of a batch, in order."""
        n = batch.count
        if n == 1:  # a live frame: encode() with Python scalars, no batch columns
            return [self._encode_one(batch)]
        positions = batch.positions_mm[:n]
        flags = batch.flags[:n]
        return self.encoder.encode_batch(
            batch.frame_numbers[:n],
            positions,
            timetags_s=self.clock.capture_times_s(batch.device_times_us[:n], self._wall_clock_s()),
            flags=batch.wire_flags(),
            features_mm=None if self.features is None else self.features.compute_many(positions),
            head_poses=batch.head_pose[:n] if self.send_head else None,
            head_valid=(flags & FLAG_HEAD_POSE) != 0 if self.send_head else None,
            regions_mm=batch.disp_selected_mm[:n] if self.send_regions else None,
        )

    def _encode_one(self, batch: BatchResult) -> list[bytes]:
        """The datagrams of frame 0: what :meth:`encode_batch` gives for it, by the same rules."""
        flags = int(batch.flags[0])
        positions = batch.positions_mm[0]
        return self.encoder.encode(
            int(batch.frame_numbers[0]),
            positions,
            timetag=self.clock.capture_time_s(int(batch.device_times_us[0]), self._wall_clock_s()),
            flags=batch.wire_flag(0),
            features_mm=None if self.features is None else self.features.compute(positions),
            head_pose=batch.head_pose[0] if self.send_head and flags & FLAG_HEAD_POSE else None,
            regions_mm=batch.disp_selected_mm[0] if self.send_regions else None,
        )


_REOPEN_FIRST_S = 0.05  # first retry after a failed reopen; doubles up to the cap
_REOPEN_MAX_S = 2.0


class _TargetProtocol(asyncio.DatagramProtocol):
    def __init__(self, sink: OscTargetSink) -> None:
        self.sink = sink
        self.transport: asyncio.BaseTransport | None = None

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable (receiver not running) and friends: count, go on.
        self.sink.errors += 1
        self.sink.last_error = (
            f"{type(exc).__name__}: {exc.strerror or exc}" if isinstance(exc, OSError) else str(exc)
        )

    def pause_writing(self) -> None:
        self.sink.paused = True

    def resume_writing(self) -> None:
        self.sink.paused = False
        self.sink.queue.wake()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def connection_lost(self, exc: Exception | None) -> None:
        # Only this protocol's own transport: a reopened one must stay.
        if self.sink.transport is self.transport:
            self.sink.transport = None
            if exc is not None:
                self.sink.errors += 1
                self.sink.last_error = f"socket lost: {exc}"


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
        receiver records them, so each frame counts once).
    """

    def __init__(
        self, host: str, port: int, *, queue_size: int = 256, latency: LatencyRecorder | None = None
    ) -> None:
        self.host = host
        self.port = port
        self.name = f"osc {host}:{port}"
        self.queue: DropOldestQueue[tuple[list[bytes], int]] = DropOldestQueue(queue_size)
        self.latency = latency
        self.transport: asyncio.DatagramTransport | None = None
        self.paused = False
        self.sent = 0
        self.datagrams = 0
        self.errors = 0
        self.last_error = ""
        self.reopened = 0  # transports re-created after one was lost
        self._closed = False

    async def start(self) -> None:
        """Create the connected datagram endpoint (resolves the host)."""
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _TargetProtocol(self), remote_addr=(self.host, self.port)
        )
        self.transport = transport

    def _sendto(self, transport: asyncio.DatagramTransport, datagrams: list[bytes]) -> bool:
        try:
            for d in datagrams:
                transport.sendto(d)
        except (OSError, RuntimeError) as exc:  # closed transport: count it, keep going
            self.errors += 1
            self.last_error = str(exc)
            return False
        self.datagrams += len(datagrams)
        return True

    def offer_batch(self, datagram_lists: list[list[bytes]], receive_ns: NDArray[np.int64]) -> None:
        """Send each frame's datagrams now if possible, else queue (the oldest is dropped)."""
        transport = self.transport
        queue = self.queue
        if len(datagram_lists) == 1 and transport is not None and not (self.paused or queue):
            # A live frame: the same steps as the loop below, without its lists.
            if self._sendto(transport, datagram_lists[0]):
                self.sent += 1
                if self.latency is not None:
                    self.latency.add_ns(time.perf_counter_ns() - int(receive_ns[0]))
            return
        sent: list[int] = []  # frames that went out, for the latency stamps
        for i, datagrams in enumerate(datagram_lists):
            if transport is None or self.paused or queue:
                queue.put((datagrams, int(receive_ns[i])))
            elif self._sendto(transport, datagrams):
                sent.append(i)
        if sent:
            self.sent += len(sent)
            if self.latency is not None:
                self.latency.add_many_ns(time.perf_counter_ns(), receive_ns[sent])

    def send_queued(self) -> None:
        """Send the oldest queued frame (the caller checks the transport is open)."""
        datagrams, receive_ns = self.queue.popleft()
        if self.transport is not None and self._sendto(self.transport, datagrams):
            self.sent += 1
            if self.latency is not None:
                self.latency.add_ns(time.perf_counter_ns() - receive_ns)

    async def run(self) -> None:
        """Drain the queue whenever the transport accepts data again.

        A transport that asyncio closed under us (``connection_lost`` after a
        fatal socket error) is opened again, with a capped backoff, so one
        bad moment does not silence this receiver for the rest of the run.
        """
        queue = self.queue
        backoff_s = _REOPEN_FIRST_S
        while True:
            await queue.wait()
            if self.transport is None and not self._closed:
                try:
                    await self.start()
                except OSError as exc:
                    self.errors += 1
                    self.last_error = f"reopening: {exc.strerror or exc}"
                    await asyncio.sleep(backoff_s)
                    backoff_s = min(2 * backoff_s, _REOPEN_MAX_S)
                    continue
                self.reopened += 1
                backoff_s = _REOPEN_FIRST_S
            while queue and not self.paused and self.transport is not None:
                self.send_queued()
            if queue:
                await asyncio.sleep(0.005)  # paused: retry shortly

    def close(self) -> None:
        self._closed = True
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def status(self) -> SinkStatus:
        note = f"last error: {self.last_error}" if self.errors else ""
        if self.reopened:
            note = f"{note}; " if note else ""
            note += f"socket reopened {self.reopened}x"
        return SinkStatus(self.name, self.sent, self.queue.dropped, self.errors, note)


class OscFanout:
    """Encode each batch once and offer the datagrams to every OSC receiver.

    Parameters
    ----------
    encoder : ModelOscEncoder
    targets : sequence of OscTargetSink
    """

    def __init__(self, encoder: ModelOscEncoder, targets: Sequence[OscTargetSink]) -> None:
        self.encoder = encoder
        self.targets = list(targets)
        self.encode_errors = 0
        self.last_error = ""

    def offer_batch(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> None:
        try:
            lists = self.encoder.encode_batch(batch)
        except Exception as exc:  # an encoder bug must not stop the stream
            self.encode_errors += batch.count
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        for t in self.targets:
            t.offer_batch(lists, receive_ns)
