"""The signal steps of loading: gap statistics, resampling and gap filling.

All three work per marker on positions ``(n_frames, n_markers, 3)`` with NaN
where a marker is missing, and never invent data across a gap:

* :func:`gap_stats` counts the NaN runs of each marker as the file holds them;
* :func:`resample_positions` moves a recording to the model rate: per marker, a
  not-a-knot cubic spline (``scipy.interpolate.CubicSpline``; linear below 4
  valid samples) through the valid samples only, evaluated at the new sample
  times; a new sample whose neighbouring original samples are not both valid
  stays NaN;
* :func:`fill_gaps` fills a NaN run bounded by valid samples on both sides and
  no longer than ``max_gap_ms`` by the same spline; longer runs, and runs
  touching the start or end, stay NaN.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

__all__ = ["RESAMPLE_METHOD", "fill_gaps", "gap_stats", "resample_positions"]


RESAMPLE_METHOD = "per-marker cubic spline (scipy CubicSpline) through valid samples; gaps kept"


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(start, stop) of True runs in a 1-D boolean array."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))



def gap_stats(positions: NDArray[np.float64], labels: Sequence[str]) -> dict[str, tuple[int, int]]:
    """Gaps per marker in a file as read.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        NaN = missing (any coordinate).
    labels : sequence of str
        The markers' labels, file order.

    Returns
    -------
    dict
        Label -> ``(n_gaps, n_missing_frames)``.
    """
    missing = ~np.all(np.isfinite(positions), axis=2)  # (T, m)
    return {
        lab: (len(_runs(missing[:, j])), int(missing[:, j].sum())) for j, lab in enumerate(labels)
    }


def _spline(
    t_valid: NDArray[np.float64], x_valid: NDArray[np.float64]
) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """Interpolant through valid samples (n, 3): cubic spline, or linear below 4 points."""
    if len(t_valid) >= 4:
        spline = CubicSpline(t_valid, x_valid, axis=0)
        return lambda t: np.asarray(spline(t), dtype=np.float64)

    def linear(t: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([np.interp(t, t_valid, x_valid[:, k]) for k in range(3)], axis=-1)

    return linear


def resample_positions(
    positions: NDArray[np.float64], rate_hz: float, target_hz: float
) -> NDArray[np.float64]:
    """Resample positions from ``rate_hz`` to ``target_hz`` without bridging gaps.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        mm, NaN = missing.
    rate_hz, target_hz : float
        The recording's rate and the model rate, Hz.

    Returns
    -------
    ndarray, shape (n_new, n_markers, 3)
        Samples at ``k / target_hz`` over the same duration; NaN where the
        neighbouring original samples are not both valid (or the marker has
        fewer than 2 valid samples).
    """
    n = positions.shape[0]
    duration = (n - 1) / rate_hz
    n_new = int(np.floor(duration * target_hz + 1e-9)) + 1
    t_old = np.arange(n) / rate_hz
    t_new = np.arange(n_new) / target_hz
    out = np.full((n_new, positions.shape[1], 3), np.nan)
    lo = np.clip(np.floor(t_new * rate_hz + 1e-9).astype(int), 0, n - 1)
    hi = np.clip(lo + 1, 0, n - 1)
    on_sample = np.abs(t_new * rate_hz - np.round(t_new * rate_hz)) < 1e-6
    for m in range(positions.shape[1]):
        valid = np.all(np.isfinite(positions[:, m]), axis=1)
        if valid.sum() < 2:
            continue
        f = _spline(t_old[valid], positions[valid, m])
        ok = valid[lo] & (valid[hi] | on_sample)
        out[ok, m] = f(t_new[ok])
    return out


def fill_gaps(
    positions: NDArray[np.float64], rate_hz: float, max_gap_ms: float
) -> tuple[NDArray[np.float64], list[int]]:
    """Fill interior gaps up to ``max_gap_ms`` by a spline through the valid samples.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        mm, NaN = missing. Not modified.
    rate_hz : float
        Sample rate, Hz.
    max_gap_ms : float
        Longest gap filled, ms.

    Returns
    -------
    positions : ndarray, shape (n_frames, n_markers, 3)
        A filled copy; longer gaps and gaps at either end stay NaN.
    filled : list of int
        Samples filled per marker, layout order.
    """
    out = positions.copy()
    n = out.shape[0]
    max_len = int(np.floor(max_gap_ms * 1e-3 * rate_hz + 1e-9))
    filled: list[int] = []
    t = np.arange(n, dtype=np.float64)
    for m in range(out.shape[1]):
        missing = ~np.all(np.isfinite(out[:, m]), axis=1)
        runs = [(a, b) for a, b in _runs(missing) if a > 0 and b < n and (b - a) <= max_len]
        count = 0
        if runs:
            valid = ~missing
            f = _spline(t[valid], out[valid, m])
            for a, b in runs:
                out[a:b, m] = f(t[a:b])
                count += b - a
        filled.append(count)
    return out, filled
