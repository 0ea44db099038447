"""The session path of the loader: read every file, decide once, fit once, finish each.

:func:`facestream.calibration.recordings.load_session` and
:func:`~facestream.calibration.recordings.load_recording` (a session of one)
come here. Every file is read, matched, converted to mm and resampled
(:func:`inspect_file`, :func:`_read_one`); then the *session* gets one
head-alignment decision and one head shape
(:mod:`facestream.calibration.recording_alignment`) and one low-rank gap
model (:mod:`facestream.calibration.recording_fill`), and each file is
finished with them (:func:`_finish`: gaps filled, frames dropped, the
:class:`~facestream.calibration.recording_report.LoadReport` completed).
The steps are described in :mod:`facestream.calibration.recordings` and
``docs/loading.md``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from facestream.calibration.c3d_io import RawMarkers, RecordingError, read_marker_file
from facestream.calibration.layout import Layout
from facestream.calibration.recording_alignment import (
    HeadAlignment,
    align_head,
    decide_session_alignment,
    describe_head_motion,
    head_alignment_needed,
    head_reference_shape,
)
from facestream.calibration.recording_fill import GapFillModel, fill_gaps_model, fit_fill_model
from facestream.calibration.recording_gaps import RESAMPLE_METHOD, gap_stats, resample_positions
from facestream.calibration.recording_labels import load_label_map, match_labels
from facestream.calibration.recording_report import LoadReport
from numpy.typing import NDArray

__all__ = ["MARKER_SUFFIXES", "UNIT_SCALE_TO_MM", "Recording", "inspect_file", "load_files"]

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
    path: str | Path,
    layout: Layout,
    *,
    label_map: Mapping[str, str] | None = None,
    head_marker_names: Sequence[str] = (),
) -> tuple[RawMarkers, LoadReport]:
    """Read a file and report its markers and their match to ``layout``, without refusing.

    Parameters
    ----------
    path : str or Path
        ``.c3d`` or ``.trc``.
    layout : Layout
    label_map : mapping, optional
        Vendor label -> layout name.
    head_marker_names : sequence of str
        Head-fixed layout markers; when the file has three or more of them,
        the report says how they move, how rigid they are and how far they
        sit from the layout (``head_motion_note``; nothing is aligned).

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
    col = {name: raw.labels.index(label) for name, label in match.matched}
    heads = [h for h in head_marker_names if h in col]
    motion, head_rms = "", float("nan")
    if len(heads) >= 3 and np.isfinite(scale) and raw.n_frames:
        head_mm = raw.positions[:, [col[h] for h in heads]] * scale
        layout_head = layout.rest_positions_mm[[layout.index_of_name(h) for h in heads]]
        text, head_rms, rigid = describe_head_motion(head_mm, layout_head, heads)
        motion = f"{','.join(heads)}: {text}"
        warnings.extend(rigid)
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
        head_alignment_rms_mm=head_rms,
        head_motion_note=motion,
    )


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


def load_files(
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
    robust_head: bool = True,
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
                           cutoff_hz=pose_cutoff_hz, reference_mm=ref, source=str(r.path),
                           robust=robust_head)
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


