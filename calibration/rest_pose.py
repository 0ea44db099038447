"""The neutral face of a session: the rest pose that displacements are taken from.

The rest frames (by default the quiet opening of each sentence) are few:
250 ms of 30 sentences is 900 frames, but the head pose that moved them into
head coordinates was smoothed at about 2 Hz, so their pose errors are
correlated over each opening and average out over only a few dozen
independent samples. A plain median of those frames keeps about 0.015 mm of
that error (generator-2.0 sessions, docs/loading.md section 7), enough to
flip near-tied CPQR pivots. While the face is at rest it is one rigid body,
so each rest frame's pose can be corrected on all its markers instead of the
four head markers: the frames are registered onto their median by a rigid
fit (generalised Procrustes, a few passes), and the registered median is
then placed in the session's head frame by the head markers' mean position
over *every* frame of the recordings, where the moving frames' pose errors
do average out. Recordings that were not head-aligned (already in head
coordinates) keep the plain median.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence

import numpy as np
from facestream.calibration.c3d_io import RecordingError
from facestream.calibration.kabsch import solve_rigid
from facestream.calibration.recording_session import Recording
from numpy.typing import NDArray

__all__ = [
    "estimate_rest_pose",
    "RestPoseWarning",
    "NOT_RIGID_MAD",
    "NOT_RIGID_FLOOR_MM",
    "complete_frame_means",
    "session_frame_mean_mm",
    "REST_REGISTRATION_PASSES",
]

#: Procrustes passes over the rest frames: the first moves each frame by its
#: pose error (about 0.1 mm) and finds the frames that are not rigid, the
#: next ones move the median by under 0.001 mm on generator-2.0 sessions.
REST_REGISTRATION_PASSES = 3

#: A rest frame whose rigid-fit RMS after the first pass exceeds the median
#: by more than this many robust standard deviations (1.4826 MAD), and by
#: more than NOT_RIGID_FLOOR_MM, is not at rest (speech onset, a blink, a
#: swallow: the fit would tilt the whole face to follow it) and is left out.
NOT_RIGID_MAD = 5.0
NOT_RIGID_FLOOR_MM = 0.05


class RestPoseWarning(UserWarning):
    """The rest pose left frames out, or fell back to the plain median; the text says why."""


def estimate_rest_pose(
    recordings: Recording | Sequence[Recording],
    *,
    frame_range: tuple[int, int] | None = None,
    quiet_ms: float = 250.0,
    register: bool = True,
    frame_mean_mm: NDArray[np.float64] | None = None,
    notes: list[str] | None = None,
) -> NDArray[np.float64]:
    """The neutral face: a per-marker median over rest frames.

    Parameters
    ----------
    recordings : Recording or sequence of Recording
        The training sentences, in head coordinates.
    frame_range : (start, stop), optional
        Frames ``start:stop`` (0-based, stop exclusive) of every recording;
        default: the quiet opening segment, the first ``quiet_ms`` of each.
    quiet_ms : float
        Length of the opening segment, ms.
    register : bool
        For head-aligned recordings (``report.head_markers`` set): register
        each rest frame rigidly on all its markers before the median, and
        place the result by the head markers' mean over all frames (module
        docstring). False, or recordings not head-aligned: the plain median.
    frame_mean_mm : ndarray, shape (n_markers, 3), optional
        Each marker's mean over the complete frames of all the training
        sentences, mm (only the head markers' rows are read; NaN elsewhere is
        fine): what places the registered median. Default: computed from
        ``recordings`` (:func:`session_frame_mean_mm`); the streamed
        calibration passes it because its ``recordings`` hold the openings only.
    notes : list of str, optional
        Receives one line that says how the rest pose was taken (registered
        and placed by which markers, frames left out, or the plain median
        and why). Without it, what the caller should hear (frames left out,
        a fallback the caller did not ask for) is a :class:`RestPoseWarning`.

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
    rest_frames = np.concatenate(chunks)
    ok = np.any(np.isfinite(rest_frames), axis=0).all(axis=1)
    if not ok.all():
        bad = [recs[0].layout.names[i] for i in np.flatnonzero(~ok)]
        raise RecordingError(f"no valid rest sample for marker(s): {', '.join(bad)}")
    rest: NDArray[np.float64] = np.nanmedian(rest_frames, axis=0)
    n_rest = rest_frames.shape[0]
    plain = f"rest pose: plain median of {n_rest} rest frames"
    if not register:
        return _said(rest, notes, plain + " (registration off)")
    # Objects without a load report (test doubles, other loaders) are taken as
    # not head-aligned.
    if not all(getattr(getattr(r, "report", None), "head_markers", ()) for r in recs):
        return _said(rest, notes, plain + " (not all recordings were head-aligned)")
    head = _gauge_markers(recs)
    if len(head) < 3:
        return _said(
            rest,
            notes,
            plain + " (fewer than 3 head markers common to every file "
            "and not down-weighted to place a registered one by)",
            warn=True,
        )
    owner = np.concatenate([np.full(len(c), i) for i, c in enumerate(chunks)])
    registered, left_out = _register_frames(rest_frames, rest)
    if not np.isfinite(registered).all():
        return _said(
            rest,
            notes,
            plain + " (a marker has no rest sample in a frame that could be registered)",
            warn=True,
        )
    # The head markers' mean over every frame is the session's head frame as
    # the moving frames have it; the registered median is put there.
    if frame_mean_mm is None:
        try:
            frame_mean_mm = session_frame_mean_mm(
                complete_frame_means(r.positions_mm) for r in recs
            )
        except RecordingError:
            frame_mean_mm = np.full_like(rest, np.nan)
    head_mean = np.asarray(frame_mean_mm, dtype=np.float64)[head]
    if not np.isfinite(head_mean).all():
        return _said(
            rest,
            notes,
            plain + f" (no complete frame, every marker present, in the "
            f"{len(recs)} recordings to place a registered one by)",
            warn=True,
        )
    place = solve_rigid(registered[head][None], head_mean)
    if not place.ok[0]:
        return _said(rest, notes, plain + " (the head markers are degenerate)", warn=True)
    out: NDArray[np.float64] = registered @ place.rotation[0].T + place.translation_mm[0]
    names = ", ".join(recs[0].layout.names[i] for i in head)
    line = f"rest pose: median of {n_rest} rest frames registered on all markers, placed by {names}"
    if left_out.any():
        files = sorted({recs[int(i)].name for i in owner[left_out]})
        line += (
            f"; {int(left_out.sum())} frames left out, not at rest (rigid-fit RMS above "
            f"the others'), in {len(files)} files: {', '.join(files[:8])}"
            + (", ..." if len(files) > 8 else "")
        )
        return _said(out, notes, line, warn=True)
    return _said(out, notes, line)


def _said(
    rest: NDArray[np.float64], notes: list[str] | None, line: str, warn: bool = False
) -> NDArray[np.float64]:
    """Hand ``line`` to the caller's notes, or warn with it when it is news."""
    if notes is not None:
        notes.append(line)
    elif warn:
        warnings.warn(line, RestPoseWarning, stacklevel=3)
    return rest


def complete_frame_means(positions_mm: NDArray[np.float64]) -> tuple[int, NDArray[np.float64]]:
    """Each coordinate's mean over the complete frames (every marker finite) of one sentence.

    Parameters
    ----------
    positions_mm : ndarray, shape (n_frames, n_markers, 3)

    Returns
    -------
    n_used : int
        Complete frames.
    mean_mm : ndarray, shape (3, n_markers)
        Zeros when no frame is complete. The streamed moments
        (:func:`facestream.calibration.gram.sentence_moments`) use this, so
        the two calibration paths agree to the last bit.
    """
    complete = np.all(np.isfinite(positions_mm), axis=(1, 2))
    used = int(np.count_nonzero(complete))
    mean = np.zeros((3, positions_mm.shape[1]))
    if used:
        kept = positions_mm[complete]
        for c in range(3):
            mean[c] = np.ascontiguousarray(kept[:, :, c]).mean(axis=0)
    return used, mean


def session_frame_mean_mm(
    file_means: Iterable[tuple[int, NDArray[np.float64]]],
) -> NDArray[np.float64]:
    """The mean over all sentences' complete frames, from each sentence's ``(n_used, mean (3, c))``.

    Summed in the order given; elementwise, so a subset of columns gives
    those columns' values exactly. Returns shape (c, 3), NaN with no frame.
    """
    total: NDArray[np.float64] | None = None
    count = 0
    for used, mean in file_means:
        if used:
            term = mean * used
            total = term if total is None else total + term
            count += used
    if total is None:
        raise RecordingError("no complete frame (every marker present) to place the rest pose by")
    out: NDArray[np.float64] = (total / count).T
    return out


def _gauge_markers(recs: Sequence[Recording]) -> list[int]:
    """Layout indices of the head markers every recording was aligned on and none down-weighted."""
    names = set(recs[0].report.head_markers)
    for r in recs[1:]:
        names &= set(r.report.head_markers)
    for r in recs:
        names -= set(r.report.head_downweighted)
    lay = recs[0].layout
    return sorted(lay.index_of_name(n) for n in names if n in lay.names)


def _register_frames(
    frames_mm: NDArray[np.float64], rest_mm: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Median of ``frames_mm`` (N, m, 3) after each frame's rigid fit onto the running median.

    Returns the median and which frames were left out as not rigid (after
    the first pass: :data:`NOT_RIGID_MAD`, :data:`NOT_RIGID_FLOOR_MM`).
    """
    mask: NDArray[np.bool_] = np.asarray(np.isfinite(frames_mm).all(axis=2))
    src = np.where(mask[..., None], frames_mm, 0.0)
    left_out = np.zeros(frames_mm.shape[0], dtype=bool)
    for i in range(REST_REGISTRATION_PASSES):
        fits = solve_rigid(src, rest_mm, mask=mask)
        if i == 0:
            rms = np.where(fits.ok, fits.rms_mm, np.nan)
            centre = np.nanmedian(rms)
            spread = 1.4826 * np.nanmedian(np.abs(rms - centre))
            left_out = rms > centre + max(NOT_RIGID_MAD * spread, NOT_RIGID_FLOOR_MM)
        moved = src @ fits.rotation.transpose(0, 2, 1) + fits.translation_mm[:, None]
        # A frame with under three valid markers has no fit: it is left out.
        moved[~(mask & fits.ok[:, None])] = np.nan
        moved[left_out] = np.nan
        rest_mm = _median_over_frames(moved)
    return rest_mm, left_out


def _median_over_frames(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.nanmedian(x, axis=0)`` by one sort (numpy's goes element by element past 600 rows).

    NaN sorts last, so each column's median is the middle of its first
    ``count`` values; a column with no value is NaN.
    """
    ordered = np.sort(x, axis=0)
    count = np.count_nonzero(~np.isnan(x), axis=0)
    lo = np.maximum((count - 1) // 2, 0)[None]
    hi = np.maximum(count // 2, 0)[None]
    low = np.take_along_axis(ordered, lo, axis=0)[0]
    high = np.take_along_axis(ordered, hi, axis=0)[0]
    out: NDArray[np.float64] = np.where(count > 0, (low + high) / 2, np.nan)
    return out
