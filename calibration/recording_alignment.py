"""Head alignment: moving lab-coordinate data into head coordinates.

With head-fixed markers named (three or more; any number), every frame's
rigid pose is fitted on them (:func:`facestream.calibration.kabsch.solve_rigid`,
stacked over frames, occluded markers masked), the pose *sequence* is
smoothed (:func:`facestream.calibration.pose_filter.smooth_poses`: zero-phase
Butterworth at :data:`~facestream.calibration.pose_filter.DEFAULT_POSE_CUTOFF_HZ`
on quaternion and centroid), and each frame is moved by its smoothed pose
(:func:`align_head`). Per-frame fits would put the head markers' noise on
every facial marker (issue 10: 0.4-0.6 mm RMS at 4 markers), the smoothed
pose keeps the head's slow motion and drops most of that noise.

Reference shape. The frames are fitted onto the head markers' own rigid
shape (:func:`head_reference_shape`: the mean of the per-frame fits onto the
layout, over the session), placed where the layout puts them. A re-attached
or scaled face does not match the layout's nominal positions by a few mm;
fitting onto the layout itself would report that as non-rigid motion.

Robust weighting. A rigid body keeps the distances between its markers. With
four or more head markers, each marker's *drift* is the median, over the
other head markers, of the RMS change of its distance to them over the file
(noise alone gives about ``sqrt(2)`` x the per-coordinate noise, 0.15-0.4
mm). A marker that slides on the skin changes its distance to every other
marker; a rigid one only to the slider, so its median stays at the noise. A
marker whose drift exceeds :data:`DRIFT_FACTOR` times the median drift (and
:data:`DRIFT_FLOOR_MM`) is down-weighted (:data:`DOWN_WEIGHT`) and named in
the report. (A leave-one-out prediction was tried first: with four markers
every fit but one contains the slider, and predicting the nose bridge from
three nearly collinear forehead markers amplifies noise tenfold, so a 5 mm
slide was not singled out.) The file's median per-frame fit RMS is
reported, with a warning above :data:`KABSCH_RMS_WARN_MM`.

One decision per session. In ``"auto"`` mode :func:`head_alignment_needed`
judges each file (head markers move by more than
:data:`HEAD_MOTION_THRESHOLD_MM`, or sit more than
:data:`HEAD_OFFSET_THRESHOLD_MM` from the layout) and
:func:`decide_session_alignment` aligns every file of the session if any
needs it, naming the files that disagreed and why: a session mixing head and
lab coordinates inflates every singular value of A.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from facestream.calibration.kabsch import RigidFits, rotations_of_quaternions, solve_rigid
from facestream.calibration.layout import Layout
from facestream.calibration.pose_filter import (
    DEFAULT_POSE_CUTOFF_HZ,
    MAX_POSE_BRIDGE_S,
    OFFLINE_ORDER,
    smooth_poses,
    true_runs,
)
from numpy.typing import NDArray

__all__ = [
    "HEAD_MOTION_THRESHOLD_MM",
    "HEAD_OFFSET_THRESHOLD_MM",
    "KABSCH_RMS_WARN_MM",
    "DOWN_WEIGHT",
    "DRIFT_FACTOR",
    "DRIFT_FLOOR_MM",
    "HeadAlignment",
    "align_head",
    "decide_session_alignment",
    "describe_head_motion",
    "head_alignment_needed",
    "head_reference_shape",
    "marker_drift",
]


#: Head-marker motion (largest per-frame RMS distance from their median
#: position in the file, mm) above which ``head_alignment="auto"`` aligns.
#: Five to ten times the 0.1-0.2 mm marker noise, far below real head motion
#: (degrees of rotation move forehead markers by several mm).
HEAD_MOTION_THRESHOLD_MM = 1.0
#: Median RMS distance (mm) of the head markers from the layout's rest
#: positions above which the data is taken to be in another (lab) frame.
#: A subject's face differs from the nominal layout by a few mm, a lab origin
#: by tens or hundreds.
HEAD_OFFSET_THRESHOLD_MM = 10.0
#: Median per-frame RMS of the rigid fit (mm) above which a file's head
#: markers are reported as not rigid. Marker noise of 0.1-0.3 mm gives
#: 0.1-0.4 mm; a sliding forehead marker on a real take gave 1.3-1.6 mm.
KABSCH_RMS_WARN_MM = 0.8
#: A head marker whose drift (median RMS change of its distances to the other
#: head markers) exceeds this many times the median drift is down-weighted...
DRIFT_FACTOR = 2.5
#: ...provided its drift also exceeds this, mm (noise of 0.3 mm gives 0.4).
DRIFT_FLOOR_MM = 0.6
#: Weight of a down-weighted head marker, relative to 1 for the others.
DOWN_WEIGHT = 0.05


@dataclass(frozen=True, eq=False)
class HeadAlignment:
    """What :func:`align_head` did.

    Parameters
    ----------
    positions_mm : ndarray, shape (n_frames, n_markers, 3)
        Head coordinates; NaN in frames with no pose.
    rms_mm : float
        Median per-frame RMS of the equal-weight rigid fit, mm (the
        rigidity diagnostic; NaN without a fit).
    marker_names : tuple of str
        The head markers, in the order of the per-marker figures.
    drift_mm : tuple of float
        Per head marker, the median over the other head markers of the RMS
        change of its distance to them, mm (NaN with fewer than four).
    weights : tuple of float
        Per head marker, the weight it got.
    downweighted : tuple of str
        Head markers down-weighted as non-rigid.
    pose_filter : str
        How the pose was filtered.
    frames_without_pose : int
    warnings : tuple of str
    """

    positions_mm: NDArray[np.float64]
    rms_mm: float
    marker_names: tuple[str, ...]
    drift_mm: tuple[float, ...]
    weights: tuple[float, ...]
    downweighted: tuple[str, ...]
    pose_filter: str
    frames_without_pose: int
    warnings: tuple[str, ...]


def _fit(
    reference_mm: NDArray[np.float64],
    head_mm: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
) -> RigidFits:
    """Per-frame head -> lab fits of the reference shape onto the recorded head markers."""
    mask: NDArray[np.bool_] = np.all(np.isfinite(head_mm), axis=2)
    target = np.where(mask[..., None], head_mm, 0.0)
    source = np.broadcast_to(reference_mm, head_mm.shape)
    return solve_rigid(source, target, mask, weights)


def head_reference_shape(
    head_mm: Sequence[NDArray[np.float64]], layout_head_mm: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The head markers' rigid shape over a session, placed on the layout.

    Parameters
    ----------
    head_mm : sequence of ndarray, shape (n_frames_i, m, 3)
        The recorded head markers of each file (NaN = missing).
    layout_head_mm : ndarray, shape (m, 3)
        Their layout rest positions (head coordinates).

    Returns
    -------
    ndarray, shape (m, 3)
        Mean of the markers after fitting each frame onto the layout (one
        generalised Procrustes step): the true shape, up to noise / sqrt(N),
        where the layout places it. Falls back to the layout positions for a
        marker never seen with three others.
    """
    acc = np.zeros_like(layout_head_mm)
    count = np.zeros(len(layout_head_mm))
    for h in head_mm:
        fits = _fit(layout_head_mm, h)
        if not fits.ok.any():
            continue
        r, t = fits.rotation[fits.ok], fits.translation_mm[fits.ok]
        back = np.einsum("fji,fmj->fmi", r, h[fits.ok] - t[:, None, :])  # lab -> head
        seen = np.isfinite(back).all(axis=2)
        acc += np.where(seen[..., None], back, 0.0).sum(axis=0)
        count += seen.sum(axis=0)
    out = layout_head_mm.copy()
    ok = count > 0
    out[ok] = acc[ok] / count[ok, None]
    return out


def marker_drift(head_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per head marker, how much its distances to the other head markers change.

    Parameters
    ----------
    head_mm : ndarray, shape (n_frames, m, 3)
        The head markers, mm; NaN = missing.

    Returns
    -------
    ndarray, shape (m,)
        Median over the other markers of the RMS deviation of the distance
        from its mean over the frames where both are seen, mm; NaN with
        fewer than four markers (each then has too few others to outvote a
        slider).
    """
    m = head_mm.shape[1]
    out = np.full(m, np.nan)
    if m < 4:
        return out
    spread = np.full((m, m), np.nan)
    for j in range(m):  # pair by pair: (F, 3) at a time, not (F, m, m, 3)
        for k in range(j + 1, m):
            dist = np.linalg.norm(head_mm[:, j] - head_mm[:, k], axis=1)
            dist = dist[np.isfinite(dist)]
            if dist.size > 1:
                spread[j, k] = spread[k, j] = float(np.std(dist))
    for j in range(m):
        others = np.delete(spread[j], j)
        others = others[np.isfinite(others)]
        if others.size:
            out[j] = float(np.median(others))
    return out


def align_head(
    positions: NDArray[np.float64],
    layout: Layout,
    head_idx: list[int],
    *,
    rate_hz: float = 120.0,
    cutoff_hz: float = DEFAULT_POSE_CUTOFF_HZ,
    reference_mm: NDArray[np.float64] | None = None,
    robust: bool = True,
    source: str = "",
) -> HeadAlignment:
    """Move every frame rigidly into head coordinates by its smoothed head pose.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        Layout order, lab coordinates, mm; NaN = missing.
    layout : Layout
    head_idx : list of int
        Layout indices of the head-fixed markers (at least 3, any number).
    rate_hz : float
        Frame rate, Hz.
    cutoff_hz : float
        Pose smoother cutoff, Hz; 0 aligns each frame on its own fit.
    reference_mm : ndarray, shape (m, 3), optional
        The head markers' shape in head coordinates
        (:func:`head_reference_shape` of the session); default: this file's.
    robust : bool
        Down-weight a head marker that moves against the others.
    source : str
        File name for the warnings.

    Returns
    -------
    HeadAlignment
    """
    names = tuple(layout.names[i] for i in head_idx)
    head = positions[:, head_idx]
    layout_ref = layout.rest_positions_mm[head_idx]
    ref = head_reference_shape([head], layout_ref) if reference_mm is None else reference_mm
    m = len(head_idx)
    plain = _fit(ref, head)
    rms = float(np.nanmedian(plain.rms_mm)) if plain.ok.any() else float("nan")
    drift = marker_drift(head) if robust else np.full(m, np.nan)
    weights = np.ones(m)
    if robust and np.isfinite(drift).all():
        bad = (drift > DRIFT_FACTOR * float(np.median(drift))) & (drift > DRIFT_FLOOR_MM)
        if bad.sum() <= m - 3:
            weights[bad] = DOWN_WEIGHT
    fits = _fit(ref, head, None if (weights == 1.0).all() else weights)
    centre = ref.mean(axis=0)
    # Filter the pose of the markers' centroid, not of the far head origin:
    # rotation noise would leak into a translation through the lever arm.
    point = np.einsum("fij,j->fi", fits.rotation, centre) + fits.translation_mm
    q, p, has_pose = smooth_poses(fits.quaternion, point, fits.ok, rate_hz, cutoff_hz)
    rot = rotations_of_quaternions(q)
    # lab = R (head - c) + p  =>  head = R^T (lab - p) + c
    out = np.einsum("fji,fmj->fmi", rot, positions - p[:, None, :]) + centre
    out[~has_pose] = np.nan
    down = tuple(n for n, w in zip(names, weights, strict=True) if w < 1.0)
    warnings: list[str] = []
    where = f"{source}: " if source else ""
    if rms > KABSCH_RMS_WARN_MM:
        figures = ", ".join(
            f"{n} {e:.2f}" for n, e in zip(names, drift, strict=True) if np.isfinite(e)
        )
        warnings.append(
            f"{where}head markers are not rigid: median rigid-fit RMS {rms:.2f} mm > "
            f"{KABSCH_RMS_WARN_MM:g} mm (drift of their distances, mm: {figures or 'n/a'})"
        )
    lost = true_runs(~has_pose)
    if lost:
        spans = ", ".join(f"{a}-{b - 1}" for a, b in lost[:4]) + (" ..." if len(lost) > 4 else "")
        warnings.append(
            f"{where}{int(np.count_nonzero(~has_pose))} frames have no head pose (fewer than 3 "
            f"head markers for more than {MAX_POSE_BRIDGE_S:g} s, frames {spans}): left out"
        )
    if down:
        warnings.append(
            f"{where}head marker(s) {', '.join(down)} move against the others and were "
            f"down-weighted (weight {DOWN_WEIGHT:g})"
        )
    filt = (
        f"zero-phase Butterworth order {OFFLINE_ORDER}, {cutoff_hz:g} Hz, on quaternion "
        "and head-marker centroid"
        if cutoff_hz > 0
        else "none (each frame on its own rigid fit)"
    )
    return HeadAlignment(
        out,
        rms,
        names,
        tuple(float(x) for x in drift),
        tuple(float(w) for w in weights),
        down,
        filt,
        int(np.count_nonzero(~has_pose)),
        tuple(warnings),
    )


def decide_session_alignment(
    file_names: Sequence[str], decisions: Sequence[tuple[bool, str]]
) -> tuple[bool, list[str]]:
    """One alignment decision for a session: align every file or none.

    Parameters
    ----------
    file_names : sequence of str
    decisions : sequence of (bool, str)
        Each file's :func:`head_alignment_needed`.

    Returns
    -------
    align : bool
        True when any file needs alignment: then every file is aligned, so
        the session stays in one coordinate frame.
    notes : list of str
        One per file: its own figures and what the session decided.
    """
    needed = [n for n, (d, _) in zip(file_names, decisions, strict=True) if d]
    align = bool(needed)
    n_all = len(file_names)
    notes = []
    for need, why in decisions:
        if not align:
            notes.append(why)
        elif need:
            notes.append(f"aligned ({why})")
        else:
            shown = ", ".join(needed[:5]) + (" ..." if len(needed) > 5 else "")
            notes.append(
                f"aligned with the session: {len(needed)} of {n_all} files need it ({shown}), "
                f"this one does not ({why.removeprefix('not needed: ')}); one coordinate frame "
                "per session"
            )
    return align, notes


def head_alignment_needed(
    positions_mm: NDArray[np.float64], reference_mm: NDArray[np.float64]
) -> tuple[bool, str]:
    """Whether head-marker data needs rigid alignment, and why.

    Parameters
    ----------
    positions_mm : ndarray, shape (n_frames, m, 3)
        The head-fixed markers as recorded, mm; NaN = missing.
    reference_mm : ndarray, shape (m, 3)
        Their rest positions in head coordinates (the layout), mm.

    Returns
    -------
    needed : bool
        True when the head markers move by more than
        ``HEAD_MOTION_THRESHOLD_MM`` (largest per-frame RMS distance from
        their median positions) or sit more than ``HEAD_OFFSET_THRESHOLD_MM``
        (median per-frame RMS) from ``reference_mm``.
    reason : str
        The measured figures, for reports.
    """
    pos = np.asarray(positions_mm, dtype=np.float64)
    ok = np.all(np.isfinite(pos), axis=(1, 2))
    if not ok.any():
        return False, "no frame has every head marker; cannot judge head motion"
    p = pos[ok]
    med = np.median(p, axis=0)
    motion = float(np.max(np.sqrt(np.mean(np.sum((p - med) ** 2, axis=2), axis=1))))
    offset = float(np.median(np.sqrt(np.mean(np.sum((p - reference_mm) ** 2, axis=2), axis=1))))
    figures = f"head markers move up to {motion:.2f} mm, sit {offset:.1f} mm from the layout"
    if motion > HEAD_MOTION_THRESHOLD_MM:
        return True, f"{figures} (motion > {HEAD_MOTION_THRESHOLD_MM:g} mm)"
    if offset > HEAD_OFFSET_THRESHOLD_MM:
        return True, f"{figures} (offset > {HEAD_OFFSET_THRESHOLD_MM:g} mm)"
    return False, f"not needed: {figures}"


def describe_head_motion(
    head_mm: NDArray[np.float64], layout_head_mm: NDArray[np.float64], names: Sequence[str]
) -> tuple[str, float, tuple[str, ...]]:
    """What ``inspect`` says about a file's head markers, before any alignment.

    Parameters
    ----------
    head_mm : ndarray, shape (n_frames, m, 3)
        The head-fixed markers as recorded, mm; NaN = missing.
    layout_head_mm : ndarray, shape (m, 3)
        Their layout rest positions.
    names : sequence of str
        Their names.

    Returns
    -------
    text : str
        How far they move and sit from the layout (:func:`head_alignment_needed`),
        the median per-frame rigid-fit RMS onto their own shape, and each
        marker's drift (:func:`marker_drift`).
    rms_mm : float
        That rigid-fit RMS (NaN without a fit).
    warnings : tuple of str
        The rigidity warning of :func:`align_head`, when it applies.
    """
    _, why = head_alignment_needed(head_mm, layout_head_mm)
    ref = head_reference_shape([head_mm], layout_head_mm)
    fits = _fit(ref, head_mm)
    rms = float(np.nanmedian(fits.rms_mm[fits.ok])) if fits.ok.any() else float("nan")
    drift = marker_drift(head_mm)
    figures = ", ".join(f"{n} {d:.2f}" for n, d in zip(names, drift, strict=True)
                        if np.isfinite(d))
    moves = why.removeprefix("not needed: ").removeprefix("head markers ")
    text = f"{moves}; rigid-fit RMS median {rms:.2f} mm"
    if figures:
        text += f"; drift of their distances, mm: {figures}"
    warnings: tuple[str, ...] = ()
    if rms > KABSCH_RMS_WARN_MM:
        warnings = (f"head markers are not rigid: median rigid-fit RMS {rms:.2f} mm > "
                    f"{KABSCH_RMS_WARN_MM:g} mm",)
    return text, rms, warnings
