"""LSL output (``serve --lsl``): the markers as an XDF MoCap stream, and a frame-info stream.

The streams' channels and meta-data (the XDF MoCap conventions that
LabRecorder users and XDF readers expect) are described in
:mod:`facestream.service.lsl_metadata`; this module makes the outlets and
pushes the samples.

Time stamps. A sample's time stamp is its frame's *device* time mapped onto
``pylsl.local_clock()`` by :class:`facestream.protocol.clock.DriftClock`
(an online offset and drift fit over the least-delayed frames), so the
intervals between samples are the device's, not those of this process's
event loop. The receive time fed to the fit is the transport callback's
``perf_counter_ns``, moved onto ``local_clock()``. The frames of the first
``settle_s`` (0.25 s) of device time (at most that long on the host's
clock, too) are held back and stamped once the
estimate has seen them all: the first frames of a run often arrive late
(the loop is starting its tasks), and stamped at once they would sit
late, then squeezed together until the estimate caught up (intervals of
0.1 ms where the device's are 8.3 ms, seen here under load).

Nominal rate. LSL fixes a stream's nominal rate when its outlet is made,
and an XDF analysis trusts it. A replay's rate is known before the first
frame (``rate_hz``). A live source's is not (``rate_hz=None``): the outlets
are made once a source says its rate (:meth:`LslSink.announce_rate`, QTM's
frequency) or the first ``measure_s`` (0.5 s) of device times measure it
(:func:`facestream.service.rate_check.device_rate_hz`, snapped to a common
mocap rate within 1 %); where the rate cannot be measured within
``measure_wait_s`` of the first frame, the model's is announced. One line
says which rate and why. Until then the frames are held, as while the clock
settles, and after it until every outlet has a consumer or
``consumer_wait_s`` has passed (a recorder can connect only once the stream
exists, and liblsl gives a consumer only what is pushed after it connects):
the held frames then go out with their own device-time stamps, so a
recorder that was waiting for the stream loses none of them. Outlets that
liblsl cannot make then turn the sink off: one line, one error, the held
frames dropped; the stream and the server go on.

End of stream. :meth:`LslSink.drain` pushes what the queue still holds and,
when consumers are connected, waits a short, bounded linger so that liblsl
sends the last samples before :meth:`LslSink.close` destroys the outlets.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

import numpy as np
from facestream.calibration.model_file import RegionModelFile
from facestream.protocol.clock import DriftClock
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.features import FeatureExtractor
from facestream.service.lsl_config import release_local_lsl_config, use_local_lsl_config
from facestream.service.lsl_metadata import (
    describe_frame_info,
    describe_mocap,
    frame_info_channels,
)
from facestream.service.queues import DropOldestQueue
from facestream.service.rate_check import device_rate_hz, nominal_rate_hz
from facestream.service.results import BatchResult
from facestream.service.sinks import BatchSink
from facestream.service.status import SinkStatus
from numpy.typing import NDArray

__all__ = ["LslSink"]

_Item = tuple[float, NDArray[np.float32], NDArray[np.float64] | None]
_POLL_S = 0.01
"""How often :meth:`LslSink.run` looks at the held frames' timers before their release."""


class LslSink(BatchSink):
    """Publish the markers as an XDF MoCap stream and the frame state as a frame-info stream.

    Parameters
    ----------
    labels : sequence of str
        Channel labels, ``NAME_x, NAME_y, NAME_z`` per marker, layout order.
    rate_hz : float or None
        Nominal rate of the MoCap stream, Hz; None for a live stream, whose
        rate is said by its source (:meth:`announce_rate`) or measured.
    name : str
        Stream name; the frame-info stream is ``NAME-frames``; the source
        ids are ``facestream-<model_id>`` and ``facestream-<model_id>-frames``.
    model_id : str
        Identifies the model in the stream metadata.
    layout_name : str
        The marker layout's name (``face57``), in the metadata.
    marker_ids : sequence of int
        Layout ids of the markers, layout order (``setup/markers``).
    selected_markers : sequence of str
        Names of the model's selected markers, selection order: the
        ``unobserved_NAME`` channels, and ``selected`` in ``setup/markers``.
    features : FeatureExtractor, optional
        Adds the four feature channels to the frame-info stream.
    frame_info : bool
        Publish the frame-info stream.
    queue_size : int
        Bound of the queue, frames.
    allow_remote : bool
        Keep liblsl's own configuration (the lab's ``lsl_api.cfg``); by
        default the stream is kept to this machine (:func:`use_local_lsl_config`).
    linger_s : float
        How long :meth:`drain` waits for connected consumers to receive the
        last samples, s.
    settle_s : float
        Device time held back at the start while the clock estimate settles, s
        (0: none); released after that long on the event loop's clock, too.
    model_rate_hz : float, optional
        The model's rate, Hz: announced where a live stream's rate cannot be
        measured, and named in the line that says the rate.
    measure_s : float
        Device time whose intervals measure a live stream's rate, s.
    measure_wait_s : float
        Longest wait for a live stream's rate from the first frame, s (on
        the event loop's clock); the model's rate after it.
    consumer_wait_s : float
        Longest hold of the first frames, after outlets made for a live
        stream, for every outlet to get a consumer, s.
    say : callable, optional
        Writes an operator line (the rate announced for a live stream).

    Attributes
    ----------
    nominal_rate_hz : float or None
        The rate the outlets announce; None until they are made.
    """

    def __init__(
        self,
        labels: Sequence[str],
        rate_hz: float | None,
        *,
        name: str = "facestream",
        model_id: str = "",
        layout_name: str = "",
        marker_ids: Sequence[int] = (),
        selected_markers: Sequence[str] = (),
        features: FeatureExtractor | None = None,
        frame_info: bool = True,
        queue_size: int = 256,
        allow_remote: bool = False,
        linger_s: float = 0.25,
        settle_s: float = 0.25,
        model_rate_hz: float | None = None,
        measure_s: float = 0.5,
        measure_wait_s: float = 2.0,
        consumer_wait_s: float = 2.0,
        say: Callable[[str], None] | None = None,
    ) -> None:
        self.name = f"lsl {name}"
        self.stream_name = name
        self.linger_s = float(linger_s)
        labels = list(labels)
        self.n_channels = len(labels) + 1
        self._labels = labels
        self._described = (model_id, layout_name, tuple(marker_ids))
        self.features = features
        self.selected_markers = tuple(selected_markers)
        self.info_channels = frame_info_channels(
            features=features is not None, selected_markers=self.selected_markers
        )
        self.frame_info = bool(frame_info)
        self.outlet: Any = None
        self.info_outlet: Any = None
        self.nominal_rate_hz: float | None = None
        self.model_rate_hz = None if model_rate_hz is None else float(model_rate_hz)
        self.say = say
        self.measure_us = round(measure_s * 1e6)
        self.measure_wait_s = float(measure_wait_s)
        self.consumer_wait_s = float(consumer_wait_s)
        # When the outlets were made for a live stream (monotonic s); None: no consumer wait.
        self._opened_at: float | None = None
        self.clock = DriftClock()
        self.queue: DropOldestQueue[_Item] = DropOldestQueue(queue_size)
        self.settle_us = round(settle_s * 1e6)
        self.settle_s = float(settle_s)
        # (device time, sample, info) held while the estimate settles and, for a
        # live stream, until its outlets are made and consumed; None after.
        self._held: list[tuple[int, NDArray[np.float32], NDArray[np.float64] | None]] | None = (
            [] if self.settle_us > 0 or rate_hz is None else None
        )
        self._held_since: float | None = None  # monotonic s of the first held frame
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        # Outlets that could not be made mid-stream turn the sink off for the run.
        self.disabled = False
        self.held_dropped = 0  # frames held when that happened
        # Last: the configuration file, which every exit from here on removes.
        self._config_path: str | None = None
        if allow_remote:
            self.config_note = "lab LSL config"
        else:
            self.config_note, self._config_path = use_local_lsl_config()
        try:
            import pylsl  # optional: only a server with --lsl needs liblsl

            self._pylsl: ModuleType = pylsl
            self._local_clock = pylsl.local_clock
            if rate_hz is not None:
                self._open_outlets(float(rate_hz))
        except BaseException:  # liblsl missing or failing: no sink, no file left
            release_local_lsl_config(self._config_path)
            raise

    @classmethod
    def for_model(
        cls, model: RegionModelFile, labels: Sequence[str], rate_hz: float | None, **kwargs: Any
    ) -> LslSink:
        """An LSL sink described from a region model (layout, ids, selection, features)."""
        layout = model.layout
        try:
            features: FeatureExtractor | None = FeatureExtractor(
                layout.names, model.rest_positions_mm
            )
        except LocalProtocolError:  # a layout without the lip and jaw markers
            features = None
        names = dict(zip(layout.ids, layout.names, strict=True))
        described: dict[str, Any] = {
            "model_id": model.model_id,
            "layout_name": layout.name,
            "marker_ids": layout.ids,
            "selected_markers": [names[i] for i in model.selected_ids],
            "features": features,
            "model_rate_hz": float(model.rate_hz),
        }
        return cls(labels, rate_hz, **(described | kwargs))

    def _open_outlets(self, rate_hz: float) -> None:
        """Make the outlets, announcing ``rate_hz`` as the MoCap stream's nominal rate."""
        pylsl = self._pylsl
        model_id = self._described[0]
        name = self.stream_name
        info = pylsl.StreamInfo(
            name, "MoCap", self.n_channels, rate_hz, pylsl.cf_float32, f"facestream-{model_id}"
        )
        describe_mocap(
            info,
            self._labels,
            model_id=model_id,
            layout_name=self._described[1],
            marker_ids=self._described[2],
            selected_markers=self.selected_markers,
        )
        self.outlet = pylsl.StreamOutlet(info)
        if self.frame_info:
            finfo = pylsl.StreamInfo(
                f"{name}-frames",
                "FrameInfo",
                len(self.info_channels),
                pylsl.IRREGULAR_RATE,
                pylsl.cf_double64,
                f"facestream-{model_id}-frames",
            )
            describe_frame_info(finfo, self.info_channels, model_id=model_id, mocap_name=name)
            self.info_outlet = pylsl.StreamOutlet(finfo)
        self.nominal_rate_hz = rate_hz

    def announce_rate(self, rate_hz: float, origin: str) -> None:
        """Make a live stream's outlets at the rate its source says (QTM's frequency).

        Parameters
        ----------
        rate_hz : float
            The rate the device streams at, Hz.
        origin : str
            Who says it, for the operator's line (``"QTM's frequency"``).

        A rate that comes after the outlets were made changes nothing (LSL
        cannot change a nominal rate); the line says so when it differs.
        """
        if self.disabled:
            return
        if self.nominal_rate_hz is not None:
            if abs(rate_hz - self.nominal_rate_hz) > 1e-6 * rate_hz and self.say is not None:
                self.say(
                    f"LSL {self.stream_name}: {origin} is {rate_hz:g} Hz; the outlet was made "
                    f"at {self.nominal_rate_hz:g} Hz and keeps it"
                )
            return
        self._open_live(float(rate_hz), origin)

    def _open_live(self, rate_hz: float, why: str) -> None:
        try:
            self._open_outlets(rate_hz)
        except Exception as exc:  # mid-stream: must cost LSL alone, never the stream or server
            self._disable(exc)
            return
        self._opened_at = time.monotonic()
        if self.say is not None:
            rate = self.model_rate_hz
            model = "" if rate is None else f"; the model's is {rate:g} Hz"
            self.say(f"LSL {self.stream_name}: nominal rate {rate_hz:g} Hz, {why}{model}")

    def _disable(self, exc: Exception) -> None:
        """Run without LSL: the error counted and said once, the held frames dropped."""
        self.disabled = True
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        self.held_dropped += len(self._held or ())
        self._held = self._held_since = self._opened_at = None
        self.outlet = self.info_outlet = None  # a half-made pair: the MoCap outlet alone
        if self.say is not None:
            self.say(
                f"LSL outlet {self.stream_name} unavailable ({self.last_error}); running without it"
            )

    def _measure_rate(self, *, final: bool) -> None:
        """Open a live stream's outlets at the rate its held device times measure.

        ``final``: the wait is over (``measure_wait_s``, or the stream ends):
        the rate measured on what is held, else the model's.
        """
        held = self._held or []
        span_us = held[-1][0] - held[0][0] if held else 0
        if not final and span_us < self.measure_us:
            return
        measured = device_rate_hz([h[0] for h in held])
        if measured == measured:
            self._open_live(
                nominal_rate_hz(measured),
                f"measured from the stream's device times ({measured:.2f} Hz over "
                f"{len(held)} frames)",
            )
        elif final:
            fallback = self.model_rate_hz if self.model_rate_hz is not None else 0.0
            self._open_live(
                fallback,
                f"the model's: {len(held)} frame(s) could not measure the stream's rate",
            )

    def _consumed(self) -> bool:
        """A live stream's outlets have their consumers, or waited ``consumer_wait_s`` for them."""
        opened = self._opened_at
        if opened is None:
            return True
        outlets = [o for o in (self.outlet, self.info_outlet) if o is not None]
        try:
            ready = all(o.have_consumers() for o in outlets)
        except Exception:  # a failing outlet: nothing to wait for
            ready = True
        if ready or time.monotonic() - opened >= self.consumer_wait_s:
            self._opened_at = None
            return True
        return False

    # ------------------------------------------------------------ the path

    def lsl_times_s(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> list[float]:
        """The batch's time stamps: device times mapped onto ``local_clock()``."""
        n = batch.count
        # The receive times on local_clock(): its distance from perf_counter
        # is read once per batch (both are monotonic; they need not be equal).
        base_s = self._local_clock() - time.perf_counter_ns() * 1e-9
        host = self.clock.host_time_s
        if n == 1:  # a live frame: no array conversions
            return [host(int(batch.device_times_us[0]), base_s + int(receive_ns[0]) * 1e-9)]
        recv = np.broadcast_to(np.asarray(receive_ns, dtype=np.int64), (n,)).tolist()
        dev = batch.device_times_us[:n].tolist()
        return [host(d, base_s + r * 1e-9) for d, r in zip(dev, recv, strict=True)]

    def offer_batch(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> None:
        if self.disabled:
            return
        n = batch.count
        times = self.lsl_times_s(batch, receive_ns)
        flags = batch.wire_flags()
        samples = np.empty((n, self.n_channels), dtype=np.float32)
        samples[:, :-1] = batch.positions_mm[:n].reshape(n, -1)
        samples[:, -1] = flags
        info: NDArray[np.float64] | None = None
        if self.frame_info:
            info = np.empty((n, len(self.info_channels)))
            info[:, 0] = batch.frame_numbers[:n]
            info[:, 1] = batch.device_times_us[:n]
            info[:, 2] = flags
            info[:, 3:10] = batch.head_pose[:n]
            col = 10
            if self.features is not None:
                info[:, col : col + 4] = self.features.compute_many(batch.positions_mm[:n])
                col += 4
            if self.selected_markers:
                info[:, col:] = batch.unobserved[:n]
        held = self._held
        if held is None:
            put = self.queue.put
            for i in range(n):
                put((times[i], samples[i], None if info is None else info[i]))
            return
        if not held and n:
            self._held_since = time.monotonic()
        for i, dev_us in enumerate(batch.device_times_us[:n].tolist()):
            held.append((dev_us, samples[i], None if info is None else info[i]))
        if self.outlet is None:
            self._measure_rate(final=False)  # disabled: _release_held finds nothing
        span_us = held[-1][0] - held[0][0]
        if not 0 <= span_us < self.settle_us or len(held) >= self.queue.maxlen:
            self._release_held()

    def _poll_held(self) -> None:
        """The held frames' timers, on this process's clock (frames may pause)."""
        since = self._held_since
        if self._held is None or since is None:
            return
        waited_s = time.monotonic() - since
        if self.outlet is None and waited_s >= self.measure_wait_s:
            self._measure_rate(final=True)
        # A device that sends a few frames and pauses is not held up for longer.
        if waited_s >= self.settle_s:
            self._release_held()

    def _release_held(self) -> None:
        """Stamp the held frames with the estimate that has seen them all, and push them.

        Only once the outlets exist and (a live stream's) have their
        consumers; until then the frames stay held and a later call releases
        them. They go out in one chunk, not through the queue, which holds
        fewer frames than a live stream's first second may bring.
        """
        if self._held is None or self.outlet is None or not self._consumed():
            return
        held, self._held = self._held, None  # released once: a second call finds None
        estimate = self.clock.estimate_s
        last = -float("inf")
        items: list[_Item] = []
        for dev_us, sample, info in held:
            last = max(last, estimate(dev_us))  # non-decreasing, across a reset too
            items.append((last, sample, info))
        self._push(items)

    def _push_queued(self) -> None:
        queue = self.queue
        if queue:
            self._push([queue.popleft() for _ in range(len(queue))])

    def _push(self, items: list[_Item]) -> None:
        # One push_chunk per outlet: pylsl's numpy path hands liblsl one
        # buffer (push_sample converts value by value, ~80 µs for 172
        # channels), with one time stamp per sample.
        if not items:
            return
        stamps = [it[0] for it in items]
        one = len(items) == 1  # the live case: a view, no copy
        try:
            rows = items[0][1][None] if one else np.stack([it[1] for it in items])
            self.outlet.push_chunk(rows, stamps)
            info_outlet = self.info_outlet
            first_info = items[0][2]
            if info_outlet is not None and first_info is not None:
                infos = (
                    first_info[None]
                    if one
                    # every item has its info row when the info outlet exists
                    else np.stack([i for _t, _s, i in items if i is not None])
                )
                info_outlet.push_chunk(infos, stamps)
        except Exception as exc:
            self.errors += len(items)
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        self.sent += len(items)

    async def run(self) -> None:
        while self._held is not None:  # the start: the held frames wait for their release
            await asyncio.sleep(_POLL_S)
            self._poll_held()
        queue = self.queue
        while True:
            await queue.wait()
            self._push_queued()

    async def drain(self) -> None:
        """Push what is held or queued; let connected consumers receive it (at most ``linger_s``).

        A live stream that ends before its rate was measured gets its outlets
        now, and its held frames wait up to ``consumer_wait_s`` for consumers.
        """
        if self._held:
            if self.outlet is None:
                self._measure_rate(final=True)
            while self._opened_at is not None and not self._consumed():
                await asyncio.sleep(_POLL_S)
            self._release_held()
        self._push_queued()
        outlets = [o for o in (self.outlet, self.info_outlet) if o is not None]
        with contextlib.suppress(Exception):
            if any(o.have_consumers() for o in outlets):
                await asyncio.sleep(self.linger_s)

    def close(self) -> None:
        self.outlet = None  # liblsl destroys an outlet with its last reference
        self.info_outlet = None
        # One user of the file fewer: it goes with the last (another sink or an
        # inlet in this process may not have made its first liblsl call yet).
        release_local_lsl_config(self._config_path)
        self._config_path = None

    def status(self) -> SinkStatus:
        note = f"last error: {self.last_error}" if self.errors else ""
        dropped = self.queue.dropped + self.held_dropped
        return SinkStatus(self.name, self.sent, dropped, self.errors, note)
