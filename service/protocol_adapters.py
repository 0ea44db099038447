"""Thin adapters between the server and its neighbours' APIs.

The server composes four packages written by different people. Everything it
needs from them goes through this module, so that a change of a neighbour's
signature is fixed in one place and the hot path never pays for a
compatibility check per frame (each adapter resolves what it needs once, at
start-up, and returns a plain callable).

* :func:`load_model_for_serving`: :func:`calibration.model_file.load_model`
  with its errors turned into :class:`service.config.ServeError`.
* :func:`read_replay`: the records of a replay log, through
  ``service.logfile.read_log`` when it exists, otherwise through the sans-IO
  :class:`protocol.replay_log.LogDecoder`; both report truncation.
* :func:`open_log_writer`: a replay-log writer with ``write(time_us, payload)``,
  ``flush()`` and ``close()`` (``service.logfile.LogWriter`` when present).
* :func:`make_frame_encoder`: ``encode(result) -> list[bytes]`` from
  :mod:`protocol.osc`'s encoder for the chosen OSC layout.
* :func:`decode_osc_event`: an OSC input datagram to a ``MarkerFrame`` or a
  ``CorruptFrame``, never raising on peer bytes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.config import ServeError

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
    from calibration.model_file import ModelFileError, load_model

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
    """Read every record of a replay log (``service.logfile.read_log``), tail recovered.

    Raises
    ------
    ServeError
        The file is missing or is not a facestream replay log.
    """
    from service.logfile import LogFileError, read_log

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
    """``service.logfile.LogWriter`` behind the recorder sink's write/flush/close."""

    __slots__ = ("_log", "write", "flush", "close")

    def __init__(self, log: Any) -> None:
        self._log = log
        self.write = log.append  # bound once: no attribute lookup per packet
        self.flush = log.flush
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
    from protocol.replay_log import LogHeader
    from service.logfile import LogFileError, LogWriter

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
        # The recorder sink flushes on its own timer; no flush check per packet.
        return _RecorderWriter(LogWriter(p, header, flush_interval_s=None))
    except LogFileError as exc:
        raise ServeError(f"--record: {exc}") from None


# --------------------------------------------------------------------------- OSC


def make_frame_encoder(
    model: Any, *, layout: str = "compact", prefix: str = "/face", bundles: bool = True
) -> Callable[[Any], list[bytes]]:
    """Build ``encode(result) -> list[bytes]`` for a :class:`service.pipeline.FrameResult`.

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
    """
    from protocol import osc

    return osc_encoder_for(osc, model, layout=layout, prefix=prefix, bundles=bundles)


_LAYOUTS = {"compact": "compact", "per-marker": "per_marker", "features": "features_only"}


class _FrameEncoder:
    """``encode(result) -> list[bytes]`` around :class:`protocol.osc.OscFrameEncoder`.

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
        self._offset_s = math.inf
        self._time = time.time

    def __call__(self, result: Any) -> list[bytes]:
        now = self._time()
        dev_s = result.device_time_us * 1e-6
        seen = now - dev_s
        offset = self._offset_s + 1e-5
        if seen < offset or seen - offset > 0.5:
            offset = seen
        self._offset_s = offset
        capture = dev_s + offset
        if capture > now:
            capture = now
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
        )
        return datagrams


def osc_encoder_for(
    osc: Any, model: Any, *, layout: str, prefix: str, bundles: bool
) -> Callable[[Any], list[bytes]]:
    """The frame encoder for one of the CLI's layout names (see :func:`make_frame_encoder`)."""
    from protocol.errors import LocalProtocolError
    from protocol.features import FeatureExtractor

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
        out_layout = factory(prefix=prefix, bundle=bundles, features=features is not None)
        encoder = osc.OscFrameEncoder(out_layout, model.layout.names, n_regions=model.k)
    except LocalProtocolError as exc:
        raise ServeError(f"OSC layout {layout!r}: {exc}") from None
    return _FrameEncoder(encoder, features, has_head=bool(model.head_marker_ids))


def decode_osc_event(datagram: bytes, receive_time_us: int) -> Any:
    """Decode one OSC input datagram; a ``CorruptFrame`` on bad bytes (never raises).

    ``receive_time_us`` stands in for the capture time of a bare message
    (one without a bundle timetag).
    """
    from protocol.errors import CorruptReason, RemoteProtocolError
    from protocol.osc import decode_osc_input
    from protocol.stream import CorruptFrame

    try:
        return decode_osc_input(datagram, receive_time_us=receive_time_us)
    except RemoteProtocolError as exc:
        return CorruptFrame(getattr(exc, "reason", CorruptReason.FORMAT), len(datagram), str(exc))
