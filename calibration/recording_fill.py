"""Model-based gap filling: a missing marker from the others, by the session's low-rank structure.

A spline through a marker's own samples cannot know what the face did
while the marker was hidden: 100 ms is half a syllable, and spline fills of
speech gaps are off by 1.4-1.6 mm RMS (issue 10). The other markers *were*
seen, and facial motion is low-rank: a handful of articulators move all
markers together. So:

1. :func:`fit_fill_model` fits the session's subspace: the mean ``mu`` and
   the top ``r`` principal directions ``U`` (d x r, d = 3 n_markers) of the
   frames with every marker present, over all files of the session. The
   rank is chosen by a leave-out test (below).
2. For a frame with missing coordinates M and observed ones O, the
   subspace coefficients ``c`` are fitted to the observed coordinates and
   ``x_M = mu_M + U_M c``. The fit is probabilistic PCA's conditional mean
   (Tipping and Bishop 1999): a least-squares fit with each component's
   coefficient shrunk by ``noise / variance``,
   ``c = (U_O' U_O + s2 L^-1)^-1 U_O' (x_O - mu_O)`` with ``L`` the
   components' variances above the noise and ``s2`` the noise variance (the
   mean of the discarded eigenvalues). Plain least squares would fit the
   weak components to noise and carry it into the missing marker: it
   doubled the error at rank 12 and beyond. Frames sharing a pattern of
   missing markers share one solve.
3. The model is not exact for one marker (the jaw's rotation is not
   linear, noise), so each gap's fill is corrected by the model's own error
   just outside the gap: the mean of (recorded - predicted) over
   :data:`OFFSET_FRAMES` frames on each side, interpolated linearly across
   the gap. The fill then meets the recorded samples at both ends.

Gaps of at most :data:`SPLINE_MAX_FRAMES` frames (25 ms at 120 Hz) are
filled by the cubic spline of :func:`facestream.calibration.recording_gaps.fill_gaps`:
at that length a spline is as good and needs no model. Gaps touching the
start or the end of a file stay unfilled (no recorded sample to meet), as
do gaps longer than the limit; their frames are dropped.

Leave-out test. In frames where everything was recorded, runs of 5-40
frames of one marker are hidden, filled as above and compared with the
recorded samples; the rank with the smallest RMS error is used and that
error is reported (:attr:`GapFillModel.leave_out_rms_mm`). It is measured
against *recorded* samples, so it includes their noise (about
``sqrt(3)`` x the per-coordinate noise): an upper bound of the fill error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from facestream.calibration.recording_gaps import _runs, fill_gaps
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_MAX_GAP_MS",
    "OFFSET_FRAMES",
    "SPLINE_MAX_FRAMES",
    "GapFill",
    "GapFillModel",
    "fill_gaps_model",
    "fit_fill_model",
]

#: Longest gap filled by default, ms (the 5-40 frame gaps of speech are up to 333 ms).
DEFAULT_MAX_GAP_MS = 400.0
#: Gaps up to this many frames are filled by cubic spline.
SPLINE_MAX_FRAMES = 3
#: Frames on each side of a gap over which the model's offset is measured.
OFFSET_FRAMES = 5
_RANKS = (4, 6, 8, 12, 16, 20, 24, 30, 40)
_LEAVE_OUT_TESTS = 60
_LEAVE_OUT_FRAMES = (5, 40)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class GapFillModel:
    """The session's subspace for gap filling.

    Parameters
    ----------
    mean_mm : ndarray, shape (d,)
        Mean frame (d = 3 n_markers, marker-major: x, y, z of marker 0...).
    basis : ndarray, shape (d, rank)
        Orthonormal principal directions.
    variance_mm2 : ndarray, shape (rank,)
        Each component's variance above the noise, mm^2.
    noise_mm2 : float
        Noise variance per coordinate, mm^2 (mean discarded eigenvalue).
    rank : int
    leave_out_rms_mm : float
        RMS error of leave-out fills at this rank against the recorded
        samples, mm (includes their noise); NaN when no test could be placed.
    n_tests : int
        Leave-out runs behind that figure.
    n_frames : int
        Complete frames the subspace was fitted on.
    """

    mean_mm: FloatArray
    basis: FloatArray
    variance_mm2: FloatArray
    noise_mm2: float
    rank: int
    leave_out_rms_mm: float
    n_tests: int
    n_frames: int

    def predict(self, frames_mm: FloatArray, observed: NDArray[np.bool_]) -> FloatArray:
        """Fill unobserved coordinates of frames from the observed ones.

        Parameters
        ----------
        frames_mm : ndarray, shape (F, d)
            Frames, flattened; values where ``observed`` is False are ignored.
        observed : ndarray of bool, shape (F, d)

        Returns
        -------
        ndarray, shape (F, d)
            ``mu + U c`` with ``c`` fitted to the observed coordinates (the
            observed ones are returned as predicted too, not as given).
        """
        out = np.empty_like(frames_mm)
        if len(observed) and bool((observed == observed[0]).all()):
            # One pattern, the usual case around a gap: np.unique over rows costs more
            # than the solve.
            patterns, inverse = observed[:1], np.zeros(len(observed), dtype=np.intp)
        else:
            patterns, inverse = np.unique(observed, axis=0, return_inverse=True)
        shrink = np.diag(self.noise_mm2 / self.variance_mm2)
        for k, pat in enumerate(patterns):
            rows = np.flatnonzero(inverse.ravel() == k)
            u_o = self.basis[pat]
            x_o = frames_mm[np.ix_(rows, np.flatnonzero(pat))] - self.mean_mm[pat]
            coef = np.linalg.solve(u_o.T @ u_o + shrink, u_o.T @ x_o.T)  # (r, F_k)
            out[rows] = self.mean_mm + (self.basis @ coef).T
        return out


@dataclass(frozen=True)
class GapFill:
    """What :func:`fill_gaps_model` filled in one file.

    Parameters
    ----------
    filled_per_marker : list of int
        Samples filled per marker, layout order.
    by_method : dict
        ``"spline"`` / ``"low-rank"`` -> samples filled that way.
    """

    filled_per_marker: list[int]
    by_method: dict[str, int]


def _flat(p: FloatArray) -> FloatArray:
    return p.reshape(p.shape[0], -1)


def _fill_run(
    model: GapFillModel, flat: FloatArray, known: NDArray[np.bool_], m: int, a: int, b: int
) -> FloatArray:
    """Model fill of marker m over frames a:b, offset-corrected at both ends; (b - a, 3)."""
    n = flat.shape[0]
    cols = slice(3 * m, 3 * m + 3)
    lo, hi = max(0, a - OFFSET_FRAMES), min(n, b + OFFSET_FRAMES)
    obs = known[lo:hi].copy()
    obs[:, cols] = False
    pred = model.predict(flat[lo:hi], obs)[:, cols]
    seen = known[lo:hi, 3 * m]
    rel = np.arange(lo, hi)
    before = (rel < a) & seen
    after = (rel >= b) & seen
    recorded = flat[lo:hi, cols]
    offs: list[FloatArray] = [
        (recorded[side] - pred[side]).mean(axis=0) for side in (before, after) if side.any()
    ]
    # One side without a recorded sample: the other side's offset throughout.
    if not offs:
        offs = [np.zeros(3)]
    o_a, o_b = offs[0], offs[-1]
    frac = ((np.arange(a, b) - (a - 1)) / (b - a + 1))[:, None]
    gap = pred[a - lo : b - lo]
    out: FloatArray = gap + o_a + frac * (o_b - o_a)
    return out


def fill_gaps_model(
    positions: FloatArray,
    model: GapFillModel | None,
    rate_hz: float,
    max_gap_ms: float,
) -> tuple[FloatArray, GapFill]:
    """Fill a file's interior gaps: splines up to a few frames, the session model beyond.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        mm, NaN = missing (head coordinates for a face model). Not modified.
    model : GapFillModel or None
        The session's (:func:`fit_fill_model`); None fills every gap by spline.
    rate_hz : float
    max_gap_ms : float
        Longest gap filled, ms (rounded down to whole frames).

    Returns
    -------
    positions : ndarray, shape (n_frames, n_markers, 3)
        A filled copy; longer gaps and gaps at either end stay NaN.
    fill : GapFill
    """
    n, n_markers = positions.shape[:2]
    max_len = int(np.floor(max_gap_ms * 1e-3 * rate_hz + 1e-9))
    spline_ms = (max_len if model is None else min(max_len, SPLINE_MAX_FRAMES)) / rate_hz * 1e3
    # Splines first (short gaps), from the recorded samples only.
    out, spline_counts = fill_gaps(positions, rate_hz, spline_ms + 1e-6)
    counts = list(spline_counts)
    by_method = {"spline": int(sum(spline_counts)), "low-rank": 0}
    if model is None or max_len <= SPLINE_MAX_FRAMES:
        return out, GapFill(counts, by_method)
    flat = _flat(out).copy()
    known = np.isfinite(flat)
    fills: list[tuple[int, int, int, FloatArray]] = []
    for m in range(n_markers):
        missing = ~known[:, 3 * m]
        for a, b in _runs(missing):
            if a > 0 and b < n and (b - a) <= max_len:
                fills.append((m, a, b, _fill_run(model, flat, known, m, a, b)))
    for m, a, b, values in fills:
        out[a:b, m] = values
        counts[m] += b - a
        by_method["low-rank"] += b - a
    return out, GapFill(counts, by_method)


def fit_fill_model(
    positions: Sequence[FloatArray], *, seed: int = 0, ranks: Sequence[int] = _RANKS
) -> GapFillModel | None:
    """Fit the session's gap-filling subspace and choose its rank by a leave-out test.

    Parameters
    ----------
    positions : sequence of ndarray, shape (n_frames_i, n_markers, 3)
        The session's files (same markers), mm, NaN = missing.
    seed : int
        Seed of the leave-out runs (the choice is deterministic).
    ranks : sequence of int
        Candidate ranks; those above ``d - 3`` or a fifth of the complete
        frames are skipped.

    Returns
    -------
    GapFillModel or None
        None when there are too few complete frames (under 30) or
        dimensions for a subspace.
    """
    flats = [_flat(np.asarray(p, dtype=np.float64)) for p in positions]
    complete: list[NDArray[np.bool_]] = [np.all(np.isfinite(f), axis=1) for f in flats]
    data = np.concatenate([f[c] for f, c in zip(flats, complete, strict=True)])
    d = data.shape[1] if data.ndim == 2 else 0
    usable = [r for r in ranks if r <= d - 3 and 5 * r <= data.shape[0]]
    if data.shape[0] < 30 or not usable:
        return None
    mean = data.mean(axis=0)
    centred = data - mean
    evals, evecs = np.linalg.eigh(centred.T @ centred)
    order = np.argsort(evals)[::-1]
    var = np.maximum(evals[order], 0.0) / data.shape[0]
    evecs = evecs[:, order]
    tests = _leave_out_runs(complete, d // 3, seed)
    best: GapFillModel | None = None
    for r in usable:
        noise = max(float(var[r:].mean()), 1e-12)
        above = np.maximum(var[:r] - noise, 1e-9 * max(float(var[0]), 1e-12))
        parts = (mean, evecs[:, :r], above, noise, r)
        err = _leave_out_error(GapFillModel(*parts, float("nan"), 0, 0), flats, tests)
        cand = GapFillModel(*parts, err, len(tests), int(data.shape[0]))
        if best is None or (np.isfinite(err) and not err >= best.leave_out_rms_mm):
            best = cand
    return best


def _leave_out_runs(
    complete: Sequence[NDArray[np.bool_]], n_markers: int, seed: int
) -> list[tuple[int, int, int, int]]:
    """(file, marker, start, stop) runs inside fully recorded stretches."""
    rng = np.random.default_rng([seed, 10])
    margin = OFFSET_FRAMES
    spans = []
    for i, c in enumerate(complete):
        for a, b in _runs(c):
            if b - a >= _LEAVE_OUT_FRAMES[0] + 2 * margin:
                spans.append((i, a, b))
    if not spans:
        return []
    out = []
    for _ in range(_LEAVE_OUT_TESTS):
        i, a, b = spans[int(rng.integers(len(spans)))]
        room = b - a - 2 * margin
        length = int(rng.integers(_LEAVE_OUT_FRAMES[0], min(_LEAVE_OUT_FRAMES[1], room) + 1))
        start = int(rng.integers(a + margin, b - margin - length + 1))
        out.append((i, int(rng.integers(n_markers)), start, start + length))
    return out


def _leave_out_error(
    model: GapFillModel, flats: Sequence[FloatArray], tests: Sequence[tuple[int, int, int, int]]
) -> float:
    if not tests:
        return float("nan")
    sq, count = 0.0, 0
    for i, m, a, b in tests:
        flat = flats[i]
        known = np.isfinite(flat)
        known[a:b, 3 * m : 3 * m + 3] = False
        fill = _fill_run(model, flat, known, m, a, b)
        err = fill - flat[a:b, 3 * m : 3 * m + 3]
        sq += float(np.sum(err**2))
        count += b - a
    return float(np.sqrt(sq / count))
