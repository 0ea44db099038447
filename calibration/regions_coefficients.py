"""The coefficients of the region model and its reconstruction error, from R.

Everything after the one pass over A runs on the n x n factor R
(RᵀR = AᵀA): the coefficients solve R_S C ≈ R, and the residual of each
column of A has the norm of the corresponding column of R − R_S C. The
error metrics per marker and the whole error-against-k curve therefore cost
n x n algebra only, for training and held-out sentences alike.

Error metrics (mm). For marker j over T frames, the RMS reconstruction error
is √(Σ_t ‖p̂_j(t) − p_j(t)‖² / T), the 3-D distance between reconstructed and
measured positions; the overall figure pools all markers, selected ones
(error zero) included: √(‖A − A_S C‖²_F / (T n)).

:func:`fit_coefficients` solves for C with ``C[:, S] = I``; :func:`rms_errors`
gives the overall and per-marker RMS error of a model on any factor R.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = ["fit_coefficients", "rms_errors"]

FloatArray = NDArray[np.float64]


def fit_coefficients(r: FloatArray, indices: Sequence[int]) -> FloatArray:
    """Least-squares coefficients C (k x n) with C[:, S] = I, from R.

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Factor of A (RᵀR = AᵀA).
    indices : sequence of int, length k
        Selected columns S in order; row i of C belongs to ``indices[i]``.
    """
    s = list(indices)
    sol = np.linalg.lstsq(r[:, s], r, rcond=None)[0]
    c: FloatArray = np.asarray(sol, dtype=np.float64)
    # A selected marker reproduces itself exactly, not to rounding.
    c[:, s] = np.eye(len(s))
    return c


def rms_errors(
    r: FloatArray, n_frames: int, indices: Sequence[int], coefficients: FloatArray
) -> tuple[float, FloatArray]:
    """Overall and per-marker RMS reconstruction error (mm) from R.

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Factor of the (training or held-out) matrix A.
    n_frames : int
        T, the frames behind A (A has 3T rows).
    indices, coefficients
        The model.

    Returns
    -------
    overall_mm : float
    per_marker_mm : ndarray, shape (n,)
    """
    e = r - r[:, list(indices)] @ coefficients
    col2 = np.sum(e * e, axis=0)
    per = np.sqrt(col2 / max(n_frames, 1))
    overall = math.sqrt(float(col2.sum()) / max(n_frames * r.shape[1], 1))
    return overall, per
