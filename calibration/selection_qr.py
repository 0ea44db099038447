"""The CPQR family of selectors: independence of the selected columns.

These selectors pursue a large smallest singular value σ_k(A_S):
:func:`cpqr` (Businger-Golub column pivoting, the paper's method),
:func:`gks` (Golub-Klema-Stewart: CPQR on the top-k right singular vectors)
and :func:`strong_rrqr` (Gu & Eisenstat's strong rank-revealing QR). All of
them run on the n x n factor R of :mod:`facestream.calibration.selection_factor`.

CPQR pivots from R equal LAPACK dgeqp3 pivots on A: dgeqp3 picks, at each
step, the column with the largest norm after projecting out the chosen ones,
and those norms are the same for A and R. Only exact (or rounding-level)
ties can break differently; tests use matrices without such ties.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg as sla
from facestream.calibration.selection_factor import FloatArray, SelectionError
from numpy.typing import NDArray

__all__ = ["cpqr", "cpqr_order", "gks", "strong_rrqr"]


def cpqr_order(r: FloatArray) -> NDArray[np.int64]:
    """Full CPQR (dgeqp3) pivot order of a matrix."""
    _, piv = sla.qr(r, mode="r", pivoting=True, check_finite=False)
    return np.asarray(piv, dtype=np.int64)


def cpqr(r: FloatArray, k: int) -> tuple[list[int], dict[str, Any]]:
    """Column-pivoted QR (Businger-Golub, LAPACK dgeqp3) on the n x n R.

    Returns the first k pivots and, in ``details["r_diag"]``, the |R| diagonal
    of the pivoted factor (used by the gap rule for k).

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``, usually
        p = n), mm; its singular values are those of A.
    k : int
        Number of columns (markers) to select, 1 <= k <= rank(A).

    Returns
    -------
    indices : list of int
        The first k pivots (0-based columns of A), in pivot order.
    details : dict
        ``r_diag``: |diag R| of the pivoted factor, all n, mm.
    """
    rp, piv = sla.qr(r, mode="r", pivoting=True, check_finite=False)
    diag = np.abs(np.diag(rp))
    return [int(i) for i in piv[:k]], {"r_diag": [float(d) for d in diag]}


def gks(r: FloatArray, k: int) -> tuple[list[int], dict[str, Any]]:
    """Golub-Klema-Stewart subset selection.

    SVD of R (same right singular vectors as A), then CPQR on V_kᵀ (k x n):
    the k columns that best span the dominant k-dimensional right subspace.

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``, usually
        p = n), mm; its singular values are those of A.
    k : int
        Number of columns (markers) to select, 1 <= k <= rank(A).

    Returns
    -------
    indices : list of int
        k column indices of A (0-based), in selection order.
    details : dict
        Method diagnostics (``singular_values``: the first k + 1 of R, mm).
    """
    _, s, vt = np.linalg.svd(r)
    piv = cpqr_order(vt[:k])
    return [int(i) for i in piv[:k]], {"singular_values": [float(v) for v in s[: k + 1]]}


def strong_rrqr(r: FloatArray, k: int, *, f: float = 2.0, max_swaps: int = 1000) -> tuple[
    list[int], dict[str, Any]
]:
    """Strong rank-revealing QR (Gu & Eisenstat 1996, Algorithm 4).

    Start from CPQR. With the pivoted factor partitioned as
    [[R11, R12], [0, R22]] (R11 k x k), swap selected column i with
    unselected column j while

        ρ_ij = (R11⁻¹R12)_ij² + (γ_j(R22) / ω_i(R11))² > f²,

    where γ_j is the 2-norm of column j of R22 and ω_i = 1 / ‖row i of
    R11⁻¹‖. Each swap multiplies |det R11| by √ρ_ij > f, so the loop ends;
    afterwards |R11⁻¹R12|_ij ≤ f for all i, j and σ_k is within a factor
    √(1 + f² k (n − k)) of σ_k(A).

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``), mm.
    k : int
        Number of columns (markers) to select, 1 <= k <= rank(A).
    f : float
        Must be > 1. Larger f means fewer swaps and weaker bounds.
    max_swaps : int
        Safety bound on the number of swaps.

    Returns
    -------
    indices : list of int
        k column indices of A (0-based): the final R11 columns, in pivot order.
    details : dict
        ``f``, the number of ``swaps`` and ``max_rho``, the largest √ρ_ij left (≤ f).
    """
    if not f > 1.0:
        raise SelectionError(f"strong RRQR needs f > 1, got {f}")
    n = r.shape[1]
    perm = cpqr_order(r)
    swaps = 0
    rho_max = 0.0
    while True:
        t: FloatArray = np.asarray(np.linalg.qr(r[:, perm], mode="r"))
        if k == n:
            break
        r11, r12, r22 = t[:k, :k], t[:k, k:], t[k:, k:]
        r11_inv = sla.solve_triangular(r11, np.eye(k))
        b = r11_inv @ r12  # (k, n-k)
        gamma = np.linalg.norm(r22, axis=0)  # (n-k,)
        inv_omega = np.linalg.norm(r11_inv, axis=1)  # 1/ω_i = ‖row i of R11⁻¹‖
        rho = b * b + np.outer(inv_omega, gamma) ** 2
        i, j = np.unravel_index(int(np.argmax(rho)), rho.shape)
        rho_max = float(np.sqrt(rho[i, j]))
        if rho_max <= f or swaps >= max_swaps:
            break
        perm[[i, k + j]] = perm[[k + j, i]]
        swaps += 1
    return [int(p) for p in perm[:k]], {"f": f, "swaps": swaps, "max_rho": rho_max}
