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
from facestream.calibration.selection_constraints import SelectionConstraints, pick_or_raise
from facestream.calibration.selection_factor import FloatArray, SelectionError, inv_upper
from numpy.typing import NDArray

__all__ = ["constrained_pivots", "cpqr", "cpqr_order", "gks", "strong_rrqr"]


def _active(constraints: SelectionConstraints | None) -> SelectionConstraints | None:
    """The constraints when they constrain anything (the plain paths stay LAPACK's)."""
    return None if constraints is None or constraints.trivial else constraints


def constrained_pivots(
    m: FloatArray, k: int, cons: SelectionConstraints
) -> tuple[list[int], list[float]]:
    """Column pivoting on M within constraints: the included columns first, then
    at each step the largest projected column that keeps the subset completable.

    Without constraints this is Businger-Golub pivoting (dgeqp3's choice); it is
    done here by Gram-Schmidt on the n x n M because LAPACK cannot be told which
    pivots are allowed. Returns the pivots and the |R| diagonal at each pick.
    """
    n = m.shape[1]
    e = np.array(m, dtype=np.float64, copy=True)
    s: list[int] = []
    diag: list[float] = []
    for step in range(k):
        norms = np.sum(e * e, axis=0)
        if step < len(cons.include):
            j = cons.include[step]
        else:
            norms_free = norms.copy()
            norms_free[s] = -np.inf
            j = pick_or_raise(cons, s, np.argsort(-norms_free, kind="stable"), k, n)
        nj = float(np.sqrt(norms[j]))
        diag.append(nj)
        s.append(int(j))
        if nj > 0:
            q = e[:, j] / nj
            e -= np.outer(q, q @ e)
    return s, diag


def cpqr_order(r: FloatArray) -> NDArray[np.int64]:
    """Full CPQR (dgeqp3) pivot order of a matrix."""
    _, piv = sla.qr(r, mode="r", pivoting=True, check_finite=False)
    return np.asarray(piv, dtype=np.int64)


def cpqr(
    r: FloatArray, k: int, *, constraints: SelectionConstraints | None = None
) -> tuple[list[int], dict[str, Any]]:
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
    constraints : SelectionConstraints, optional
        Pivot within them (:func:`constrained_pivots`).

    Returns
    -------
    indices : list of int
        The first k pivots (0-based columns of A), in pivot order.
    details : dict
        ``r_diag``: |diag R| of the pivoted factor, all n, mm (the k picked
        under constraints).
    """
    cons = _active(constraints)
    if cons is not None:
        s, diag_c = constrained_pivots(r, k, cons)
        return s, {"r_diag": diag_c}
    rp, piv = sla.qr(r, mode="r", pivoting=True, check_finite=False)
    diag = np.abs(np.diag(rp))
    return [int(i) for i in piv[:k]], {"r_diag": [float(d) for d in diag]}


def gks(
    r: FloatArray, k: int, *, constraints: SelectionConstraints | None = None
) -> tuple[list[int], dict[str, Any]]:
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
    sv = {"singular_values": [float(v) for v in s[: k + 1]]}
    cons = _active(constraints)
    if cons is not None:
        return constrained_pivots(vt[:k], k, cons)[0], sv
    piv = cpqr_order(vt[:k])
    return [int(i) for i in piv[:k]], sv


def strong_rrqr(
    r: FloatArray,
    k: int,
    *,
    f: float = 2.0,
    max_swaps: int = 1000,
    constraints: SelectionConstraints | None = None,
) -> tuple[list[int], dict[str, Any]]:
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
    constraints : SelectionConstraints, optional
        Start from the constrained CPQR and make only swaps that keep the
        subset feasible (included columns stay).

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
    cons = _active(constraints)
    if cons is None:
        perm = cpqr_order(r)
    else:
        first = constrained_pivots(r, k, cons)[0]
        perm = np.asarray(first + [c for c in range(n) if c not in set(first)], dtype=np.int64)
    swaps = 0
    rho_max = 0.0
    while True:
        t: FloatArray = np.asarray(np.linalg.qr(r[:, perm], mode="r"))
        if k == n:
            break
        r11, r12, r22 = t[:k, :k], t[:k, k:], t[k:, k:]
        r11_inv = inv_upper(r11)
        b = r11_inv @ r12  # (k, n-k)
        gamma = np.linalg.norm(r22, axis=0)  # (n-k,)
        inv_omega = np.linalg.norm(r11_inv, axis=1)  # 1/ω_i = ‖row i of R11⁻¹‖
        rho = b * b + np.outer(inv_omega, gamma) ** 2
        if cons is None:
            i, j = (int(v) for v in np.unravel_index(int(np.argmax(rho)), rho.shape))
        else:
            i, j = _feasible_swap(rho, perm, k, f, cons)
        rho_max = float(np.sqrt(rho[i, j])) if i >= 0 else 0.0
        if rho_max <= f or swaps >= max_swaps:
            break
        perm[[i, k + j]] = perm[[k + j, i]]
        swaps += 1
    return [int(p) for p in perm[:k]], {"f": f, "swaps": swaps, "max_rho": rho_max}


def _feasible_swap(
    rho: FloatArray, perm: NDArray[np.int64], k: int, f: float, cons: SelectionConstraints
) -> tuple[int, int]:
    """The largest ρ_ij above f² whose swap keeps the subset feasible, or (−1, −1)."""
    n = perm.size
    inc = set(cons.include)
    sel = [int(p) for p in perm[:k]]
    for flat in np.argsort(-rho, axis=None, kind="stable"):
        i, j = (int(v) for v in np.unravel_index(int(flat), rho.shape))
        if rho[i, j] <= f * f:
            break
        if sel[i] in inc:
            continue
        t = list(sel)
        t[i] = int(perm[k + j])
        if cons.feasible(t, n):
            return i, j
    return -1, -1
