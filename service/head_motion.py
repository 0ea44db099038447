"""Step 3 of the reconstruction: rigid head motion out of a run, the head poses written.

:class:`facestream.service.pipeline.FramePipeline` calls
:func:`remove_head_motion` for every run that carries at least three of the
model's head reference markers. One stacked rigid fit
(:func:`facestream.calibration.kabsch.solve_rigid`; for a run of one, the
scalar fit of :mod:`facestream.calibration.rigid_qcp`) of the markers' rest
positions onto the observed ones is each frame's head pose, as sent to the
sinks; its inverse maps the frame's selected markers into head
coordinates. Optionally the poses go through a causal filter first
(``serve --head-filter one-euro``).
"""

from __future__ import annotations

import numpy as np
from facestream.calibration.kabsch import rotations_of_quaternions, solve_rigid
from facestream.calibration.pose_filter import OneEuroPoseFilter
from facestream.service.results import FLAG_HEAD_LOST, FLAG_HEAD_POSE
from numpy.typing import NDArray

__all__ = ["remove_head_motion"]

FloatArray = NDArray[np.float64]


def remove_head_motion(
    inp: FloatArray,
    head_rows: NDArray[np.intp],
    head_rest_mm: FloatArray,
    sel: FloatArray,
    flags: NDArray[np.int64],
    poses: FloatArray,
    head_rms_mm: FloatArray,
    finite: bool,
    head_filter: OneEuroPoseFilter | None,
) -> int:
    """Map each frame's selected markers into head coordinates; write the head poses.

    Parameters
    ----------
    inp : ndarray, shape (N, m, 3)
        The run's markers, mm, stream order; NaN = unobserved.
    head_rows : ndarray of intp, shape (h,)
        Rows of ``inp`` that hold the head reference markers (all < m).
    head_rest_mm : ndarray, shape (h, 3)
        Their rest positions, mm (head coordinates).
    sel : ndarray, shape (N, k, 3)
        The selected markers, mm: stream coordinates in, head coordinates
        out (frames that get a pose).
    flags, poses, head_rms_mm : ndarray, shapes (N,), (N, 7), (N,)
        Written: ``FLAG_HEAD_POSE`` or ``FLAG_HEAD_LOST`` added, position and
        quaternion (w, x, y, z) of each pose, the fit's RMS (mm; NaN
        without a pose).
    finite : bool
        The whole run is finite (nothing to mask).
    head_filter : OneEuroPoseFilter or None
        Causal filter of the poses, or None for each frame's own fit.

    Returns
    -------
    int
        The number of frames that got a pose. Frames with fewer than 3
        usable reference markers, or a degenerate (collinear) set, keep
        stream coordinates and get none.
    """
    head = inp.take(head_rows, 1, None, "clip")  # (N, h, 3); the rows are in range
    usable: NDArray[np.bool_] | None = None  # every reference marker observed
    if not (finite or np.isfinite(head.sum())):
        usable = np.asarray(np.isfinite(head).all(axis=2), dtype=bool)  # (N, h)
    # Fitted rest -> stream, the fit is the head pose itself (position and
    # quaternion as sent); its inverse maps the selected markers into head
    # coordinates, x_head = Rᵀ(x - t). The RMS and the degeneracy rule are
    # the same in either direction.
    rest = head_rest_mm[None]
    if head.shape[0] > 1:
        rest = np.broadcast_to(rest, head.shape)
    fits = solve_rigid(rest, head, usable)
    ok = fits.ok
    np.copyto(head_rms_mm, fits.rms_mm)
    rot, trans, quat = fits.rotation, fits.translation_mm, fits.quaternion
    if head_filter is not None:
        rot, trans, quat = _filtered_pose(head_filter, head_rest_mm, rot, trans, quat, ok)
    one = ok.shape[0] == 1  # a live frame: scalar ops where numpy has them
    if ok[0] if one else ok.all():
        # Row vectors: (x - t)ᵀ R, into sel from a temporary (an in-place
        # matmul copies its overlapping input first).
        np.matmul(sel - trans[:, None, :], rot, out=sel)
        if one:
            flags[0] |= FLAG_HEAD_POSE
        else:
            flags |= FLAG_HEAD_POSE
        poses[:, :3] = trans
        poses[:, 3:] = quat
        return int(ok.shape[0])
    flags[~ok] |= FLAG_HEAD_LOST
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return 0
    trans = trans[rows]
    sel[rows] = np.matmul(sel[rows] - trans[:, None, :], rot[rows])
    flags[rows] |= FLAG_HEAD_POSE
    poses[rows, :3] = trans
    poses[rows, 3:] = quat[rows]
    return int(rows.size)


def _filtered_pose(
    head_filter: OneEuroPoseFilter,
    head_rest_mm: FloatArray,
    rot: FloatArray,
    trans: FloatArray,
    quat: FloatArray,
    ok: NDArray[np.bool_],
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The frames' poses through the causal head filter (opt-in; not on the default path)."""
    # Filter the head markers' centroid, not the far head origin, whose
    # translation would carry the rotation noise through the lever arm.
    centre = head_rest_mm.mean(axis=0)
    point = np.einsum("fij,j->fi", rot, centre) + trans
    quat_f, point_f = head_filter.filter(quat, point, ok)
    rot_f = rotations_of_quaternions(quat_f)
    trans_f = point_f - np.einsum("fij,j->fi", rot_f, centre)
    return rot_f, trans_f, quat_f
