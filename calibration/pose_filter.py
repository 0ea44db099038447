"""The head pose as a signal: a zero-phase smoother offline, a causal filter for the service.

A rigid fit of a frame's head markers (:func:`facestream.calibration.kabsch.solve_rigid`)
carries their noise: with four markers of 0.2 mm noise the pose wobbles by
about 0.2 mm and 0.2 degree from frame to frame, and the wobble is then
applied to every facial marker (0.4-0.6 mm RMS at the jaw, more than the
markers' own noise). The head itself moves slowly: posture and nods, below
about 1 Hz in speech. Filtering the pose before it is applied removes most of
the wobble and keeps the motion.

Pose representation
    A pose is a unit quaternion ``q = (w, x, y, z)`` (the convention of
    :mod:`facestream.calibration.kabsch`) and a translation ``p`` in mm. The
    translation that is filtered should be the position of a point *near
    the markers* (their centroid), not of a far-away origin: rotation noise
    then does not leak into it through a long lever arm. q and -q are one
    rotation, so a sequence is first made sign-continuous
    (:func:`continuous_quaternions`: each q flipped to agree with its
    predecessor) and only then filtered component-wise and renormalised. For
    rotations that stay within a few tens of degrees over a filter window,
    as a head's do, this equals filtering on the rotation group to second
    order in the angle.

Offline: :func:`smooth_poses`
    A Butterworth low-pass of order :data:`OFFLINE_ORDER` (4) run forwards
    and backwards (``scipy.signal.sosfiltfilt``: zero phase, squared
    magnitude ``1 / (1 + (f / fc)^8)``) on the quaternion components and the
    translation. Default cutoff :data:`DEFAULT_POSE_CUTOFF_HZ` = 2 Hz (see
    ``docs/loading.md``): head motion up to 1 Hz passes within 0.4 %, noise
    above 2 Hz is removed; of the white pose noise of a 120 Hz recording
    about 1/30 of the power is left (RMS / 5.5). Frames without a pose
    (fewer than three head markers) are bridged by linear interpolation
    before filtering when they lie inside the file, and stay without a pose
    at its ends. Each end of the file is padded (two seconds) by the
    straight line fitted to its first or last :data:`EDGE_FIT_S` (0.2 s):
    the filter then ends on a fit over 24 samples rather than on the last,
    noisy one. Odd reflection about the end sample, scipy's default, left
    0.12 mm of pose error in the first and last 0.25 s against 0.05 mm
    inside; the fitted line 0.07 mm (simulated head motion, 0.25 mm noise).

Online: :class:`OneEuroPoseFilter`
    The service cannot look ahead. The One-Euro filter (Casiez, Roussel and
    Vogel 2012) is a first-order low-pass whose cutoff rises with the speed
    of the signal: ``fc = min_cutoff_hz + beta * |dx/dt|``. Still, it smooths
    hard; moving, it follows with little lag. Its latency is that of a
    first-order low-pass at the current cutoff: a steady ramp lags by
    ``1 / (2 pi fc)`` seconds, :meth:`OneEuroPoseFilter.latency_s` (80 ms at
    the default 2 Hz when still; 19 ms in a 3-degree nod at 0.4 Hz, whose
    13 mm/s raise the cutoff to 8.5 Hz). Default ``beta`` 0.5 per mm/s: on
    a simulated pose with 0.1 mm / 0.1 degree noise (a marker 100 mm below
    the head markers' centroid, 0.55 mm RMS unfiltered) it left 0.19 mm for
    a still head and 0.31 mm during that nod; beta 0.05 left 0.14 mm still
    but 0.50 mm in the nod (the lag), beta 2 0.27 and 0.36. The batch API takes
    ``(N,)`` frames and keeps its state between calls, so a frame is a batch
    of one. This part needs numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_POSE_CUTOFF_HZ",
    "EDGE_FIT_S",
    "MAX_POSE_BRIDGE_S",
    "OFFLINE_ORDER",
    "OneEuroPoseFilter",
    "continuous_quaternions",
    "smooth_poses",
    "true_runs",
]

FloatArray = NDArray[np.float64]

#: Default cutoff of the offline pose smoother, Hz (docs/loading.md, head alignment).
DEFAULT_POSE_CUTOFF_HZ = 2.0
#: Order of the offline Butterworth filter (applied twice: zero phase).
OFFLINE_ORDER = 4
#: Span at each end of a file whose fitted line pads it before filtering, s.
EDGE_FIT_S = 0.2
#: Longest gap in the head pose bridged by a line, s; longer ones keep no pose
#: (a line across seconds of head motion is a guess: 30 mm at the chin for a
#: 3 s gap during an 8 degree nod).
MAX_POSE_BRIDGE_S = 0.25


def continuous_quaternions(
    quaternion: FloatArray, valid: NDArray[np.bool_] | None = None
) -> FloatArray:
    """Flip quaternion signs so that each agrees with the previous valid one.

    Parameters
    ----------
    quaternion : ndarray, shape (N, 4)
        Unit quaternions ``(w, x, y, z)``.
    valid : ndarray of bool, shape (N,), optional
        Frames to consider; the others are returned unchanged.

    Returns
    -------
    ndarray, shape (N, 4)
        Same rotations, ``q[i] . q[j] >= 0`` for consecutive valid frames.
    """
    q = np.array(quaternion, dtype=np.float64)
    idx = np.flatnonzero(np.ones(len(q), dtype=bool) if valid is None else valid)
    if idx.size < 2:
        return q
    dots = np.einsum("ij,ij->i", q[idx[1:]], q[idx[:-1]])
    # A flip at i flips every later one: the cumulative parity of negative dots.
    sign = np.concatenate([[1.0], np.cumprod(np.where(dots < 0.0, -1.0, 1.0))])
    q[idx] *= sign[:, None]
    return q


def _bridge(
    values: FloatArray, valid: NDArray[np.bool_], max_frames: int
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Interpolate runs of invalid frames between valid ones, up to ``max_frames`` long.

    Returns the values and the covered mask: the valid frames and the
    bridged ones. A longer gap stays uncovered (its poses are not known:
    a straight line across seconds of head motion would be a guess).
    """
    idx = np.flatnonzero(valid)
    covered = valid.copy()
    out = values.copy()
    frames = np.arange(len(values))
    short = np.flatnonzero((np.diff(idx) > 1) & (np.diff(idx) - 1 <= max_frames))
    for g in short:
        a, b = idx[g], idx[g + 1]
        covered[a + 1 : b] = True
        w = (frames[a + 1 : b] - a) / (b - a)
        out[a + 1 : b] = values[a] + w[:, None] * (values[b] - values[a])
    return out, covered


def true_runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(),
                    strict=True))


def _line_padded(x: FloatArray, fit_n: int, pad_n: int) -> FloatArray:
    """``x`` (n, c) extended at both ends by the lines fitted to its first/last ``fit_n`` rows."""
    t = np.arange(fit_n, dtype=np.float64)
    design = np.stack([np.ones(fit_n), t], axis=1)
    pinv = np.linalg.pinv(design)  # (2, fit_n)
    head = pinv @ x[:fit_n]  # value at row 0, slope per row
    tail = pinv @ x[::-1][:fit_n]  # the same, running backwards from the end
    steps = np.arange(pad_n, 0, -1, dtype=np.float64)[:, None]  # pad_n ... 1 rows out
    before = head[0] - steps * head[1]
    after = (tail[0] - steps * tail[1])[::-1]
    return np.concatenate([before, x, after])


def smooth_poses(
    quaternion: FloatArray,
    translation_mm: FloatArray,
    valid: NDArray[np.bool_],
    rate_hz: float,
    cutoff_hz: float = DEFAULT_POSE_CUTOFF_HZ,
    max_bridge_s: float = MAX_POSE_BRIDGE_S,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Zero-phase low-pass of a pose sequence (quaternion + translation).

    Parameters
    ----------
    quaternion : ndarray, shape (N, 4)
        Unit quaternions ``(w, x, y, z)`` per frame (any sign).
    translation_mm : ndarray, shape (N, 3)
        Position of a point near the markers (their centroid), mm.
    valid : ndarray of bool, shape (N,)
        Frames with a pose.
    rate_hz : float
        Frame rate, Hz.
    cutoff_hz : float
        Butterworth cutoff, Hz; ``0`` or a cutoff at or above the Nyquist
        rate returns the poses unfiltered (gaps still bridged).
    max_bridge_s : float
        Longest run of frames without a pose that is bridged (linearly,
        before filtering), s. Longer gaps keep no pose, and the stretches on
        either side are filtered apart.

    Returns
    -------
    quaternion : ndarray, shape (N, 4)
        Smoothed unit quaternions; ``(1, 0, 0, 0)`` where there is no pose.
    translation_mm : ndarray, shape (N, 3)
        Smoothed translation; NaN where there is no pose.
    has_pose : ndarray of bool, shape (N,)
        Frames with a pose: the valid ones and the short gaps bridged between them.
    """
    n = len(quaternion)
    ok = np.asarray(valid, dtype=bool)
    q_out = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    t_out = np.full((n, 3), np.nan)
    if not ok.any():
        return q_out, t_out, ok.copy()
    q = continuous_quaternions(quaternion, ok)
    max_frames = int(round(max_bridge_s * rate_hz))
    both, covered = _bridge(np.concatenate([q, translation_mm], axis=1), ok, max_frames)
    nyquist = 0.5 * rate_hz
    for start, stop in true_runs(covered):
        seg = both[start:stop]
        if 0.0 < cutoff_hz < nyquist and len(seg) > 3 * (2 * OFFLINE_ORDER + 1):
            from scipy.signal import butter, sosfiltfilt  # offline only: the service: numpy

            sos = butter(OFFLINE_ORDER, cutoff_hz / nyquist, output="sos")
            fit_n = max(4, min(len(seg), int(round(EDGE_FIT_S * rate_hz))))
            pad_n = int(round(2.0 * rate_hz))
            padded = _line_padded(seg, fit_n, pad_n)
            seg = sosfiltfilt(sos, padded, axis=0, padtype=None)[pad_n : pad_n + len(seg)]
        q_out[start:stop] = seg[:, :4] / np.linalg.norm(seg[:, :4], axis=1, keepdims=True)
        t_out[start:stop] = seg[:, 4:]
    return q_out, t_out, covered


@dataclass
class OneEuroPoseFilter:
    """A causal One-Euro filter of a pose (quaternion + translation), for the service.

    Parameters
    ----------
    rate_hz : float
        Frame rate, Hz.
    min_cutoff_hz : float
        Cutoff when the pose is still, Hz: the smoothing at rest.
    beta : float
        Cutoff gain per unit speed: ``fc = min_cutoff_hz + beta * speed``,
        speed in mm/s for the translation and rad/s (times
        ``lever_mm``) for the rotation.
    derivative_cutoff_hz : float
        Cutoff of the speed estimate, Hz.
    lever_mm : float
        Distance that turns an angular speed into mm/s (a marker this far
        from the centre of rotation), so that one ``beta`` serves both.

    Notes
    -----
    Frames where ``valid`` is False pass the last filtered pose on and do not
    change the state. :meth:`reset` forgets the state (a new take).
    """

    rate_hz: float
    min_cutoff_hz: float = DEFAULT_POSE_CUTOFF_HZ
    beta: float = 0.5
    derivative_cutoff_hz: float = 1.0
    lever_mm: float = 100.0

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and self.min_cutoff_hz > 0 and self.derivative_cutoff_hz > 0):
            raise ValueError("rate and cutoffs must be positive")
        if self.beta < 0 or self.lever_mm <= 0:
            raise ValueError("beta must be >= 0 and lever_mm > 0")
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next valid frame passes unfiltered."""
        self._x: FloatArray | None = None  # (7,): q then t
        self._dx = np.zeros(7)

    def snapshot(self) -> tuple[FloatArray | None, FloatArray]:
        """The filter's state, for :meth:`restore` (the service's cache warming
        runs a frame again and must leave the filter as it was)."""
        return (None if self._x is None else self._x.copy(), self._dx.copy())

    def restore(self, state: tuple[FloatArray | None, FloatArray]) -> None:
        """Return to a :meth:`snapshot`."""
        x, dx = state
        self._x = None if x is None else x.copy()
        self._dx = dx.copy()

    def _alpha(self, cutoff_hz: float) -> float:
        tau = 1.0 / (2.0 * math.pi * cutoff_hz)
        return 1.0 / (1.0 + tau * self.rate_hz)

    def latency_s(self, speed_mm_s: float = 0.0) -> float:
        """Lag of a steady ramp at this speed, s: ``1 / (2 pi fc)`` (80 ms still, at 2 Hz)."""
        return 1.0 / (2.0 * math.pi * (self.min_cutoff_hz + self.beta * speed_mm_s))

    def filter(
        self,
        quaternion: FloatArray,
        translation_mm: FloatArray,
        valid: NDArray[np.bool_] | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Filter a batch of frames in time order, continuing from the previous batch.

        Parameters
        ----------
        quaternion : ndarray, shape (N, 4)
            Measured unit quaternions ``(w, x, y, z)``.
        translation_mm : ndarray, shape (N, 3)
            Measured translations (a point near the markers), mm.
        valid : ndarray of bool, shape (N,), optional
            Frames with a measured pose; default all.

        Returns
        -------
        quaternion : ndarray, shape (N, 4)
            Filtered unit quaternions (identity before the first valid frame).
        translation_mm : ndarray, shape (N, 3)
            Filtered translations (NaN before the first valid frame).
        """
        q_in = np.asarray(quaternion, dtype=np.float64)
        t_in = np.asarray(translation_mm, dtype=np.float64)
        n = len(q_in)
        ok = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        out = np.empty((n, 7))
        a_d = self._alpha(self.derivative_cutoff_hz)
        for i in range(n):
            if not ok[i]:
                out[i] = self._x if self._x is not None else [1, 0, 0, 0, np.nan, np.nan, np.nan]
                continue
            x = np.concatenate([q_in[i], t_in[i]])
            if self._x is None:
                self._x = x
                out[i] = x
                continue
            if float(x[:4] @ self._x[:4]) < 0.0:  # q and -q: keep to the filter's hemisphere
                x[:4] = -x[:4]
            dx = (x - self._x) * self.rate_hz
            self._dx = self._dx + a_d * (dx - self._dx)
            # Speed in mm/s: the translation's, or the rotation's at lever_mm
            # (|dq/dt| is half the angular speed, hence the factor 2).
            speed = max(
                float(np.linalg.norm(self._dx[4:])),
                2.0 * float(np.linalg.norm(self._dx[:4])) * self.lever_mm,
            )
            alpha = self._alpha(self.min_cutoff_hz + self.beta * speed)
            x_f = self._x + alpha * (x - self._x)
            x_f[:4] /= np.linalg.norm(x_f[:4])
            self._x = x_f
            out[i] = x_f
        return out[:, :4], out[:, 4:]
