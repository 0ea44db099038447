"""Head alignment: moving lab-coordinate data into head coordinates.

With head-fixed markers named, each frame is moved by the rigid transform
(Kabsch, :func:`facestream.calibration.kabsch.fit_rigid_frames`) that maps its
head-fixed markers onto their layout rest positions (:func:`align_head`);
frames with fewer than three valid head markers become NaN. In ``"auto"``
mode a file is aligned only when it needs it (:func:`head_alignment_needed`):
when its head markers move by more than :data:`HEAD_MOTION_THRESHOLD_MM` over
the file, or sit more than :data:`HEAD_OFFSET_THRESHOLD_MM` from the layout
(another coordinate frame). Data already in head coordinates is then left
untouched, so marker noise on the head markers is not spread over the face
by a needless fit.
"""

from __future__ import annotations

import numpy as np
from facestream.calibration.kabsch import fit_rigid_frames
from facestream.calibration.layout import Layout
from numpy.typing import NDArray

__all__ = [
    "HEAD_MOTION_THRESHOLD_MM",
    "HEAD_OFFSET_THRESHOLD_MM",
    "align_head",
    "head_alignment_needed",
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


def align_head(
    positions: NDArray[np.float64], layout: Layout, head_idx: list[int]
) -> tuple[NDArray[np.float64], float]:
    """Move every frame rigidly so that its head markers meet their layout positions.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        Layout order, lab coordinates, mm; NaN = missing.
    layout : Layout
        Its rest positions are the head-coordinate targets.
    head_idx : list of int
        Layout indices of the head-fixed markers (at least 3).

    Returns
    -------
    positions : ndarray, shape (n_frames, n_markers, 3)
        Head coordinates, mm; NaN in frames the fit could not place.
    rms_mm : float
        Median per-frame RMS of the fit on the head markers, mm (NaN if no
        frame was placed).
    """
    ref = layout.rest_positions_mm[head_idx]
    rot, trans, rms = fit_rigid_frames(positions[:, head_idx], ref)
    out = np.einsum("fij,fmj->fmi", rot, positions) + trans[:, None, :]
    med = float(np.nanmedian(rms)) if np.any(np.isfinite(rms)) else float("nan")
    return out, med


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
