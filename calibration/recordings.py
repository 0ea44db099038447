"""Loading real recordings: from a vendor's marker file to layout-ordered head coordinates.

A sentence is one file (C3D or TRC). ``load_recording`` turns it into a
``Recording`` whose ``positions_mm`` is ``(n_frames, n_markers, 3)`` in layout
order, millimetres, at the model rate, in head coordinates, with NaN where a
marker is missing. The steps, in order:

1. Read the file (``facestream.calibration.c3d_io``; C3D framing is checked before
   ezc3d sees it).
2. Match labels to layout names: an explicit label map first (vendor label ->
   layout name, from a CSV or JSON file), then the exact label, then the label
   without a vendor prefix (``Subject:Marker`` -> ``Marker``), then the same
   case-insensitively. Two file labels for one layout marker, a label map
   naming a marker the layout lacks, or a layout marker with no file label is
   a ``RecordingError`` that names the file and the labels.
3. Convert units (``mm``, ``cm``, ``m``) to mm.
4. Resample to the model rate when the file's rate differs. Method: per
   marker, a not-a-knot cubic spline (``scipy.interpolate.CubicSpline``)
   through the valid samples only, evaluated at the new sample times; a new
   sample whose neighbouring original samples are not both valid stays NaN,
   so resampling never bridges a gap. With ``resample=False`` a different
   rate is refused with a message that says how to allow it.
5. Fill gaps: a NaN run bounded by valid samples on both sides and no longer
   than ``max_gap_ms`` is filled by the same cubic spline; longer runs, and
   runs touching the start or end, stay NaN. Frames that still hold a NaN are
   *dropped* from fits (they stay in the array as NaN) and counted in
   ``Recording.dropped_frames``.
6. Head alignment (data in lab coordinates): with ``head_marker_names``, each
   frame is moved by the rigid transform (Kabsch, ``facestream.calibration.kabsch``)
   that maps its head-fixed markers onto their layout rest positions. Frames
   with fewer than three valid head markers become NaN (and dropped). With
   ``head_alignment="auto"`` (what the commands use for their default head
   markers) the file is aligned only when it needs it
   (:func:`head_alignment_needed`): when its head markers move by more than
   ``HEAD_MOTION_THRESHOLD_MM`` over the file, or sit more than
   ``HEAD_OFFSET_THRESHOLD_MM`` from the layout (another coordinate frame).
   Data already in head coordinates is then left untouched, so marker noise
   on the head markers is not spread over the face by a needless fit.

``estimate_rest_pose`` then gives the neutral face: the median over a given
frame range, or over the quiet opening segment (the first ``quiet_ms``) of
each recording.

Modules. This one holds :class:`Recording` and the public entry points
(:func:`inspect_file`, :func:`load_recording`, :func:`load_session`,
:func:`sentence_files`, :func:`estimate_rest_pose`); every name of
``__all__`` is importable from here. Label matching is in
:mod:`facestream.calibration.recording_labels`, the :class:`LoadReport` in
:mod:`facestream.calibration.recording_report`, resampling and gap filling in
:mod:`facestream.calibration.recording_gaps`, head alignment in
:mod:`facestream.calibration.recording_alignment`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facestream.calibration.c3d_io import (
    MarkerFileError,
    RawMarkers,
    RecordingError,
    read_marker_file,
)
from facestream.calibration.layout import Layout
from facestream.calibration.recording_alignment import (
    HEAD_MOTION_THRESHOLD_MM,
    HEAD_OFFSET_THRESHOLD_MM,
    align_head,
    head_alignment_needed,
)
from facestream.calibration.recording_gaps import RESAMPLE_METHOD as RESAMPLE_METHOD
from facestream.calibration.recording_gaps import fill_gaps, gap_stats, resample_positions
from facestream.calibration.recording_labels import LabelMatch, load_label_map, match_labels
from facestream.calibration.recording_report import LoadReport
from numpy.typing import NDArray

__all__ = [
    "Recording",
    "LoadReport",
    "LabelMatch",
    "RecordingError",
    "MarkerFileError",
    "load_recording",
    "load_session",
    "load_label_map",
    "match_labels",
    "inspect_file",
    "estimate_rest_pose",
    "sentence_files",
    "head_alignment_needed",
    "UNIT_SCALE_TO_MM",
    "HEAD_MOTION_THRESHOLD_MM",
    "HEAD_OFFSET_THRESHOLD_MM",
]

UNIT_SCALE_TO_MM = {
    "mm": 1.0,
    "millimeters": 1.0,
    "millimetres": 1.0,
    "cm": 10.0,
    "m": 1000.0,
    "meters": 1000.0,
    "metres": 1000.0,
}
MARKER_SUFFIXES = (".c3d", ".trc")


@dataclass(frozen=True, eq=False)
class Recording:
    """One sentence, in layout order and head coordinates.

    Parameters
    ----------
    name : str
        File stem, e.g. ``"s01"``.
    path : Path or None
    rate_hz : float
        After any resampling.
    positions_mm : ndarray, shape (n_frames, n_markers, 3)
        float64, layout order, head coordinates, NaN = missing.
    layout : Layout
    dropped_frames : int
        Frames that still contain NaN after gap filling (kept out of fits).
    report : LoadReport
    """

    name: str
    path: Path | None
    rate_hz: float
    positions_mm: NDArray[np.float64]
    layout: Layout
    dropped_frames: int
    report: LoadReport

    @property
    def n_frames(self) -> int:
        return int(self.positions_mm.shape[0])

    @property
    def valid_frames(self) -> NDArray[np.bool_]:
        """Frames with every marker present, shape (n_frames,)."""
        out: NDArray[np.bool_] = np.all(np.isfinite(self.positions_mm), axis=(1, 2))
        return out


def inspect_file(
    path: str | Path, layout: Layout, *, label_map: Mapping[str, str] | None = None
) -> tuple[RawMarkers, LoadReport]:
    """Read a file and report its markers and their match to ``layout``, without refusing.

    Parameters
    ----------
    path : str or Path
        ``.c3d`` or ``.trc``.
    layout : Layout
    label_map : mapping, optional
        Vendor label -> layout name.

    Returns
    -------
    raw : RawMarkers
        The file as read: ``positions`` (n_frames, n_file_markers, 3) in the
        file's units, NaN = missing.
    report : LoadReport
        Rate (Hz), frames, units and mm scale, gaps per file label and the
        label match; no resampling, filling or alignment is done here.

    Raises
    ------
    RecordingError
        Only when the file itself cannot be read (or the label map is wrong).
    """
    raw = read_marker_file(path)
    match = match_labels(raw.labels, layout, label_map, source=str(raw.path))
    units = raw.units.strip().lower()
    scale = UNIT_SCALE_TO_MM.get(units, float("nan"))
    warnings = list(raw.warnings)
    if units not in UNIT_SCALE_TO_MM:
        warnings.append(f"unknown units {raw.units!r} (expected mm, cm or m)")
    return raw, LoadReport(
        path=raw.path,
        format=raw.format,
        file_labels=raw.labels,
        source_rate_hz=raw.rate_hz,
        rate_hz=raw.rate_hz,
        source_frames=raw.n_frames,
        n_frames=raw.n_frames,
        units=raw.units,
        unit_scale_to_mm=scale,
        match=match,
        gaps_per_marker=gap_stats(raw.positions, raw.labels),
        warnings=tuple(warnings),
    )


def load_recording(
    path: str | Path,
    layout: Layout,
    *,
    label_map: Mapping[str, str] | str | Path | None = None,
    target_rate_hz: float = 120.0,
    resample: bool = True,
    max_gap_ms: float = 100.0,
    head_marker_names: Sequence[str] | None = None,
    head_alignment: str = "always",
) -> Recording:
    """Load one sentence file into layout order, mm, model rate and head coordinates.

    Parameters
    ----------
    path : str or Path
        ``.c3d`` or ``.trc``.
    layout : Layout
    label_map : mapping or path, optional
        Vendor label -> layout name, or a file for ``load_label_map``.
    target_rate_hz : float
        The model rate (120 Hz by default).
    resample : bool
        Resample a file at another rate (cubic spline per marker, gaps kept);
        if False such a file is refused.
    max_gap_ms : float
        Longest gap filled by interpolation, ms.
    head_marker_names : sequence of str, optional
        Layout names of head-fixed markers (at least 3); when given, frames
        are rigidly aligned on them to their layout rest positions.
    head_alignment : {"always", "auto"}
        ``"always"`` aligns every file on ``head_marker_names``; ``"auto"``
        only a file that needs it (:func:`head_alignment_needed`), and the
        report's ``head_alignment_note`` says which.

    Returns
    -------
    Recording

    Raises
    ------
    RecordingError
        Unreadable/truncated file, zero frames, unknown units, a layout marker
        missing from the file (unknown labels), an all-NaN marker, a refused
        rate, or a head marker not in the layout. The message names the file.
    """
    if isinstance(label_map, (str, Path)):
        label_map = load_label_map(label_map)
    raw, report = inspect_file(path, layout, label_map=label_map)
    src = str(raw.path)
    if raw.n_frames == 0:
        raise RecordingError(f"{src}: the file holds zero frames")
    if not np.isfinite(report.unit_scale_to_mm):
        raise RecordingError(f"{src}: unknown units {raw.units!r} (expected mm, cm or m)")
    match = report.match
    if match.missing:
        shown = ", ".join(match.missing[:10]) + (" ..." if len(match.missing) > 10 else "")
        extra = ", ".join(repr(s) for s in match.unmatched[:6])
        raise RecordingError(
            f"{src}: {len(match.missing)} of {layout.n_markers} layout markers have no label "
            f"in the file ({shown}); unmatched file labels: {extra or 'none'}. "
            "Use a label map or another layout."
        )
    col = {lab: j for j, lab in enumerate(raw.labels)}
    idx = [col[lab] for _, lab in match.matched]
    pos = raw.positions[:, idx, :] * report.unit_scale_to_mm
    for j, name in enumerate(layout.names):
        if not np.any(np.all(np.isfinite(pos[:, j]), axis=1)):
            raise RecordingError(
                f"{src}: marker {name!r} (file label {match.matched[j][1]!r}) has no valid sample"
            )
    rate = raw.rate_hz
    resampled = False
    if abs(rate - target_rate_hz) > 1e-6 * target_rate_hz:
        if not resample:
            raise RecordingError(
                f"{src}: recorded at {rate:g} Hz, the model rate is {target_rate_hz:g} Hz; "
                "pass resample=True to resample it (cubic spline per marker; on the command "
                "line, leave out --no-resample)"
            )
        if raw.n_frames < 2:
            raise RecordingError(f"{src}: a single frame cannot be resampled from {rate:g} Hz")
        pos = resample_positions(pos, rate, target_rate_hz)
        rate = target_rate_hz
        resampled = True
    pos, filled = fill_gaps(pos, rate, max_gap_ms)
    head_names: tuple[str, ...] = ()
    head_rms = float("nan")
    head_note = ""
    if head_alignment not in ("always", "auto"):
        raise RecordingError(f"head_alignment must be 'always' or 'auto', got {head_alignment!r}")
    if head_marker_names:
        unknown = [h for h in head_marker_names if h not in layout.names]
        if unknown:
            raise RecordingError(
                f"{src}: head marker(s) not in layout {layout.name!r}: {', '.join(unknown)}"
            )
        if len(head_marker_names) < 3:
            raise RecordingError(f"{src}: head alignment needs at least 3 head-fixed markers")
        head_idx = [layout.index_of_name(h) for h in head_marker_names]
        needed = True
        if head_alignment == "auto":
            needed, head_note = head_alignment_needed(
                pos[:, head_idx], layout.rest_positions_mm[head_idx]
            )
            head_note = (f"aligned ({head_note})" if needed else head_note)
        if needed:
            head_names = tuple(head_marker_names)
            pos, head_rms = align_head(pos, layout, head_idx)
    dropped = int(np.count_nonzero(~np.all(np.isfinite(pos), axis=(1, 2))))
    if dropped == pos.shape[0]:
        raise RecordingError(
            f"{src}: every frame has a marker missing after gap filling; nothing usable"
        )
    report = LoadReport(
        path=report.path,
        format=report.format,
        file_labels=report.file_labels,
        source_rate_hz=report.source_rate_hz,
        rate_hz=rate,
        source_frames=report.source_frames,
        n_frames=pos.shape[0],
        units=report.units,
        unit_scale_to_mm=report.unit_scale_to_mm,
        match=match,
        gaps_per_marker=report.gaps_per_marker,
        filled_frames_per_marker={n: c for n, c in zip(layout.names, filled, strict=True) if c},
        dropped_frames=dropped,
        resampled=resampled,
        resample_method=RESAMPLE_METHOD if resampled else "",
        head_markers=head_names,
        head_alignment_rms_mm=head_rms,
        warnings=report.warnings,
        head_alignment_note=head_note,
    )
    return Recording(
        name=Path(path).stem,
        path=raw.path,
        rate_hz=rate,
        positions_mm=pos,
        layout=layout,
        dropped_frames=dropped,
        report=report,
    )


def _natural_key(p: Path) -> list[object]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def sentence_files(folder: str | Path) -> list[Path]:
    """The sentence files (``*.c3d``, ``*.trc``) of a folder in natural sort order.

    Parameters
    ----------
    folder : str or Path

    Returns
    -------
    list of Path
        ``s2`` before ``s10``; hidden files left out.

    Raises
    ------
    RecordingError
        ``folder`` is not a folder.
    """
    f = Path(folder)
    if not f.is_dir():
        raise RecordingError(f"{f}: not a folder")
    files = [
        p for p in f.iterdir() if p.suffix.lower() in MARKER_SUFFIXES and not p.name.startswith(".")
    ]
    return sorted(files, key=_natural_key)


def load_session(
    paths_or_folder: str | Path | Iterable[str | Path], layout: Layout, **kw: object
) -> list[Recording]:
    """Load a session: a folder of sentence files, or an explicit list of files.

    Parameters
    ----------
    paths_or_folder : path or iterable of paths
        A folder (its sentence files, natural sort: ``s2`` before ``s10``) or files.
    layout : Layout
    **kw
        Passed to :func:`load_recording`. A label map given as a path is read once.

    Returns
    -------
    list of Recording
        Sentence order; sentence number = 1-based position.
    """
    if isinstance(paths_or_folder, (str, Path)) and Path(paths_or_folder).is_dir():
        files = sentence_files(paths_or_folder)
        if not files:
            raise RecordingError(f"{paths_or_folder}: no .c3d or .trc files in this folder")
    elif isinstance(paths_or_folder, (str, Path)):
        files = [Path(paths_or_folder)]
    else:
        files = [Path(p) for p in paths_or_folder]
    lm = kw.get("label_map")
    if isinstance(lm, (str, Path)):
        kw["label_map"] = load_label_map(lm)
    return [load_recording(p, layout, **kw) for p in files]  # type: ignore[arg-type]


def estimate_rest_pose(
    recordings: Recording | Sequence[Recording],
    *,
    frame_range: tuple[int, int] | None = None,
    quiet_ms: float = 250.0,
) -> NDArray[np.float64]:
    """The neutral face: a per-marker median over rest frames.

    Parameters
    ----------
    recordings : Recording or sequence of Recording
    frame_range : (start, stop), optional
        Frames ``start:stop`` (0-based, stop exclusive) of every recording;
        default: the quiet opening segment, the first ``quiet_ms`` of each.
    quiet_ms : float
        Length of the opening segment, ms.

    Returns
    -------
    ndarray, shape (n_markers, 3)
        Median position of each marker over the rest frames, mm (NaN samples
        ignored).

    Raises
    ------
    RecordingError
        No recordings, an empty range, or a marker with no valid rest sample.
    """
    recs = [recordings] if isinstance(recordings, Recording) else list(recordings)
    if not recs:
        raise RecordingError("estimate_rest_pose: no recordings given")
    chunks = []
    for r in recs:
        if frame_range is not None:
            a, b = frame_range
            if not (0 <= a < b):
                raise RecordingError(f"{r.name}: bad rest frame range {frame_range}")
            chunk = r.positions_mm[a:b]
        else:
            n = max(1, int(round(quiet_ms * 1e-3 * r.rate_hz)))
            chunk = r.positions_mm[:n]
        if chunk.shape[0] == 0:
            raise RecordingError(
                f"{r.path or r.name}: rest frame range {frame_range} is past the end "
                f"({r.n_frames} frames)"
            )
        chunks.append(chunk)
    allf = np.concatenate(chunks)
    ok = np.any(np.isfinite(allf), axis=0).all(axis=1)
    if not ok.all():
        bad = [recs[0].layout.names[i] for i in np.flatnonzero(~ok)]
        raise RecordingError(f"no valid rest sample for marker(s): {', '.join(bad)}")
    rest: NDArray[np.float64] = np.nanmedian(allf, axis=0)
    return rest
