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

``estimate_rest_pose`` (:mod:`facestream.calibration.rest_pose`) then gives
the neutral face: the median over a given frame range, or over the quiet
opening segment (the first ``quiet_ms``) of each recording, each rest frame
registered rigidly on all markers when the recordings were head-aligned.

Modules. This one holds the public entry points (:func:`load_recording`,
:func:`load_session`, :func:`sentence_files`, :func:`estimate_rest_pose`)
and re-exports :class:`Recording` and :func:`inspect_file`; every name of
``__all__`` is importable from here. Label matching is in
:mod:`facestream.calibration.recording_labels`, the :class:`LoadReport` in
:mod:`facestream.calibration.recording_report`, resampling and gap filling in
:mod:`facestream.calibration.recording_gaps`, head alignment in
:mod:`facestream.calibration.recording_alignment`, the session path (one
decision and one gap model for all files, then each file finished) in
:mod:`facestream.calibration.recording_session`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from facestream.calibration.c3d_io import MarkerFileError, RecordingError
from facestream.calibration.layout import Layout
from facestream.calibration.pose_filter import DEFAULT_POSE_CUTOFF_HZ
from facestream.calibration.recording_alignment import (
    HEAD_MOTION_THRESHOLD_MM,
    HEAD_OFFSET_THRESHOLD_MM,
    head_alignment_needed,
)
from facestream.calibration.recording_fill import DEFAULT_MAX_GAP_MS
from facestream.calibration.recording_gaps import RESAMPLE_METHOD as RESAMPLE_METHOD
from facestream.calibration.recording_labels import LabelMatch, load_label_map, match_labels
from facestream.calibration.recording_report import LoadReport
from facestream.calibration.recording_session import (
    MARKER_SUFFIXES,
    UNIT_SCALE_TO_MM,
    Recording,
    inspect_file,
    load_files,
)
from facestream.calibration.rest_pose import estimate_rest_pose as estimate_rest_pose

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
    robust_head: bool = True,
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
    robust_head : bool
        Down-weight a head marker whose distances to the others drift (it
        slides on the skin); False weighs every head marker equally.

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
    (rec,) = load_files(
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
        robust_head=robust_head,
    )
    return rec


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
        "robust_head": True,
    }
    unknown = set(kw) - set(opts)
    if unknown:
        raise TypeError(f"load_session: unknown keyword(s) {', '.join(sorted(unknown))}")
    opts.update(kw)
    return load_files(files, layout, **opts)  # type: ignore[arg-type]
