"""Column subset selectors: which k markers explain the face best.

Every selector here answers the same question about the displacement matrix
A (3T x n): which k columns S should drive the others? Two objectives appear
in Lucero & Munhall (2008) and in Golub & Van Loan ch. 12:

* *independence*: a large smallest singular value σ_k(A_S), which CPQR,
  Golub-Klema-Stewart and strong RRQR pursue;
* *output error*: a small residual ‖A − A_S X‖_F over least-squares X,
  which forward selection, backward elimination and Miller's sequential
  replacement (FSSR) pursue.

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

CPQR pivots from R equal LAPACK dgeqp3 pivots on A: dgeqp3 picks, at each
step, the column with the largest norm after projecting out the chosen ones,
and those norms are the same for A and R. Only exact (or rounding-level)
ties can break differently; tests use matrices without such ties.

The selectors (names as used on the command line):

``cpqr``       Businger-Golub column pivoting (the paper's method).
``fssr``       forward selection with sequential replacement (Miller's
               ``seqrep``); ends at a subset no single swap improves.
``forward``    greedy forward selection on the residual.
``backward``   backward elimination on the residual, with rank-one
               downdates of the inverse Gram.
``gks``        Golub-Klema-Stewart: CPQR on the top-k right singular vectors.
``srrqr``      strong rank-revealing QR (Gu & Eisenstat 1996), parameter f.
``exhaustive`` branch-and-bound that certifies the optimum of either
               objective (``objective="sigma"`` or ``"residual"``).
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
from facestream.calibration.matrix import CalibrationError
from numpy.typing import NDArray

__all__ = [
    "METHODS",
    "SelectionError",
    "RankDeficientError",
    "SelectionResult",
    "triangular_factor",
    "factor_from_gram",
    "numerical_rank",
    "RANK_RTOL",
    "select",
    "select_columns",
    "sigma_min",
    "residual_fro",
    "cpqr",
    "fssr",
    "forward_selection",
    "backward_elimination",
    "gks",
    "strong_rrqr",
    "exhaustive",
]

METHODS = ("cpqr", "fssr", "forward", "backward", "gks", "srrqr", "exhaustive")

FloatArray = NDArray[np.float64]


class SelectionError(CalibrationError):
    """A selector was asked something it cannot answer (bad k, unknown method...)."""


class RankDeficientError(SelectionError):
    """A has fewer linearly independent marker columns than the k asked for."""


@dataclass(frozen=True)
class SelectionResult:
    """The outcome of one selector run.

    Parameters
    ----------
    indices : tuple of int, length k
        Selected column indices (0-based, layout order of A), in the order
        the method produced them. For CPQR-family methods the order ranks
        independence; for FSSR it is the order of the final subset's slots.
    method : str
        Selector name (one of :data:`METHODS`).
    sigma_k : float
        σ_k(A_S), smallest singular value of the selected columns (units of A).
    residual_fro : float
        ‖A − A_S X‖_F with least-squares X (units of A).
    time_s : float
        Wall time of the selection proper (R assumed given), seconds.
    details : dict
        Method-specific figures: swaps made, nodes visited, certificate...
    """

    indices: tuple[int, ...]
    method: str
    sigma_k: float
    residual_fro: float
    time_s: float
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def k(self) -> int:
        return len(self.indices)


# --------------------------------------------------------------------------- factors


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
    if not np.all(np.isfinite(a)):
        raise SelectionError("A contains NaN or infinite values; drop incomplete frames first")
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
        gram += blk.T @ blk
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
    r1_inv = sla.solve_triangular(r1, np.eye(n), check_finite=False)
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
        stacked = np.vstack([r, a[start : start + block_rows]])
        # mode='r' never forms Q; the LAPACK work is on a copy of one block.
        r = sla.qr(stacked, mode="r", check_finite=False)[0][: min(stacked.shape[0], n)]
    if r.shape[0] < n:
        r = np.vstack([r, np.zeros((n - r.shape[0], n))])
    return np.triu(r)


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


def _residual_matrix(r: FloatArray, s: list[int]) -> FloatArray:
    """(I − P_S) R, the residual of every column of R against columns S."""
    if not s:
        return r.copy()
    q, _ = np.linalg.qr(r[:, s])
    return r - q @ (q.T @ r)


def _residual_sq(r: FloatArray, s: list[int]) -> float:
    e = _residual_matrix(r, s)
    return float(np.sum(e * e))


# --------------------------------------------------------------------------- checks


def _check(r: FloatArray, k: int) -> FloatArray:
    r = np.asarray(r, dtype=np.float64)
    if r.ndim != 2:
        raise SelectionError(f"the factor R must be 2-D, got shape {r.shape}")
    n = r.shape[1]
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool):
        raise SelectionError(f"k must be an integer, got {k!r}")
    if k < 1:
        raise SelectionError(f"k must be at least 1, got {k}")
    if k > n:
        raise SelectionError(f"k={k} is larger than the number of markers n={n}")
    rank = numerical_rank(r)
    if rank < k:
        sv = np.linalg.svd(r, compute_uv=False)
        raise RankDeficientError(
            f"A has only {rank} linearly independent marker column(s) of {n}, fewer than "
            f"k={k} (singular value {rank + 1} is {sv[rank]:.3g} mm, "
            f"{sv[rank] / sv[0]:.1e} of the largest {sv[0]:.4g} mm, below the relative "
            f"tolerance {RANK_RTOL:g} for float32 marker data): choose k <= {rank} or train "
            "on sentences with more varied motion"
        )
    return r


def _drop_tol(r: FloatArray) -> float:
    """Squared column norm below which a residual column counts as zero."""
    scale = float(np.max(np.sum(r * r, axis=0))) if r.size else 0.0
    return float(scale * (max(r.shape) * np.finfo(np.float64).eps) ** 2 * 1e4)


# --------------------------------------------------------------------------- CPQR family


def _cpqr_order(r: FloatArray) -> NDArray[np.int64]:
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
    piv = _cpqr_order(vt[:k])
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
    perm = _cpqr_order(r)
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


# --------------------------------------------------------------------------- residual family


def _gain(g: FloatArray, tol: float) -> FloatArray:
    """Objective decrease from adding each column, given residual Gram G_res.

    Adding column j removes ‖G_res[:, j]‖² / G_res[j, j] from trace(G_res).
    Columns with a (numerically) zero residual give no gain.
    """
    d = np.diag(g).copy()
    ok = d > tol
    out = np.full(g.shape[0], -np.inf)
    out[ok] = np.sum(g[:, ok] * g[:, ok], axis=0) / d[ok]
    return out


def forward_selection(r: FloatArray, k: int) -> tuple[list[int], dict[str, Any]]:
    """Greedy forward selection minimising ‖A − A_S X‖_F².

    Each step adds the column with the largest gain ‖G_res e_j‖²/G_res,jj,
    where G_res = E_SᵀE_S is the Gram of the current residual; the residual
    itself is refreshed from an n x n QR, so errors do not accumulate.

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
        Method diagnostics (empty for this method).
    """
    tol = _drop_tol(r)
    s: list[int] = []
    for _ in range(k):
        e = _residual_matrix(r, s)
        gain = _gain(e.T @ e, tol)
        gain[s] = -np.inf
        s.append(int(np.argmax(gain)))
    return s, {}


def _swap_table(r: FloatArray, s: list[int], tol: float) -> tuple[FloatArray, float]:
    """Objective of every single swap of ``s``.

    Returns ``obj`` of shape (k, n) where ``obj[a, j]`` is the residual
    (squared) of ``s`` with slot a replaced by column j, and the current
    objective. Uses one k-column QR and rank-one updates of the residual
    Gram: removing slot a adds u uᵀ/c to G_res, where q is the part of
    column s[a] orthogonal to the rest, u = Rᵀq and c = ‖q‖².
    """
    n = r.shape[1]
    k = len(s)
    q, t = np.linalg.qr(r[:, s])
    e = r - q @ (q.T @ r)
    g = e.T @ e
    f0 = float(np.trace(g))
    # Column a of Q T⁻ᵀ is (up to scale) the part of r_{s[a]} orthogonal to the others.
    qa = q @ sla.solve_triangular(t, np.eye(k), trans="T")  # (n, k)
    c = np.sum(qa * qa, axis=0)  # (k,)
    u = r.T @ qa  # (n, k)   u[:, a] = Rᵀ q_a
    gu = g @ u  # (n, k)
    colnorm2 = np.sum(g * g, axis=0)  # (n,)
    gdiag = np.diag(g)
    ut = u.T  # (k, n)
    unorm2 = np.sum(u * u, axis=0)  # (k,)
    cc = c[:, None]
    num = colnorm2[None, :] + 2.0 * ut * gu.T / cc + ut * ut * unorm2[:, None] / (cc * cc)
    den = gdiag[None, :] + ut * ut / cc
    trace_wo = f0 + unorm2 / c  # objective of s without slot a
    gain = np.where(den > tol, num / np.where(den > tol, den, 1.0), -np.inf)
    obj = trace_wo[:, None] - gain
    sel = np.zeros(n, dtype=bool)
    sel[s] = True
    obj[:, sel] = np.inf  # a swap brings in an unselected column
    return obj, f0


def fssr(r: FloatArray, k: int, *, max_swaps: int = 10_000) -> tuple[list[int], dict[str, Any]]:
    """Forward selection with sequential replacement (Miller's ``seqrep``).

    Adds one column at a time by the largest residual decrease; after each
    addition, repeatedly applies the best single replacement (selected slot
    a -> unselected column j) while it lowers ‖A − A_S X‖_F², so that each
    intermediate and the final subset are 1-swap optimal. All candidate
    swaps of a pass are scored at once from one k-column QR of the n x n R
    and rank-one updates (see :func:`_swap_table`).

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``, usually
        p = n), mm; its singular values are those of A.
    k : int
        Number of columns (markers) to select, 1 <= k <= rank(A).
    max_swaps : int
        Safety bound on replacements over the whole run.

    Returns
    -------
    indices : list of int
        k column indices of A (0-based), in selection order.
    details : dict
        Method diagnostics (``swaps`` and ``passes`` of the replacement loop).
    """
    tol = _drop_tol(r)
    s: list[int] = []
    swaps = 0
    passes = 0
    for _ in range(k):
        e = _residual_matrix(r, s)
        gain = _gain(e.T @ e, tol)
        gain[s] = -np.inf
        s.append(int(np.argmax(gain)))
        while swaps < max_swaps:
            passes += 1
            obj, f0 = _swap_table(r, s, tol)
            a, j = np.unravel_index(int(np.argmin(obj)), obj.shape)
            # Relative margin: a tie or a rounding-level gain is not an improvement.
            if not obj[a, j] < f0 - 1e-10 * max(f0, 1e-300):
                break
            s[int(a)] = int(j)
            swaps += 1
    return s, {"swaps": swaps, "passes": passes}


def backward_elimination(r: FloatArray, k: int) -> tuple[list[int], dict[str, Any]]:
    """Backward elimination on ‖A − A_S X‖_F², from all columns down to k.

    Removing column i of S raises the objective by ‖G_{:,S} H e_i‖² / H_ii
    with H = G_SS⁻¹. The inverse is downdated after each removal by the
    rank-one Schur formula H' = H_{-i,-i} − H_{-i,i} H_{i,-i} / H_ii instead of
    being refactored. Columns that are numerically dependent on the rest
    (when A has rank < n) cost nothing to remove and go first, in reverse
    CPQR order. The result is returned in the order of the remaining
    columns' original indices; ``details["removed"]`` lists the removals.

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
        Method diagnostics (``removed``, the columns in removal order).
    """
    n = r.shape[1]
    rank = numerical_rank(r)
    removed: list[int] = []
    s = list(range(n))
    if rank < n:
        order = _cpqr_order(r)
        dependent = [int(i) for i in order[rank:]][::-1]
        for i in dependent:
            if len(s) == k:
                break
            s.remove(i)
            removed.append(i)
    g = r.T @ r
    # H from a QR of the kept columns rather than inverting G: better conditioned.
    t = np.linalg.qr(r[:, s], mode="r")
    t_inv = sla.solve_triangular(t, np.eye(len(s)))
    h = t_inv @ t_inv.T
    while len(s) > k:
        w = g[:, s] @ h  # (n, |S|)
        cost = np.sum(w * w, axis=0) / np.diag(h)
        a = int(np.argmin(cost))
        removed.append(s[a])
        keep = [x for x in range(len(s)) if x != a]
        h = h[np.ix_(keep, keep)] - np.outer(h[keep, a], h[a, keep]) / h[a, a]
        s = [s[x] for x in keep]
    return s, {"removed": removed}


# --------------------------------------------------------------------------- exhaustive


def exhaustive(
    r: FloatArray,
    k: int,
    *,
    objective: str = "sigma",
    max_nodes: int = 2_000_000,
    progress: Callable[[int], None] | None = None,
) -> tuple[list[int], dict[str, Any]]:
    """Branch-and-bound over column subsets, certifying the optimum.

    ``objective="sigma"`` maximises σ_k(A_S). Adding a column can only lower
    the smallest singular value (interlacing), so a partial subset whose
    σ_min is already no better than the incumbent is cut.

    ``objective="residual"`` minimises ‖A − A_S X‖_F. Adding columns can only
    lower the residual, so the residual of a partial subset joined with
    *all* its remaining candidates bounds every completion from below.

    The incumbent starts from strong RRQR (sigma) or FSSR (residual).
    Subsets are visited in increasing index order, each once.

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``, usually
        p = n), mm; its singular values are those of A.
    k : int
        Number of columns (markers) to select, 1 <= k <= rank(A).
    objective : {"sigma", "residual"}
    max_nodes : int
        Node budget; exceeding it raises rather than returning an uncertified subset.
    progress : callable, optional
        Called with the node count now and then.

    Returns
    -------
    indices : list of int
        k column indices of A (0-based), in selection order.
    details : dict
        Method diagnostics (``objective``, ``nodes`` visited, the certified
        ``optimum`` in mm, ``certified``).

    Raises
    ------
    SelectionError
        Unknown objective, or more than ``max_nodes`` subsets visited
        before the search closed (the message says how far it got).
    """
    if objective not in ("sigma", "residual"):
        raise SelectionError(
            f"exhaustive objective must be 'sigma' or 'residual', got {objective!r}"
        )
    n = r.shape[1]
    if objective == "sigma":
        start, _ = strong_rrqr(r, k)
        best_val = sigma_min(r, start)
    else:
        start, _ = fssr(r, k)
        best_val = -residual_fro(r, start)
    best = sorted(start)
    nodes = 0
    # Best-first on the bound: (−bound, subset). Values are "higher is better".
    heap: list[tuple[float, tuple[int, ...]]] = [(-math.inf, ())]
    while heap:
        neg_bound, part = heapq.heappop(heap)
        if -neg_bound <= best_val and part:
            continue
        last = part[-1] if part else -1
        need = k - len(part)
        for j in range(last + 1, n - need + 1):
            nodes += 1
            if nodes > max_nodes:
                raise SelectionError(
                    f"exhaustive search (objective {objective}) for k={k} of n={n} visited "
                    f"{max_nodes} subsets without closing; use k <= 4 or raise max_nodes"
                )
            if progress is not None and nodes % 10_000 == 0:
                progress(nodes)
            cand = (*part, j)
            if objective == "sigma":
                val = sigma_min(r, cand)
                bound = val
            else:
                rest = list(range(j + 1, n))
                if len(cand) == k:
                    val = -residual_fro(r, cand)
                    bound = val
                else:
                    val = -math.inf
                    bound = -residual_fro(r, list(cand) + rest)
            if len(cand) == k:
                if val > best_val:
                    best_val, best = val, list(cand)
            elif bound > best_val:
                heapq.heappush(heap, (-bound, cand))
    value = best_val if objective == "sigma" else -best_val
    return best, {"objective": objective, "nodes": nodes, "optimum": value, "certified": True}


# --------------------------------------------------------------------------- front door

_SELECTORS: dict[str, Callable[..., tuple[list[int], dict[str, Any]]]] = {
    "cpqr": cpqr,
    "fssr": fssr,
    "forward": forward_selection,
    "backward": backward_elimination,
    "gks": gks,
    "srrqr": strong_rrqr,
    "exhaustive": exhaustive,
}


def select(method: str, r: FloatArray, k: int, **params: Any) -> SelectionResult:
    """Run one selector on the factor R of A and score its subset.

    Parameters
    ----------
    method : str
        One of :data:`METHODS`.
    r : ndarray, shape (p, n)
        Any factor with RᵀR = AᵀA, normally :func:`triangular_factor` (n x n).
        Passing A itself works but is slow.
    k : int
        Number of columns to select, 1 <= k <= rank(A).
    **params
        Method parameters: ``f`` (srrqr), ``objective`` and ``max_nodes``
        (exhaustive), ``max_swaps`` (fssr, srrqr).

    Returns
    -------
    SelectionResult

    Raises
    ------
    SelectionError
        Unknown method or parameter, k out of range.
    RankDeficientError
        rank(A) < k.

    Examples
    --------
    >>> import numpy as np
    >>> a = np.random.default_rng(1).normal(size=(60, 6))
    >>> res = select("cpqr", triangular_factor(a), 3)
    >>> res.k, res.method
    (3, 'cpqr')
    """
    try:
        fn = _SELECTORS[method]
    except KeyError:
        raise SelectionError(
            f"unknown selection method {method!r}; choose one of {', '.join(METHODS)}"
        ) from None
    r = _check(r, k)
    t0 = time.perf_counter()
    try:
        idx, details = fn(r, int(k), **params)
    except TypeError as exc:
        raise SelectionError(f"method {method!r}: bad parameter ({exc})") from None
    elapsed = time.perf_counter() - t0
    return SelectionResult(
        indices=tuple(int(i) for i in idx),
        method=method,
        sigma_k=sigma_min(r, idx),
        residual_fro=residual_fro(r, idx),
        time_s=elapsed,
        details=details,
    )


def select_columns(a: FloatArray, k: int, method: str = "cpqr", **params: Any) -> SelectionResult:
    """Convenience: factor A (TSQR) and run :func:`select`.

    Parameters
    ----------
    a : ndarray, shape (3T, n)
        The displacement matrix, mm.
    k : int
        Number of columns to select.
    method : str
        One of ``METHODS``.
    **params
        Passed to :func:`select`.

    Returns
    -------
    SelectionResult
    """
    return select(method, triangular_factor(a), k, **params)
