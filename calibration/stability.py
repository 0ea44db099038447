"""How stable is a marker selection between two recordings of one talker?

Lucero & Munhall recorded the same 50 sentences twice (S2a, S2b) and argued
that CPQR is the more robust selector because 8 of its first 10 markers
recur across the two sessions, against 4 for FSSR. A bare overlap count says
little without a baseline, and it ignores that a neighbouring marker is
almost as good a choice, so this module reports several measures:

``overlap``                  |S_a ∩ S_b|.
``overlap_p_value``          P(X ≥ overlap) for X hypergeometric: the chance
                             that two random k-subsets of n markers share at
                             least that many.
``jaccard``                  |S_a ∩ S_b| / |S_a ∪ S_b|.
``kuncheva``                 Kuncheva's consistency index
                             (r n − k²) / (k (n − k)): 0 for chance agreement,
                             1 for identical subsets, corrected for k and n.
``mean_matched_distance_mm`` the markers of S_a and S_b paired one-to-one by
                             optimal assignment (Hungarian, minimising total
                             distance between rest positions); the mean
                             distance of a pair. 0 when identical; small when
                             the sessions chose neighbours.
``transfer_regret``          the issue's definition: the residual on session
                             b of the selection made on a (coefficients
                             refitted on b), divided by the best residual on
                             b. "Best" is ``best_residual_b`` when the caller
                             gives it (``facestream compare`` passes the
                             smallest residual on b over every method it ran,
                             FSSR and exhaustive search included), else b's
                             own selection by the same method.
``transfer_regret_same_method``
                             the same numerator over the residual of b's own
                             selection by the same method (≥ 1 only for
                             residual-optimal methods); ``transfer_regret_ba``
                             is that ratio the other way round (a's
                             residual with S_b over a's own).
``transfer_regret_vs_best``  kept for old readers: equal to
                             ``transfer_regret`` when a best residual is given,
                             else None.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from facestream.calibration.matrix import CalibrationError
from facestream.calibration.selection import residual_fro
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.stats import hypergeom

__all__ = [
    "SelectionStability",
    "overlap",
    "overlap_p_value",
    "jaccard",
    "kuncheva",
    "mean_matched_distance_mm",
    "transfer_regret",
    "compare_selections",
]

FloatArray = NDArray[np.float64]


def overlap(a: Sequence[int], b: Sequence[int]) -> int:
    """Number of markers common to both selections.

    Parameters
    ----------
    a, b : sequence of int
        Selected column (marker) indices of the two sessions.

    Returns
    -------
    int
        |a ∩ b|.
    """
    return len(set(a) & set(b))


def overlap_p_value(r: int, n: int, k_a: int, k_b: int) -> float:
    """P(overlap ≥ r) when k_b markers are drawn at random from n, k_a marked.

    Examples
    --------
    >>> f"{overlap_p_value(8, 57, 10, 10):.3g}"
    '1.14e-06'

    Parameters
    ----------
    r : int
        Observed overlap.
    n : int
        Number of markers to choose from.
    k_a, k_b : int
        Subset sizes.

    Returns
    -------
    float
        P(X ≥ r), X hypergeometric(n, k_a, k_b): two random subsets sharing at
        least r markers.
    """
    if not 0 <= k_a <= n or not 0 <= k_b <= n:
        raise CalibrationError(f"subset sizes {k_a}, {k_b} do not fit in n={n}")
    return float(hypergeom.sf(r - 1, n, k_a, k_b))


def jaccard(a: Sequence[int], b: Sequence[int]) -> float:
    """Jaccard index |a ∩ b| / |a ∪ b| (1.0 for two empty sets).

    Parameters
    ----------
    a, b : sequence of int
        Selected column (marker) indices of the two sessions.

    Returns
    -------
    float
        |a ∩ b| / |a ∪ b|, in [0, 1].
    """
    sa, sb = set(a), set(b)
    union = sa | sb
    return len(sa & sb) / len(union) if union else 1.0


def kuncheva(a: Sequence[int], b: Sequence[int], n: int) -> float:
    """Kuncheva's consistency index for two k-subsets of n features.

    Raises
    ------
    CalibrationError
        Subsets of different sizes, or k in {0, n} (the index is undefined).

    Parameters
    ----------
    a, b : sequence of int
        Selected column (marker) indices of the two sessions.
    n : int
        Number of markers to choose from.

    Returns
    -------
    float
        (r n − k²) / (k (n − k)): 0 for chance agreement, 1 for identical sets.
    """
    k = len(set(a))
    if len(set(b)) != k:
        raise CalibrationError("Kuncheva's index needs subsets of the same size")
    if k == 0 or k >= n:
        raise CalibrationError(f"Kuncheva's index is undefined for k={k}, n={n}")
    r = overlap(a, b)
    return (r * n - k * k) / (k * (n - k))


def mean_matched_distance_mm(
    a: Sequence[int], b: Sequence[int], positions_mm: FloatArray
) -> float:
    """Mean distance of optimally paired markers of two selections.

    Parameters
    ----------
    a, b : sequence of int
        Column indices into ``positions_mm``.
    positions_mm : ndarray, shape (n, 3)
        Marker rest positions, mm.

    Returns
    -------
    float
        Mean distance of the optimally paired markers, mm.
    """
    pa = np.asarray(positions_mm, dtype=np.float64)[list(a)]
    pb = np.asarray(positions_mm, dtype=np.float64)[list(b)]
    cost = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def transfer_regret(r_b: FloatArray, s_from_a: Sequence[int], s_own_b: Sequence[int]) -> float:
    """Residual on b of the selection made on a, over that of a reference selection on b.

    Parameters
    ----------
    r_b : ndarray, shape (p, n)
        Triangular factor of session b's training matrix A_b (mm).
    s_from_a : sequence of int
        Column indices selected on session a.
    s_own_b : sequence of int
        The reference selection on b (its own, or the best one known).

    Returns
    -------
    float
        ‖A_b − A_b[:, S_a] X‖_F / ‖A_b − A_b[:, S_ref] Y‖_F (dimensionless),
        coefficients refitted on b in both; inf when only the reference is exact.
    """
    own = residual_fro(r_b, list(s_own_b))
    moved = residual_fro(r_b, list(s_from_a))
    return moved / own if own > 0 else (math.inf if moved > 0 else 1.0)


@dataclass(frozen=True)
class SelectionStability:
    """Stability figures of one method between sessions a and b (see module doc).

    Residuals are ‖·‖_F in mm; ``best_residual_b_mm`` is the denominator of
    ``transfer_regret`` and ``best_residual_source`` says where it came from
    (``"given"`` or ``"same method"``).

    Parameters
    ----------
    overlap, k, n : int
        |S_a ∩ S_b|, the subset size and the number of markers.
    overlap_p_value, jaccard, kuncheva : float
    mean_matched_distance_mm : float
    transfer_regret, transfer_regret_ba, transfer_regret_same_method : float
        Dimensionless ratios of residuals (see the module docstring).
    transfer_regret_vs_best : float or None
    best_residual_b_mm : float
    best_residual_source : str
    """

    overlap: int
    k: int
    n: int
    overlap_p_value: float
    jaccard: float
    kuncheva: float
    mean_matched_distance_mm: float
    transfer_regret: float
    transfer_regret_ba: float
    transfer_regret_vs_best: float | None
    transfer_regret_same_method: float = float("nan")
    best_residual_b_mm: float = float("nan")
    best_residual_source: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def compare_selections(
    s_a: Sequence[int],
    s_b: Sequence[int],
    *,
    r_a: FloatArray,
    r_b: FloatArray,
    positions_mm: FloatArray,
    best_residual_b: float | None = None,
) -> SelectionStability:
    """All stability figures for selections ``s_a`` (session a), ``s_b`` (b).

    Returns
    -------
    SelectionStability

    Parameters
    ----------
    s_a, s_b : sequence of int
        Column indices selected on each session, same k.
    r_a, r_b : ndarray, shape (n, n)
        Triangular factors of each session's training matrix.
    positions_mm : ndarray, shape (n, 3)
        Positions used for matching (e.g. the layout's nominal rest pose).
    best_residual_b : float, optional
        Smallest residual on b over all methods (mm), the denominator of
        ``transfer_regret``; default: the residual of ``s_b``.
    """
    n = r_a.shape[1]
    k = len(s_a)
    r = overlap(s_a, s_b)
    moved_b = residual_fro(r_b, list(s_a))
    own_b = residual_fro(r_b, list(s_b))
    given = best_residual_b is not None and best_residual_b > 0
    best = float(best_residual_b) if best_residual_b is not None and given else own_b
    same = transfer_regret(r_b, s_a, s_b)
    regret = moved_b / best if best > 0 else (math.inf if moved_b > 0 else 1.0)
    return SelectionStability(
        overlap=r,
        k=k,
        n=n,
        overlap_p_value=overlap_p_value(r, n, k, len(s_b)),
        jaccard=jaccard(s_a, s_b),
        kuncheva=kuncheva(s_a, s_b, n),
        mean_matched_distance_mm=mean_matched_distance_mm(s_a, s_b, positions_mm),
        transfer_regret=regret,
        transfer_regret_ba=transfer_regret(r_a, s_b, s_a),
        transfer_regret_vs_best=regret if given else None,
        transfer_regret_same_method=same,
        best_residual_b_mm=best,
        best_residual_source="given" if given else "same method",
    )
