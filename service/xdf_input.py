"""XDF in: a motion-capture stream of a LabRecorder session, as layout markers.

``facestream stream-log recording.xdf --stream NAME`` turns a session
recorded in LabRecorder into a replay log. This module reads the file with
``pyxdf.load_xdf`` (clock offsets applied and time stamps dejittered, as
pyxdf does by default for regular streams) and takes one stream apart:

* **Markers from channels.** Each channel names its marker: the ``marker``
  field of the XDF MoCap conventions, else the label without an axis suffix
  (``LIP_UC_x``, ``LIP_UC.X``, ``LIP_UC X``); its axis is the channel
  ``type`` (``PositionX|Y|Z``), else that suffix. Channels that are not
  positions (``frame_flags``, confidences) are left out. The marker names
  are matched to the layout by the loader's label matching
  (:func:`facestream.calibration.recording_labels.match_labels`: a label
  map, the exact name, without a ``Subject:`` prefix, case-insensitively).
* **Units** from the channel ``unit`` (millimeters, centimeters, meters;
  millimeters when absent) are converted to millimeters.
* **Annotations** are the samples of the file's ``Markers`` streams (every
  stream of that type, or the one ``markers_stream`` names), their times on
  the mocap stream's clock: seconds from its first sample.

A stream, a marker or an axis that cannot be found is a :class:`XdfInputError`
naming the file and what it has.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.layout import Layout
from facestream.calibration.marker_units import unit_warning
from facestream.calibration.recording_labels import match_labels
from numpy.typing import NDArray

__all__ = ["XdfInputError", "XdfMocap", "read_xdf_mocap"]

_AXIS_SUFFIX = re.compile(r"^(.*?)[\s_.:-]?([xyzXYZ])$")
_UNITS_MM = {
    "millimeters": 1.0,
    "millimeter": 1.0,
    "mm": 1.0,
    "centimeters": 10.0,
    "centimeter": 10.0,
    "cm": 10.0,
    "meters": 1000.0,
    "meter": 1000.0,
    "m": 1000.0,
}


class XdfInputError(ValueError):
    """An XDF file, or a stream in it, cannot be turned into markers (names the file)."""


@dataclass
class XdfMocap:
    """One mocap stream of an XDF file, in layout order.

    Attributes
    ----------
    name : str
        The stream's name.
    path : Path
    rate_hz : float
        Its nominal rate, Hz.
    positions_mm : ndarray, shape (n_frames, n_markers, 3)
        Layout order, mm; NaN for layout markers the stream lacks and for
        non-finite samples.
    time_stamps_s : ndarray, shape (n_frames,)
        The samples' time stamps, s (LSL clock of the recording).
    matched : tuple of (str, str)
        ``(layout name, stream marker)`` pairs.
    missing : tuple of str
        Layout names the stream lacks.
    annotations : list of (float, str)
        ``(seconds, text)`` of the Markers streams, in time order, on the
        frames' timeline: the index of the frame stamped nearest the marker
        (within half a period, the later one at a tie), divided by the rate
        (frame i is written at i / rate), so that a gap in the stream leaves
        each annotation on its frames.
    unit_note : str
        Non-empty when channels without a unit were taken as metres (their
        span as mm was less than a face's).
    """

    name: str
    path: Path
    rate_hz: float
    positions_mm: NDArray[np.float64]
    time_stamps_s: NDArray[np.float64]
    matched: tuple[tuple[str, str], ...]
    missing: tuple[str, ...]
    annotations: list[tuple[float, str]] = field(default_factory=list)
    unit_note: str = ""


def _first(d: Any, key: str, default: str = "") -> str:
    """pyxdf's XML dicts hold every value in a list; the first text, or ``default``."""
    if not isinstance(d, Mapping):
        return default
    v = d.get(key)
    if isinstance(v, list) and v:
        v = v[0]
    return v if isinstance(v, str) else default


def _channels(info: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    desc = info.get("desc")
    if not isinstance(desc, list) or not desc or not isinstance(desc[0], Mapping):
        return []
    chans = desc[0].get("channels")
    if not isinstance(chans, list) or not chans or not isinstance(chans[0], Mapping):
        return []
    out = chans[0].get("channel")
    return [c for c in out if isinstance(c, Mapping)] if isinstance(out, list) else []


def _marker_axes(
    channels: list[Mapping[str, Any]], src: str
) -> dict[str, dict[int, tuple[int, float]]]:
    """marker -> axis (0, 1, 2) -> (channel index, mm per unit), stream order."""
    markers: dict[str, dict[int, tuple[int, float]]] = {}
    for i, ch in enumerate(channels):
        label = _first(ch, "label")
        kind = _first(ch, "type")
        marker = _first(ch, "marker")
        axis: int | None = None
        if kind in ("PositionX", "PositionY", "PositionZ"):
            axis = "XYZ".index(kind[-1])
        m = _AXIS_SUFFIX.match(label)
        if m is not None and (axis is None or not kind):
            axis = "xyz".index(m.group(2).lower())
        if axis is None or (kind and not kind.startswith("Position")):
            continue  # not a position channel (frame_flags, confidence)
        if not marker:
            marker = m.group(1) if m is not None and m.group(1) else label
        unit = _first(ch, "unit", "millimeters").strip().lower()
        if unit not in _UNITS_MM:
            raise XdfInputError(
                f"{src}: channel {label!r} has unit {unit!r}; expected millimeters, "
                "centimeters or meters"
            )
        axes = markers.setdefault(marker, {})
        if axis in axes:
            raise XdfInputError(f"{src}: marker {marker!r} has two {'xyz'[axis]} channels")
        axes[axis] = (i, _UNITS_MM[unit])
    incomplete = [m for m, axes in markers.items() if len(axes) != 3]
    if incomplete:
        raise XdfInputError(
            f"{src}: marker(s) {', '.join(incomplete[:8])} lack an x, y or z channel"
        )
    return markers


def read_xdf_mocap(
    path: str | Path,
    stream: str | None,
    layout: Layout,
    *,
    label_map: Mapping[str, str] | None = None,
    markers_stream: str | None = None,
) -> XdfMocap:
    """Read one mocap stream of an XDF file into layout order.

    Parameters
    ----------
    path : str or Path
        The ``.xdf`` file.
    stream : str or None
        The stream's name; None takes the file's only stream of type MoCap.
    layout : Layout
        The marker layout the stream's markers are matched to.
    label_map : mapping, optional
        Stream marker name -> layout name, tried first.
    markers_stream : str, optional
        The annotations' stream name (default: every stream of type Markers).

    Raises
    ------
    XdfInputError
        The file cannot be read, the stream is missing or ambiguous, or its
        channels are not positions of layout markers.
    """
    import pyxdf  # optional: only XDF input needs it

    p = Path(path)
    try:
        # Dejittering fits a line per segment; by default a segment ends only
        # at a gap over 1 s (or 500 samples), so a shorter drop bends the
        # stamps on both sides. A gap over 50 ms starts a new segment here.
        streams, _header = pyxdf.load_xdf(
            str(p), jitter_break_threshold_seconds=0.05, jitter_break_threshold_samples=2
        )
    except Exception as exc:  # pyxdf raises many kinds for a damaged file
        raise XdfInputError(f"{p}: not a readable XDF file ({type(exc).__name__}: {exc})") from None
    by_name = {_first(s["info"], "name"): s for s in streams}
    summary = (
        ", ".join(f"{n!r} ({_first(s['info'], 'type')})" for n, s in by_name.items()) or "none"
    )
    if stream is None:
        mocap = [s for s in streams if _first(s["info"], "type").lower() == "mocap"]
        if len(mocap) != 1:
            raise XdfInputError(
                f"{p}: {len(mocap)} MoCap streams; name one with --stream (streams: {summary})"
            )
        chosen = mocap[0]
    elif stream in by_name:
        chosen = by_name[stream]
    else:
        raise XdfInputError(f"{p}: no stream {stream!r} (streams: {summary})")
    info = chosen["info"]
    name = _first(info, "name")
    src = f"{p}: stream {name!r}"
    if _first(info, "channel_format") == "string":
        raise XdfInputError(f"{src} holds strings, not positions")
    rate = float(_first(info, "nominal_srate", "0") or 0)
    if not math.isfinite(rate) or rate <= 0:
        raise XdfInputError(f"{src} has no regular rate (nominal_srate {rate})")
    markers = _marker_axes(_channels(info), src)
    if not markers:
        raise XdfInputError(f"{src}: no position channels (label/marker/type PositionX|Y|Z)")
    match = match_labels(list(markers), layout, label_map, source=src)
    if not match.matched:
        raise XdfInputError(
            f"{src}: none of its markers ({', '.join(list(markers)[:8])}) is in layout "
            f"{layout.name!r}; give --label-map"
        )
    data = np.asarray(chosen["time_series"], dtype=np.float64)
    stamps = np.asarray(chosen["time_stamps"], dtype=np.float64)
    n_frames = int(stamps.shape[0])
    if data.ndim != 2 or data.shape[0] != n_frames:
        raise XdfInputError(f"{src}: samples of shape {data.shape} for {n_frames} time stamps")
    n_described = len(_channels(info))
    if n_described != data.shape[1]:
        raise XdfInputError(
            f"{src}: {n_described} channel descriptions for {data.shape[1]} channels of samples"
        )
    positions = np.full((n_frames, layout.n_markers, 3), np.nan)
    for layout_name, marker in match.matched:
        col = layout.index_of_name(layout_name)
        for axis, (ch, scale) in markers[marker].items():
            positions[:, col, axis] = data[:, ch] * scale
    positions[~np.isfinite(positions)] = np.nan
    unit_note = _check_units(positions, _channels(info), src)
    if unit_note:
        positions *= 1000.0
    # The replay log writes frame i at i / rate (the frames back to back):
    # an annotation goes on that timeline at the frame nearest it (the later
    # one at a tie), so a gap in the stream does not move it off its frames.
    annotations: list[tuple[float, str]] = []
    for s in streams:
        sname = _first(s["info"], "name")
        is_markers = _first(s["info"], "type").lower() == "markers"
        if (markers_stream is None and is_markers) or sname == markers_stream:
            for ts, sample in zip(s["time_stamps"], s["time_series"], strict=False):
                # Half a period of tolerance: a marker sent with a frame's
                # capture time lands on that frame despite the clock's rounding.
                frame = int(np.searchsorted(stamps, float(ts) - 0.5 / rate, side="left"))
                text = " ".join(str(v) for v in sample).replace("\x00", "")
                annotations.append((frame / rate, text))
    if markers_stream is not None and markers_stream not in by_name:
        raise XdfInputError(f"{p}: no Markers stream {markers_stream!r} (streams: {summary})")
    annotations.sort(key=lambda a: a[0])
    return XdfMocap(name, p, rate, positions, stamps, match.matched, match.missing, annotations,
                    unit_note)


def _check_units(
    positions_mm: NDArray[np.float64], channels: list[Mapping[str, Any]], src: str
) -> str:
    """"" if the first complete frame spans a face in mm; a note if it was metres unlabelled.

    Channels without a unit are read as mm (LSL's convention for MoCap
    streams). When their first frame spans less than a face could in mm, they
    were metres: the note says so and the caller scales them. A declared unit
    that gives an impossible span is the file contradicting itself: an error.
    """
    for frame in positions_mm:
        warning = unit_warning(frame)
        if not warning and np.isfinite(frame).all(axis=1).sum() < 3:
            continue  # too few markers in this frame to tell
        if not warning:
            return ""
        declared = any(_first(ch, "unit", "").strip() for ch in channels)
        if not declared and unit_warning(frame * 1000.0) == "":
            return ("its channels carry no unit and read as mm its markers span less than a "
                    "face could: they were taken as metres")
        raise XdfInputError(f"{src}: {warning}")
    return ""
