"""Column subset selectors: which k markers explain the face best.

Every selector here answers the same question about the displacement matrix
A (3T x n): which k columns S should drive the others? Two objectives appear
in Lucero & Munhall (2008) and in Golub & Van Loan ch. 12:

* *independence*: a large smallest singular value σ_k(A_S), which CPQR,
  Golub-Klema-Stewart and strong RRQR pursue;
* *output error*: a small residual ‖A − A_S X‖_F over least-squares X,
  which forward selection, backward elimination and Miller's sequential
  replacement (FSSR) pursue.

The cost trick: both objectives depend on A only through AᵀA, so every
selector runs on the n x n triangular factor R of A (RᵀR = AᵀA), computed
once in row blocks (:mod:`facestream.calibration.selection_factor` says how
and why R rather than the Gram).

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
               objective (``objective="sigma"`` or ``"residual"``); small k.
``optimal``    the certified best subset at k = 10 and beyond: Ky Fan bounds
               on the Gram, a time budget and a certified gap when it runs
               out, ``nbest`` best subsets (residual or sigma objective).

Constraints. Every selector takes ``constraints=``, one
:class:`~facestream.calibration.selection_constraints.SelectionConstraints`
(include / exclude markers, region quotas, a minimum spacing, per-marker
costs); :func:`select` checks that they can be met at k before running and
that the subset meets them after.

Modules. This one is the front door: :func:`select` runs any selector by
name and scores its subset in a :class:`SelectionResult`, and every name of
``__all__`` is importable from here. The factor, rank, scores and errors are in
:mod:`facestream.calibration.selection_factor`, the CPQR family in
:mod:`facestream.calibration.selection_qr`, the residual family in
:mod:`facestream.calibration.selection_residual`, the branch-and-bounds in
:mod:`facestream.calibration.selection_exhaustive` and
:mod:`facestream.calibration.selection_optimal` (σ_k in
:mod:`facestream.calibration.selection_optimal_sigma`) and the constraints in
:mod:`facestream.calibration.selection_constraints`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from facestream.calibration.selection_constraints import RegionQuota, SelectionConstraints
from facestream.calibration.selection_exhaustive import estimate_nodes, exhaustive
from facestream.calibration.selection_factor import (
    RANK_RTOL,
    FloatArray,
    RankDeficientError,
    SelectionError,
    factor_from_gram,
    numerical_rank,
    residual_fro,
    sigma_min,
    triangular_factor,
)
from facestream.calibration.selection_optimal import optimal
from facestream.calibration.selection_qr import cpqr, gks, strong_rrqr
from facestream.calibration.selection_residual import (
    backward_elimination,
    forward_selection,
    fssr,
)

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
    "estimate_nodes",
    "optimal",
    "RegionQuota",
    "SelectionConstraints",
]

METHODS = ("cpqr", "fssr", "forward", "backward", "gks", "srrqr", "exhaustive", "optimal")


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


# --------------------------------------------------------------------------- front door

_SELECTORS: dict[str, Callable[..., tuple[list[int], dict[str, Any]]]] = {
    "cpqr": cpqr,
    "fssr": fssr,
    "forward": forward_selection,
    "backward": backward_elimination,
    "gks": gks,
    "srrqr": strong_rrqr,
    "exhaustive": exhaustive,
    "optimal": optimal,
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
        (exhaustive), ``objective``, ``budget_s`` and ``nbest`` (optimal),
        ``max_swaps`` (fssr, srrqr), and for every method ``constraints``
        (a :class:`SelectionConstraints`).

    Returns
    -------
    SelectionResult

    Raises
    ------
    SelectionError
        Unknown method or parameter, k out of range, constraints that no k
        markers meet.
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
    cons = params.get("constraints")
    if cons is not None:
        if not isinstance(cons, SelectionConstraints):
            raise SelectionError("constraints must be a SelectionConstraints")
        cons.check(r.shape[1], int(k))
    t0 = time.perf_counter()
    try:
        idx, details = fn(r, int(k), **params)
    except TypeError as exc:
        raise SelectionError(f"method {method!r}: bad parameter ({exc})") from None
    elapsed = time.perf_counter() - t0
    if cons is not None and not cons.feasible(list(idx), r.shape[1]):
        raise SelectionError(
            f"method {method!r} returned {sorted(idx)}, which breaks the "
            "constraints (a bug: please report it)"
        )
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
