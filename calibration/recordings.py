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
5. Head alignment (data in lab coordinates): with ``head_marker_names`` (three
   or more), each frame's pose is fitted on the head-fixed markers (Kabsch,
   ``facestream.calibration.kabsch.solve_rigid``), the pose sequence is
   smoothed (zero-phase, ``pose_cutoff_hz``, default 2 Hz; 0 = per frame)
   and each frame is moved by its smoothed pose onto the session's head
   shape, placed on the layout; a head marker that moves against the others
   is down-weighted and reported (:mod:`facestream.calibration.recording_alignment`).
   Frames with fewer than three valid head markers get a pose bridged from
   their neighbours inside the file; at its ends they become NaN (dropped).
   With ``head_alignment="auto"`` (what the commands use for their default
   head markers) the *session* is aligned when any of its files needs it
   (:func:`head_alignment_needed`: head markers moving by more than
   ``HEAD_MOTION_THRESHOLD_MM``, or more than ``HEAD_OFFSET_THRESHOLD_MM``
   from the layout), and then every file is, so that one session never
   mixes two coordinate frames; the notes say which files disagreed. Data
   already in head coordinates is left untouched.
6. Fill gaps (in head coordinates): a NaN run bounded by valid samples on
   both sides and no longer than ``max_gap_ms`` is filled; up to
   ``SPLINE_MAX_FRAMES`` frames by the cubic spline, longer ones from the
   other markers by the session's low-rank structure
   (:mod:`facestream.calibration.recording_fill`; ``gap_fill="spline"``
   fills every gap by spline). Runs touching the start or end stay NaN.
   Frames that still hold a NaN are *dropped* from fits (they stay in the
   array as NaN) and counted in ``Recording.dropped_frames``.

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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from facestream.calibration.c3d_io import (
    MarkerFileError,
    RawMarkers,
    RecordingError,
    read_marker_file,
)
from facestream.calibration.layout import Layout
from facestream.calibration.pose_filter import DEFAULT_POSE_CUTOFF_HZ
from facestream.calibration.recording_alignment import (
    HEAD_MOTION_THRESHOLD_MM,
    HEAD_OFFSET_THRESHOLD_MM,
    HeadAlignment,
    align_head,
    decide_session_alignment,
    head_alignment_needed,
    head_reference_shape,
)
from facestream.calibration.recording_fill import (
    DEFAULT_MAX_GAP_MS,
    GapFillModel,
    fill_gaps_model,
    fit_fill_model,
)
from facestream.calibration.recording_gaps import RESAMPLE_METHOD as RESAMPLE_METHOD
from facestream.calibration.recording_gaps import gap_stats, resample_positions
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
    "DEFAULT_MAX_GAP_MS",
    "DEFAULT_POSE_CUTOFF_HZ",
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
    max_gap_ms: float = DEFAULT_MAX_GAP_MS,
    head_marker_names: Sequence[str] | None = None,
    head_alignment: str = "always",
    pose_cutoff_hz: float = DEFAULT_POSE_CUTOFF_HZ,
    gap_fill: str = "model",
) -> Recording:
    """Load one sentence file into layout order, mm, model rate and head coordinates.

    A session of one file (:func:`load_session`): its own head shape and gap
    model.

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
        Longest gap filled, ms.
    head_marker_names : sequence of str, optional
        Layout names of head-fixed markers (at least 3, any number); when
        given, frames are rigidly aligned on them to head coordinates.
    head_alignment : {"always", "auto"}
        ``"always"`` aligns every file on ``head_marker_names``; ``"auto"``
        only a session that needs it (:func:`head_alignment_needed`), and the
        report's ``head_alignment_note`` says why.
    pose_cutoff_hz : float
        Cutoff of the zero-phase head-pose smoother, Hz; 0 aligns each frame
        on its own rigid fit.
    gap_fill : {"model", "spline"}
        Fill gaps longer than a few frames from the other markers (the
        session's low-rank structure) or by spline.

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
    (rec,) = _load_files(
        [Path(path)],
        layout,
        label_map=label_map,
        target_rate_hz=target_rate_hz,
        resample=resample,
        max_gap_ms=max_gap_ms,
        head_marker_names=head_marker_names,
        head_alignment=head_alignment,
        pose_cutoff_hz=pose_cutoff_hz,
        gap_fill=gap_fill,
    )
    return rec


@dataclass(frozen=True, eq=False)
class _Read:
    """One file read, matched, in mm and at the model rate (before alignment and filling)."""

    path: Path
    positions_mm: NDArray[np.float64]
    rate_hz: float
    resampled: bool
    report: LoadReport


def _read_one(
    path: Path,
    layout: Layout,
    label_map: Mapping[str, str] | None,
    target_rate_hz: float,
    resample: bool,
) -> _Read:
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
    return _Read(path if raw.path is None else raw.path, pos, rate, resampled, report)


def _head_indices(
    head_marker_names: Sequence[str], layout: Layout, src: str
) -> list[int]:
    unknown = [h for h in head_marker_names if h not in layout.names]
    if unknown:
        raise RecordingError(
            f"{src}: head marker(s) not in layout {layout.name!r}: {', '.join(unknown)}"
        )
    if len(head_marker_names) < 3:
        raise RecordingError(f"{src}: head alignment needs at least 3 head-fixed markers")
    return [layout.index_of_name(h) for h in head_marker_names]


def _load_files(
    paths: Sequence[Path],
    layout: Layout,
    *,
    label_map: Mapping[str, str] | str | Path | None,
    target_rate_hz: float,
    resample: bool,
    max_gap_ms: float,
    head_marker_names: Sequence[str] | None,
    head_alignment: str,
    pose_cutoff_hz: float,
    gap_fill: str,
) -> list[Recording]:
    """The session path: read all, one alignment decision, one gap model, then finish each."""
    if head_alignment not in ("always", "auto"):
        raise RecordingError(f"head_alignment must be 'always' or 'auto', got {head_alignment!r}")
    if gap_fill not in ("model", "spline"):
        raise RecordingError(f"gap_fill must be 'model' or 'spline', got {gap_fill!r}")
    if isinstance(label_map, (str, Path)):
        label_map = load_label_map(label_map)
    reads = [_read_one(p, layout, label_map, target_rate_hz, resample) for p in paths]
    n = len(reads)
    notes = [""] * n
    aligned: list[HeadAlignment | None] = [None] * n
    if head_marker_names:
        head_idx = _head_indices(head_marker_names, layout, str(reads[0].path))
        layout_ref = layout.rest_positions_mm[head_idx]
        align = True
        if head_alignment == "auto":
            decisions = [head_alignment_needed(r.positions_mm[:, head_idx], layout_ref)
                         for r in reads]
            align, notes = decide_session_alignment([r.path.name for r in reads], decisions)
        if align:
            ref = head_reference_shape([r.positions_mm[:, head_idx] for r in reads], layout_ref)
            aligned = [
                align_head(r.positions_mm, layout, head_idx, rate_hz=r.rate_hz,
                           cutoff_hz=pose_cutoff_hz, reference_mm=ref, source=str(r.path))
                for r in reads
            ]
    head_coords = [
        r.positions_mm if a is None else a.positions_mm
        for r, a in zip(reads, aligned, strict=True)
    ]
    model: GapFillModel | None = None
    if gap_fill == "model" and max_gap_ms > 0:
        model = fit_fill_model(head_coords)
    return [
        _finish(r, pos, a, note, model, max_gap_ms, layout)
        for r, pos, a, note in zip(reads, head_coords, aligned, notes, strict=True)
    ]


def _finish(
    read: _Read,
    positions: NDArray[np.float64],
    aligned: HeadAlignment | None,
    note: str,
    model: GapFillModel | None,
    max_gap_ms: float,
    layout: Layout,
) -> Recording:
    pos, fill = fill_gaps_model(positions, model, read.rate_hz, max_gap_ms)
    dropped = int(np.count_nonzero(~np.all(np.isfinite(pos), axis=(1, 2))))
    if dropped == pos.shape[0]:
        raise RecordingError(
            f"{read.path}: every frame has a marker missing after gap filling; nothing usable"
        )
    base = read.report
    filled = {nm: c for nm, c in zip(layout.names, fill.filled_per_marker, strict=True) if c}
    report = replace(
        base,
        rate_hz=read.rate_hz,
        n_frames=pos.shape[0],
        filled_frames_per_marker=filled,
        dropped_frames=dropped,
        resampled=read.resampled,
        resample_method=RESAMPLE_METHOD if read.resampled else "",
        head_markers=() if aligned is None else aligned.marker_names,
        head_alignment_rms_mm=float("nan") if aligned is None else aligned.rms_mm,
        warnings=base.warnings + (() if aligned is None else aligned.warnings),
        head_alignment_note=note,
        head_pose_filter="" if aligned is None else aligned.pose_filter,
        head_drift_mm={} if aligned is None else dict(
            zip(aligned.marker_names, aligned.drift_mm, strict=True)
        ),
        head_downweighted=() if aligned is None else aligned.downweighted,
        filled_by_method={k: v for k, v in fill.by_method.items() if v},
        fill_model_rank=0 if model is None else model.rank,
        fill_error_mm=float("nan") if model is None else model.leave_out_rms_mm,
    )
    return Recording(
        name=read.path.stem,
        path=read.path,
        rate_hz=read.rate_hz,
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

    The files are one session: one head-alignment decision and one head
    shape for all of them, and one low-rank gap model fitted on all.

    Parameters
    ----------
    paths_or_folder : path or iterable of paths
        A folder (its sentence files, natural sort: ``s2`` before ``s10``) or files.
    layout : Layout
    **kw
        The keyword arguments of :func:`load_recording`. A label map given as
        a path is read once.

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
    opts: dict[str, object] = {
        "label_map": None,
        "target_rate_hz": 120.0,
        "resample": True,
        "max_gap_ms": DEFAULT_MAX_GAP_MS,
        "head_marker_names": None,
        "head_alignment": "always",
        "pose_cutoff_hz": DEFAULT_POSE_CUTOFF_HZ,
        "gap_fill": "model",
    }
    unknown = set(kw) - set(opts)
    if unknown:
        raise TypeError(f"load_session: unknown keyword(s) {', '.join(sorted(unknown))}")
    opts.update(kw)
    return _load_files(files, layout, **opts)  # type: ignore[arg-type]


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
