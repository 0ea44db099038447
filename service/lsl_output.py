"""LSL output (``serve --lsl``): the markers as an XDF MoCap stream, and a frame-info stream.

What LabRecorder users and XDF readers (pyxdf, MoBILAB, EEGLAB's importer)
expect, after the XDF MoCap meta-data conventions:

* **``NAME``**, type ``MoCap``, at the model's rate, float32: for each
  marker in layout order three channels with ``label`` (``NAME_x``),
  ``marker`` (``NAME``), ``type`` ``PositionX|PositionY|PositionZ`` and
  ``unit`` ``millimeters``, then one ``frame_flags`` channel (type
  ``Flags``: measured / filled / held and the head-pose state, the bits of
  ``docs/protocol.md`` section 3.1; exact in float32). The description also
  holds ``model_id``, ``layout`` and ``setup/markers``: one ``marker`` per
  layout marker with its ``label``, ``id`` and whether the model selected it.
* **``NAME-frames``**, type ``FrameInfo``, irregular rate, float64 (exact
  for every integer below 2**53): ``frame_number``, ``device_time_us``,
  ``frame_flags``, the head pose (``head_x|y|z`` mm, ``head_qw|qx|qy|qz``,
  valid where the flags say so), the four features of
  ``docs/protocol.md`` section 3.3 (when the layout has their markers) and
  one ``unobserved_NAME`` channel (0 or 1) per selected marker: which
  markers of a filled or held frame were not measured. Each of its samples
  carries the time stamp of the MoCap sample of the same frame.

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

End of stream. :meth:`LslSink.drain` pushes what the queue still holds and,
when consumers are connected, waits a short, bounded linger so that liblsl
sends the last samples before :meth:`LslSink.close` destroys the outlets.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tempfile
import time
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np
from facestream.calibration.model_file import RegionModelFile
from facestream.protocol.clock import DriftClock
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.features import FEATURE_NAMES, FeatureExtractor
from facestream.service.queues import DropOldestQueue
from facestream.service.results import BatchResult
from facestream.service.status import SinkStatus
from numpy.typing import NDArray

__all__ = ["INFO_CHANNELS", "LOCAL_LSL_CONFIG", "LslSink", "use_local_lsl_config"]

INFO_CHANNELS = (
    "frame_number",
    "device_time_us",
    "frame_flags",
    "head_x",
    "head_y",
    "head_z",
    "head_qw",
    "head_qx",
    "head_qy",
    "head_qz",
)
"""The frame-info stream's first channels; the features and the per-marker flags follow."""

_AXIS_TYPES = {"x": "PositionX", "y": "PositionY", "z": "PositionZ"}
_Item = tuple[float, NDArray[np.float32], NDArray[np.float64] | None]


def _marker_of(label: str) -> tuple[str, str]:
    """``("FH_R", "PositionX")`` for ``"FH_R_x"``; a label without an axis keeps its name."""
    name, _, axis = label.rpartition("_")
    kind = _AXIS_TYPES.get(axis.lower())
    return (name, kind) if name and kind else (label, "Position")


class LslSink:
    """Publish the markers as an XDF MoCap stream and the frame state as a frame-info stream.

    Parameters
    ----------
    labels : sequence of str
        Channel labels, ``NAME_x, NAME_y, NAME_z`` per marker, layout order.
    rate_hz : float
        Nominal rate of the MoCap stream, Hz.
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
    """

    def __init__(
        self,
        labels: Sequence[str],
        rate_hz: float,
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
    ) -> None:
        self._config_path: str | None = None
        if allow_remote:
            self.config_note = "lab LSL config"
        else:
            self.config_note, self._config_path = use_local_lsl_config()
        import pylsl  # optional: only a server with --lsl needs liblsl

        self._pylsl: ModuleType = pylsl
        self._local_clock = pylsl.local_clock
        self.name = f"lsl {name}"
        self.stream_name = name
        self.linger_s = float(linger_s)
        labels = list(labels)
        self.n_channels = len(labels) + 1
        info = pylsl.StreamInfo(
            name,
            "MoCap",
            self.n_channels,
            float(rate_hz),
            pylsl.cf_float32,
            f"facestream-{model_id}",
        )
        self._describe_mocap(info, labels, model_id, layout_name, marker_ids, selected_markers)
        self.outlet = pylsl.StreamOutlet(info)
        self.features = features
        self.selected_markers = tuple(selected_markers)
        self.info_channels: tuple[str, ...] = (
            INFO_CHANNELS
            + (FEATURE_NAMES if features is not None else ())
            + tuple(f"unobserved_{m}" for m in self.selected_markers)
        )
        self.info_outlet: Any = None
        if frame_info:
            finfo = pylsl.StreamInfo(
                f"{name}-frames",
                "FrameInfo",
                len(self.info_channels),
                pylsl.IRREGULAR_RATE,
                pylsl.cf_double64,
                f"facestream-{model_id}-frames",
            )
            self._describe_info(finfo, model_id, name)
            self.info_outlet = pylsl.StreamOutlet(finfo)
        self.clock = DriftClock()
        self.queue: DropOldestQueue[_Item] = DropOldestQueue(queue_size)
        self.settle_us = round(settle_s * 1e6)
        # (device time, sample, info) held while the estimate settles; None after.
        self._held: list[tuple[int, NDArray[np.float32], NDArray[np.float64] | None]] | None = (
            [] if self.settle_us > 0 else None
        )
        self.sent = 0
        self.errors = 0
        self.last_error = ""

    @classmethod
    def for_model(
        cls, model: RegionModelFile, labels: Sequence[str], rate_hz: float, **kwargs: Any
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
        }
        return cls(labels, rate_hz, **(described | kwargs))

    def _describe_mocap(
        self,
        info: Any,
        labels: list[str],
        model_id: str,
        layout_name: str,
        marker_ids: Sequence[int],
        selected: Sequence[str],
    ) -> None:
        desc = info.desc()
        channels = desc.append_child("channels")
        markers: list[str] = []
        for label in labels:
            marker, kind = _marker_of(label)
            if not markers or markers[-1] != marker:
                markers.append(marker)
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("marker", marker)
            ch.append_child_value("type", kind)
            ch.append_child_value("unit", "millimeters")
        ch = channels.append_child("channel")
        ch.append_child_value("label", "frame_flags")
        ch.append_child_value("type", "Flags")
        ch.append_child_value("unit", "bits (docs/protocol.md 3.1)")
        desc.append_child_value("model_id", model_id)
        desc.append_child_value("layout", layout_name)
        desc.append_child_value("coordinates", "head (x left, y up, z forward), millimeters")
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "facestream")
        acq.append_child_value("model", "facestream serve")
        setup = desc.append_child("setup")
        setup.append_child_value("name", layout_name)
        m_el = setup.append_child("markers")
        chosen = set(selected)
        ids = list(marker_ids)
        for i, marker in enumerate(markers):
            el = m_el.append_child("marker")
            el.append_child_value("label", marker)
            if i < len(ids):
                el.append_child_value("id", str(ids[i]))
            el.append_child_value("selected", "true" if marker in chosen else "false")
        sel = desc.append_child("selected_markers")
        for marker in selected:
            sel.append_child_value("marker", marker)

    def _describe_info(self, info: Any, model_id: str, mocap_name: str) -> None:
        desc = info.desc()
        desc.append_child_value("model_id", model_id)
        desc.append_child_value("mocap_stream", mocap_name)
        units = {
            "frame_number": "count",
            "device_time_us": "microseconds",
            "frame_flags": "bits (docs/protocol.md 3.1)",
        }
        channels = desc.append_child("channels")
        for label in self.info_channels:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            if label.startswith("head_q"):
                unit = "normalized"
            elif label.startswith("unobserved_"):
                unit = "boolean"
            else:
                unit = units.get(label, "millimeters")
            ch.append_child_value("unit", unit)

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
        n = batch.count
        times = self.lsl_times_s(batch, receive_ns)
        flags = batch.wire_flags()
        samples = np.empty((n, self.n_channels), dtype=np.float32)
        samples[:, :-1] = batch.positions_mm[:n].reshape(n, -1)
        samples[:, -1] = flags
        info: NDArray[np.float64] | None = None
        if self.info_outlet is not None:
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
            # A device that sends a few frames and pauses is not held up for longer.
            with contextlib.suppress(RuntimeError):  # no loop: a test driving the sink
                asyncio.get_running_loop().call_later(self.settle_us * 1e-6, self._release_held)
        for i, dev_us in enumerate(batch.device_times_us[:n].tolist()):
            held.append((dev_us, samples[i], None if info is None else info[i]))
        span_us = held[-1][0] - held[0][0]
        if not 0 <= span_us < self.settle_us or len(held) >= self.queue.maxlen:
            self._release_held()

    def _release_held(self) -> None:
        """Stamp the held frames with the estimate that has seen them all, and queue them."""
        held, self._held = self._held, None  # released once: a second call finds None
        estimate = self.clock.estimate_s
        last = -float("inf")
        put = self.queue.put
        for dev_us, sample, info in held or ():
            last = max(last, estimate(dev_us))  # non-decreasing, across a reset too
            put((last, sample, info))

    def _push_queued(self) -> None:
        # One push_chunk per outlet for everything queued: pylsl's numpy path
        # hands liblsl one buffer (push_sample converts value by value, ~80 µs
        # for 172 channels), with one time stamp per sample.
        queue = self.queue
        if not queue:
            return
        items = [queue.popleft() for _ in range(len(queue))]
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
        queue = self.queue
        while True:
            await queue.wait()
            self._push_queued()

    async def drain(self) -> None:
        """Push what is queued; let connected consumers receive it (at most ``linger_s``)."""
        if self._held:
            self._release_held()
        self._push_queued()
        outlets = [o for o in (self.outlet, self.info_outlet) if o is not None]
        with contextlib.suppress(Exception):
            if any(o.have_consumers() for o in outlets):
                await asyncio.sleep(self.linger_s)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            del self.outlet
        self.info_outlet = None
        if self._config_path is not None:
            # liblsl read the file at its first use; it is not needed again.
            with contextlib.suppress(OSError):
                os.unlink(self._config_path)
            if os.environ.get("LSLAPICFG") == self._config_path:
                del os.environ["LSLAPICFG"]
            self._config_path = None

    def status(self) -> SinkStatus:
        note = f"last error: {self.last_error}" if self.errors else ""
        return SinkStatus(self.name, self.sent, self.queue.dropped, self.errors, note)


LOCAL_LSL_CONFIG = """\
; written by facestream serve (no --allow-remote): keep LSL on this machine
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
ListenAddress = 127.0.0.1
; liblsl reads KnownPeers from [lab]; under [multicast] it was ignored, and a
; liblsl 1.17 resolver (LabRecorder's) then found only a process's newest outlet
[lab]
KnownPeers = {127.0.0.1}
"""


def use_local_lsl_config() -> tuple[str, str | None]:
    """Point liblsl at a configuration that keeps the stream on this machine.

    liblsl reads its configuration once, from the file named by the
    ``LSLAPICFG`` environment variable (or ``lsl_api.cfg`` files), at its
    first use in the process. Without ``--allow-remote`` facestream writes
    :data:`LOCAL_LSL_CONFIG` to a private file and names it there: stream
    discovery is answered on 127.0.0.1 only (``ResolveScope = machine``,
    ``ListenAddress``), IPv6 is off, and the only known peer is this machine.
    liblsl 1.18 still binds its data ports (TCP and UDP, 16572 and up) on all
    interfaces (docs/service.md says so and how to firewall them). A
    ``LSLAPICFG`` the operator set is kept.

    Returns
    -------
    note : str
        What was done, for the status line.
    path : str or None
        The file written (the sink removes it when it closes), or None.
    """
    if os.environ.get("LSLAPICFG"):
        return f"LSLAPICFG={os.environ['LSLAPICFG']} (kept)", None
    fd, path = tempfile.mkstemp(prefix="facestream-lsl-", suffix=".cfg")
    with os.fdopen(fd, "w") as f:
        f.write(LOCAL_LSL_CONFIG)
    os.environ["LSLAPICFG"] = path
    return f"local-only LSL config {path}", path
