"""The factor R that stands in for A, and what the selectors read off it.

The cost trick. Both objectives depend on A only through its Gram matrix
AᵀA. An unpivoted QR A = QR gives an n x n triangular R with RᵀR = AᵀA, so
R can stand in for A everywhere: σ(A_S) = σ(R_S), and the residual of every
column is preserved because Q has orthonormal columns. We compute R once, over
row blocks (memory bounded by one block plus a few n x n matrices), by
Cholesky-QR (BLAS-3, fast; a second pass when A is not well conditioned)
or TSQR (Householder, for ill-conditioned A), then run every selector on
the n x n R. For the face (3T ≈ 32,400, n = 57) this turns each selector
into microseconds-to-milliseconds of n x n algebra, instead of pivoting or
solving against 32,400 rows; PySensors' default QR path, by contrast, forms
an m x m Q and runs out of memory on this A.

Why R rather than the Gram. AᵀA squares the condition number, and face
columns are strongly correlated. R carries the same information with the
conditioning of A. A Gram route is still offered (:func:`factor_from_gram`)
for callers that only hold AᵀA; it pivots its Cholesky to survive
semidefinite input.

This module holds the factor (:func:`triangular_factor`,
:func:`factor_from_gram`), the numerical rank of A read off R
(:func:`numerical_rank`, :data:`RANK_RTOL`) and the two scores of a column
subset S, both computed on R: :func:`sigma_min` (σ_k(A_S)) and
:func:`residual_fro` (‖A − A_S X‖_F). The selectors' errors live here too, at
the bottom of the selection modules, so that each of them can raise them;
:mod:`facestream.calibration.selection` re-exports all of it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg as sla
from facestream.calibration.matrix import CalibrationError
from numpy.typing import NDArray

__all__ = [
    "FloatArray",
    "RANK_RTOL",
    "RankDeficientError",
    "SelectionError",
    "factor_from_gram",
    "inv_upper",
    "numerical_rank",
    "residual_fro",
    "residual_matrix",
    "sigma_min",
    "triangular_factor",
]

FloatArray = NDArray[np.float64]


class SelectionError(CalibrationError):
    """A selector was asked something it cannot answer (bad k, unknown method...)."""


class RankDeficientError(SelectionError):
    """A has fewer linearly independent marker columns than the k asked for."""


def triangular_factor(
    a: FloatArray, *, block_rows: int = 8192, algorithm: str = "auto"
) -> FloatArray:
    """The n x n triangular factor R of an unpivoted QR of A.

    Three algorithms, all reading A in row blocks so that extra memory is
    about ``block_rows * n`` doubles plus a few n x n matrices, whatever m:

    ``"cholqr"``
        Cholesky-QR: R = chol(AᵀA), one BLAS-3 pass over A. Its relative
        error is about cond(A)² · eps, so it is used only when that is tiny.
    ``"cholqr2"``
        Cholesky-QR twice (Fukaya et al. 2014): R1 = chol(AᵀA), then
        R2 = chol((A R1⁻¹)ᵀ(A R1⁻¹)) and R = R2 R1. A second pass restores
        Householder accuracy provided cond(A) stays well below 1/√eps ≈ 7e7.
    ``"tsqr"``
        Householder QR of stacked [R; next block] (TSQR). Backward stable for
        any conditioning, and the slowest (Householder is BLAS-2 heavy).
    ``"auto"`` (default)
        Form R1 = chol(AᵀA) and estimate cond(R1) = cond(A): keep R1 if it is
        below 1e3 (error ≲ 1e-10 relative), take the second CholQR pass up to
        1e6, and use TSQR beyond that or when the Cholesky fails. Face data
        (cond ≈ 1e2) take the first branch.

    Parameters
    ----------
    a : ndarray, shape (m, n)
        The data matrix (mm). Not modified.
    block_rows : int
        Rows per block.
    algorithm : {"auto", "cholqr", "cholqr2", "tsqr"}

    Returns
    -------
    ndarray, shape (n, n)
        Upper triangular R with RᵀR = AᵀA. If m < n it is padded with zero
        rows to n x n (still RᵀR = AᵀA).

    Examples
    --------
    >>> import numpy as np
    >>> a = np.random.default_rng(0).normal(size=(100, 4))
    >>> r = triangular_factor(a, block_rows=16)
    >>> bool(np.allclose(r.T @ r, a.T @ a))
    True
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise SelectionError(f"A must be 2-D, got shape {a.shape}")
    # Finiteness is checked per block inside the passes (no m x n boolean array):
    # a NaN or inf anywhere in A makes the Gram's diagonal non-finite.
    if algorithm not in ("auto", "cholqr", "cholqr2", "tsqr"):
        raise SelectionError(f"unknown factor algorithm {algorithm!r}")
    m, n = a.shape
    block_rows = max(int(block_rows), n + 1)
    if algorithm != "tsqr" and m >= n:
        r = _cholqr(a, block_rows, algorithm)
        if r is not None:
            return r
    return _tsqr(a, block_rows)


def _cholqr(a: FloatArray, block_rows: int, algorithm: str) -> FloatArray | None:
    strict = algorithm != "auto"
    m, n = a.shape
    gram = np.zeros((n, n))
    for start in range(0, m, block_rows):
        blk = a[start : start + block_rows]
        gram += blk.T @ blk  # same buffer: numpy calls dsyrk
    if not np.all(np.isfinite(np.diag(gram))):
        _raise_not_finite(a, block_rows)
    try:
        r1 = sla.cholesky(gram, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        if strict:
            raise SelectionError("CholQR2: AᵀA is not positive definite; use tsqr") from None
        return None
    cond = float(np.linalg.cond(r1)) if np.all(np.diag(r1) > 0) else math.inf
    if algorithm == "cholqr" or (algorithm == "auto" and cond <= 1e3):
        one: FloatArray = np.triu(r1)
        return one
    if not strict and cond > 1e6:
        return None
    # With cond(R1) <= 1e6 its explicit inverse is accurate enough, and a GEMM per
    # block is much faster than a triangular solve against a transposed block.
    r1_inv = inv_upper(r1)
    gram2 = np.zeros((n, n))
    for start in range(0, m, block_rows):
        y = a[start : start + block_rows] @ r1_inv
        gram2 += y.T @ y
    try:
        r2 = sla.cholesky(gram2, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        if strict:
            raise SelectionError("CholQR2: second Cholesky failed; use tsqr") from None
        return None
    out: FloatArray = np.triu(r2 @ r1)
    return out


def _tsqr(a: FloatArray, block_rows: int) -> FloatArray:
    m, n = a.shape
    r = np.zeros((0, n))
    for start in range(0, m, block_rows):
        if not np.isfinite(a[start : start + block_rows]).all():
            _raise_not_finite(a, block_rows)
        stacked = np.vstack([r, a[start : start + block_rows]])
        # mode='r' never forms Q; the LAPACK work is on a copy of one block.
        r = sla.qr(stacked, mode="r", check_finite=False)[0][: min(stacked.shape[0], n)]
    if r.shape[0] < n:
        r = np.vstack([r, np.zeros((n - r.shape[0], n))])
    return np.triu(r)


def _raise_not_finite(a: FloatArray, block_rows: int) -> None:
    """Name the first row of A that is not finite (the error path only: one block at a time)."""
    for start in range(0, a.shape[0], block_rows):
        bad = ~np.isfinite(a[start : start + block_rows]).all(axis=1)
        if bad.any():
            row = start + int(np.argmax(bad))
            raise SelectionError(
                f"A contains NaN or infinite values (first at row {row}); "
                "drop incomplete frames first"
            )
    raise SelectionError("A holds values too large to square (|value| > 1e154 mm)")


def factor_from_gram(gram: FloatArray) -> FloatArray:
    """A square factor F with FᵀF = G from a Gram matrix (pivoted Cholesky).

    The pivoted Cholesky (LAPACK dpstrf) tolerates positive semidefinite G.
    The result is triangular only up to the column permutation; selectors
    need only FᵀF = G. Prefer :func:`triangular_factor` on A when A is at
    hand: forming G squares the condition number.

    Parameters
    ----------
    gram : ndarray, shape (n, n)
        Symmetric positive semidefinite AᵀA (mm²).

    Returns
    -------
    ndarray, shape (n, n)
    """
    g = np.asarray(gram, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] != g.shape[1]:
        raise SelectionError(f"a Gram matrix must be square, got shape {g.shape}")
    if not np.allclose(g, g.T, rtol=1e-10, atol=1e-12 * max(1.0, float(np.abs(g).max()))):
        raise SelectionError("the Gram matrix is not symmetric")
    n = g.shape[0]
    c, piv, rank, info = sla.lapack.dpstrf(g, lower=0, tol=-1.0)
    if info < 0:
        raise SelectionError(f"pivoted Cholesky failed (LAPACK info {info})")
    u = np.triu(c)
    u[rank:, :] = 0.0
    perm = np.asarray(piv, dtype=np.int64) - 1
    f = np.zeros((n, n))
    f[:, perm] = u  # G[perm][:, perm] = UᵀU  =>  G = FᵀF with F[:, perm] = U
    return f


#: Relative tolerance (to σ_max) of the numerical rank. C3D stores float32
#: coordinates: a position of magnitude P carries a rounding error up to
#: P · 2⁻²⁴ ≈ 6e-8 · P. A column that is an exact combination of others
#: before storage therefore keeps a spurious independent part after it:
#: measured on a rank-6 57-marker set written with ``write_c3d`` and read
#: back, σ_7/σ_1 is 4e-7 in head coordinates and 5e-6 with a 1.5 m lab
#: offset (positions ~300x the displacements). The float64 rule
#: max(shape) · eps · σ_max (≈ 1e-14) counts that rounding as rank. 1e-5
#: (≈ 170 float32 eps) sits above both, and far below the σ_10/σ_1 ≈ 0.03
#: of facial data (the paper's 92 mm against ~3000 mm) or the ~1e-4 that
#: 0.1 mm marker noise alone gives. Data that rounds worse (offsets of many
#: metres) should be moved near the origin, or pass ``rtol``.
RANK_RTOL = 1e-5


def numerical_rank(r: FloatArray, *, rtol: float | None = None) -> int:
    """Numerical rank of A from its factor R: singular values above ``rtol · σ_max``.

    Parameters
    ----------
    r : ndarray, shape (p, n)
        A factor of A (``RᵀR = AᵀA``), or A itself, mm.
    rtol : float, optional
        Relative tolerance; default ``RANK_RTOL`` (1e-5), chosen for float32
        C3D storage (see its comment), not float64 round-off.

    Returns
    -------
    int
        The number of singular values of R above ``rtol · σ_max``.
    """
    s = np.linalg.svd(r, compute_uv=False)
    if s.size == 0 or s[0] == 0.0:
        return 0
    tol = (RANK_RTOL if rtol is None else rtol) * s[0]
    return int(np.count_nonzero(s > tol))


def sigma_min(r: FloatArray, indices: Sequence[int]) -> float:
    """σ_k of the selected columns, from R (equal to σ_k(A_S)).

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``, usually
        p = n), mm; its singular values are those of A.
    indices : sequence of int
        Selected columns S.

    Returns
    -------
    float
        The smallest singular value of A_S, mm (0 for an empty S).
    """
    if len(indices) == 0:
        return 0.0
    return float(np.linalg.svd(r[:, list(indices)], compute_uv=False)[-1])


def inv_upper(t: FloatArray) -> FloatArray:
    """The inverse of an upper-triangular matrix.

    numpy's LU solve rather than ``scipy.linalg.solve_triangular``: on an upper
    triangle partial pivoting never swaps rows, so this is plain back
    substitution, while scipy's bundled OpenBLAS dtrsm took 11 ms for a 10 x 10
    triangle on this 2-core machine with its cores busy (its threads contend)
    against 8 µs for numpy's, and FSSR calls it once per swap pass.

    Parameters
    ----------
    t : ndarray, shape (k, k)
        Upper triangular (entries below the diagonal are ignored), nonsingular.

    Returns
    -------
    ndarray, shape (k, k)
    """
    out: FloatArray = np.asarray(np.linalg.inv(np.triu(t)), dtype=np.float64)
    return out


def residual_fro(r: FloatArray, indices: Sequence[int]) -> float:
    """‖A − A_S X‖_F with least-squares X, computed on R.

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``, usually
        p = n), mm; its singular values are those of A.
    indices : sequence of int
        Selected columns S.

    Returns
    -------
    float
        min_X ‖A − A_S X‖_F, mm.
    """
    return math.sqrt(max(_residual_sq(r, list(indices)), 0.0))


def residual_matrix(r: FloatArray, s: list[int]) -> FloatArray:
    """(I − P_S) R, the residual of every column of R against columns S."""
    if not s:
        return r.copy()
    q, _ = np.linalg.qr(r[:, s])
    out: FloatArray = r - q @ (q.T @ r)
    return out


def _residual_sq(r: FloatArray, s: list[int]) -> float:
    e = residual_matrix(r, s)
    return float(np.sum(e * e))
