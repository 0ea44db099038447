"""Thin adapters between the server and its neighbours' APIs.

The server composes four packages written by different people. Everything it
needs from them goes through this module, so that a change of a neighbour's
signature is fixed in one place and the hot path never pays for a
compatibility check per frame (each adapter resolves what it needs once, at
start-up, and returns a plain callable).

* :func:`load_model_for_serving`: :func:`facestream.calibration.model_file.load_model`
  with its errors turned into :class:`facestream.service.config.ServeError`.
* :func:`read_replay`: the records of a replay log, through
  ``facestream.service.logfile.read_log`` when it exists, otherwise through the sans-IO
  :class:`facestream.protocol.replay_log.LogDecoder`; both report truncation.
* :func:`open_log_writer`: a replay-log writer with ``write(time_us, payload)``,
  ``flush()`` and ``close()`` (``facestream.service.logfile.LogWriter`` when present).
* :func:`make_frame_encoder`: ``encode(result) -> list[bytes]`` from
  :mod:`facestream.protocol.osc`'s encoder for the chosen OSC layout.
* :func:`decode_osc_event`: an OSC input datagram to a ``MarkerFrame`` or a
  ``CorruptFrame``, never raising on peer bytes.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from facestream.service.config import ServeError

__all__ = [
    "Replay",
    "decode_osc_event",
    "load_model_for_serving",
    "make_frame_encoder",
    "open_log_writer",
    "read_replay",
]


def load_model_for_serving(path: str | Path) -> Any:
    """Load a model file, with a clear :class:`ServeError` on any problem."""
    from facestream.calibration.model_file import ModelFileError, load_model

    p = Path(path)
    if not p.is_file():
        raise ServeError(f"model file {p} not found")
    try:
        return load_model(p)
    except ModelFileError as exc:
        raise ServeError(f"cannot load model: {exc}") from None
    except (OSError, ValueError, KeyError) as exc:
        raise ServeError(f"cannot load model {p}: {type(exc).__name__}: {exc}") from None


# ------------------------------------------------------------------- replay logs


@dataclass
class Replay:
    """A replay log read into memory.

    Attributes
    ----------
    kind : str
        Framing of the payloads: ``serial``, ``udp`` or ``osc``.
    records : list of (int, bytes)
        ``(receive_time_us, payload)`` in file order.
    header : LogHeader
        The log's metadata.
    notes : list of str
        Truncation and corruption reports for the operator.
    """

    kind: str
    records: list[tuple[int, bytes]]
    header: Any
    notes: list[str] = field(default_factory=list)


def read_replay(path: str | Path) -> Replay:
    """Read every record of a replay log (``facestream.service.logfile.read_log``), tail recovered.

    Raises
    ------
    ServeError
        The file is missing or is not a facestream replay log.
    """
    from facestream.service.logfile import LogFileError, read_log

    p = Path(path)
    if not p.is_file():
        raise ServeError(f"replay log {p} not found")
    try:
        result = read_log(p)
    except LogFileError as exc:
        raise ServeError(f"cannot replay {p}: {exc}") from None
    records = [(r.receive_time_us, r.payload) for r in result.records]
    notes = list(result.errors)
    if result.truncated and not notes:
        notes.append(f"{p}: last record cut short; replaying the {len(records)} complete records")
    return Replay(result.header.framing, records, result.header, notes)


class _RecorderWriter:
    """``facestream.service.logfile.LogWriter`` behind the recorder sink's write/flush/close."""

    __slots__ = ("_log", "write", "flush", "sync", "close")

    def __init__(self, log: Any) -> None:
        self._log = log
        self.write = log.append  # bound once: no attribute lookup per packet
        self.flush = log.flush
        self.sync = log.sync
        self.close = log.close


def open_log_writer(path: str | Path, *, model: Any, source: str, kind: str) -> Any:
    """Create a replay log for recording and return its writer.

    The writer's clock: ``receive_time_us`` counts from the server start, and
    the header's ``start_unix_ns`` is the wall clock at that moment. An
    existing file is never overwritten.

    Returns
    -------
    object
        With ``write(receive_time_us, payload)``, ``flush()``, ``close()``.
    """
    from facestream.protocol.replay_log import LogHeader
    from facestream.service.logfile import LogFileError, LogWriter

    p = Path(path)
    layout = model.layout
    header = LogHeader(
        layout_name=layout.name,
        rate_hz=float(model.rate_hz),
        source=source,
        framing=kind,
        start_unix_ns=time.time_ns(),
        model_id=str(getattr(model, "model_id", "")) or None,
        layout_csv=layout.to_csv_text(),
        extra={"recorder": "facestream serve"},
    )
    try:
        # The recorder sink syncs on its own timer, off the loop; no check per packet.
        return _RecorderWriter(LogWriter(p, header, flush_interval_s=None))
    except LogFileError as exc:
        raise ServeError(f"--record: {exc}") from None


# --------------------------------------------------------------------------- OSC


def make_frame_encoder(
    model: Any,
    *,
    layout: str = "compact",
    prefix: str = "/face",
    bundles: bool = True,
    regions: bool = False,
) -> Callable[[Any], list[bytes]]:
    """Build ``encode(result) -> list[bytes]`` for a FrameResult.

    Parameters
    ----------
    model : RegionModelFile
        Supplies the marker names and the region drivers.
    layout : {"compact", "per-marker", "features"}
        The OSC output layout.
    prefix : str
        Address prefix.
    bundles : bool
        One bundle per frame, or bare messages.
    regions : bool
        Also send ``/face/regions`` with the k driver displacements (mm).
    """
    from facestream.protocol import osc

    return osc_encoder_for(
        osc, model, layout=layout, prefix=prefix, bundles=bundles, regions=regions
    )


_LAYOUTS = {"compact": "compact", "per-marker": "per_marker", "features": "features_only"}


class _FrameEncoder:
    """``encode(result) -> list[bytes]`` around :class:`facestream.protocol.osc.OscFrameEncoder`.

    Timetags. The bundle's timetag must be the frame's capture time and never
    in the future. The device clock has its own epoch, so the capture time is
    ``device_time + offset`` where ``offset`` tracks the smallest observed
    ``receive_unix - device_time`` (the least-delayed packet), slewing up by
    at most 10 µs per frame so that a slow device clock cannot drag timetags
    ever further into the past, re-based when the device clock jumps (a
    reset). The result is clamped to the current time.
    """

    def __init__(self, encoder: Any, features: Any, *, has_head: bool) -> None:
        self._encoder = encoder
        self._features = features
        self._features_out = np.empty(4)
        self._has_head = has_head
        self._regions = bool(getattr(getattr(encoder, "layout", None), "regions", False))
        self._offset_s = math.inf
        self._time = time.time
        self._batch_parts = self._batch_templates(encoder)

    def _capture_time(self, device_time_us: int, now: float) -> float:
        dev_s = device_time_us * 1e-6
        seen = now - dev_s
        offset = self._offset_s + 1e-5
        if seen < offset or seen - offset > 0.5:
            offset = seen
        self._offset_s = offset
        capture = dev_s + offset
        return now if capture > now else capture

    def __call__(self, result: Any) -> list[bytes]:
        capture = self._capture_time(result.device_time_us, self._time())
        features = None
        if self._features is not None:
            features = self._features.compute(result.positions_mm, out=self._features_out)
        head = result.head_pose if (self._has_head and result.flags & 4) else None
        datagrams: list[bytes] = self._encoder.encode(
            result.frame_number,
            result.positions_mm,
            timetag=capture,
            flags=result.flags & 1,
            features_mm=features,
            head_pose=head,
            regions_mm=result.disp_selected_mm if self._regions else None,
        )
        return datagrams

    # ------------------------------------------------------------------ batches
    def _batch_templates(self, encoder: Any) -> tuple[bytes, bytes, bytes, bytes, bytes] | None:
        """Prebuilt message heads for :meth:`encode_batch`, or None where it cannot be used.

        Batch encoding covers the common case only: one bundle per frame with
        ``/frame``, compact ``/markers`` and optionally ``/features`` and
        ``/head``, all in one datagram. Any other layout is encoded frame by
        frame with :class:`facestream.protocol.osc.OscFrameEncoder`. A test checks that
        both give the same datagrams.
        """
        from facestream.protocol.osc import osc_string

        lay = getattr(encoder, "layout", None)
        n = getattr(encoder, "n_markers", None)
        if lay is None or n is None:
            return None
        if not (lay.bundle and lay.frame and lay.markers == "compact") or lay.regions:
            return None
        p = lay.prefix
        u32 = struct.Struct(">I").pack

        def head(address: str, tags: str, payload_bytes: int) -> bytes:
            h = osc_string(address) + osc_string(tags)
            return u32(len(h) + payload_bytes) + h

        frame = head(p + "/frame", ",ii", 8)
        markers = head(p + "/markers", "," + "f" * (3 * n), 12 * n)
        features = head(p + "/features", ",ffff", 16) if lay.features else b""
        pose = head(p + "/head", ",fffffff", 28) if lay.head else b""
        size = 16 + len(frame) + 8 + len(markers) + 12 * n + len(features) + 16 + len(pose) + 28
        if size > lay.max_datagram_bytes:
            return None
        return frame, markers, features, pose, b"#bundle\x00"

    @property
    def batch_capable(self) -> bool:
        return self._batch_parts is not None

    def encode_batch(self, batch: Any) -> list[list[bytes]]:
        """Datagrams of every frame of a :class:`facestream.service.pipeline.BatchResult`.

        The float payloads of the whole batch are converted to big-endian f32
        in one call each, then every frame's bundle is joined from prebuilt
        pieces: no per-frame numpy conversion, no per-message packing.
        """
        from facestream.protocol.osc import unix_to_ntp

        parts = self._batch_parts
        assert parts is not None
        frame_head, markers_head, features_head, head_head, tag = parts
        count = batch.count
        positions = batch.positions_mm[:count]
        pos_be = positions.astype(">f4")
        feats_be = None
        if features_head and self._features is not None:
            feats_be = self._features.compute_many(positions).astype(">f4")
        send_head = bool(head_head) and self._has_head
        head_be = batch.head_pose[:count].astype(">f4") if send_head else None
        flags = batch.flags[:count].tolist()
        frame_numbers = batch.frame_numbers
        device_times = batch.device_times_us
        pack_u64 = _U64.pack
        pack_frame = _FRAME.pack
        capture_time = self._capture_time
        now = self._time()
        out: list[list[bytes]] = []
        for i in range(count):
            ntp = unix_to_ntp(capture_time(device_times[i], now))
            f = flags[i]
            pieces = [
                tag,
                pack_u64(ntp),
                frame_head,
                pack_frame(frame_numbers[i], f & 1),
                markers_head,
                pos_be[i].tobytes(),
            ]
            if feats_be is not None:
                pieces.append(features_head)
                pieces.append(feats_be[i].tobytes())
            if head_be is not None and f & 4:
                pieces.append(head_head)
                pieces.append(head_be[i].tobytes())
            out.append([b"".join(pieces)])
        return out


_U64 = struct.Struct(">Q")
_FRAME = struct.Struct(">Ii")


def osc_encoder_for(
    osc: Any, model: Any, *, layout: str, prefix: str, bundles: bool, regions: bool = False
) -> Callable[[Any], list[bytes]]:
    """The frame encoder for one of the CLI's layout names (see :func:`make_frame_encoder`)."""
    from facestream.protocol.errors import LocalProtocolError
    from facestream.protocol.features import FeatureExtractor

    try:
        factory = getattr(osc.OscOutputLayout, _LAYOUTS[layout])
    except KeyError:
        raise ServeError(f"unknown OSC layout {layout!r} (compact, per-marker, features)") from None
    try:
        features: Any = FeatureExtractor(model.layout.names, model.rest_positions_mm)
    except LocalProtocolError:
        if layout == "features":
            raise
        features = None  # a layout without the lip/jaw markers: no /face/features
    try:
        out_layout = factory(
            prefix=prefix, bundle=bundles, features=features is not None, regions=regions
        )
        encoder = osc.OscFrameEncoder(out_layout, model.layout.names, n_regions=model.k)
    except LocalProtocolError as exc:
        raise ServeError(f"OSC layout {layout!r}: {exc}") from None
    return _FrameEncoder(encoder, features, has_head=bool(model.head_marker_ids))


def decode_osc_event(datagram: bytes, receive_time_us: int) -> Any:
    """Decode one OSC input datagram; a ``CorruptFrame`` on bad bytes (never raises).

    ``receive_time_us`` stands in for the capture time of a bare message
    (one without a bundle timetag).
    """
    from facestream.protocol.errors import CorruptReason, RemoteProtocolError
    from facestream.protocol.osc import decode_osc_input
    from facestream.protocol.stream import CorruptFrame

    try:
        return decode_osc_input(datagram, receive_time_us=receive_time_us)
    except RemoteProtocolError as exc:
        return CorruptFrame(getattr(exc, "reason", CorruptReason.FORMAT), len(datagram), str(exc))
