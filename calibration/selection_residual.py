"""The residual family of selectors: output error of the reconstruction.

These selectors pursue a small residual ‖A − A_S X‖_F over least-squares X:
:func:`forward_selection` (greedy, one column at a time),
:func:`fssr` (Miller's forward selection with sequential replacement, which
ends at a subset no single swap improves) and :func:`backward_elimination`
(from all columns down to k, with rank-one downdates of the inverse Gram).
All of them run on the n x n factor R of
:mod:`facestream.calibration.selection_factor`, through the Gram of the
residual of R against the chosen columns.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from facestream.calibration.selection_constraints import SelectionConstraints, pick_or_raise
from facestream.calibration.selection_factor import (
    FloatArray,
    SelectionError,
    inv_upper,
    numerical_rank,
    residual_matrix,
)
from facestream.calibration.selection_qr import cpqr_order

__all__ = ["backward_elimination", "forward_selection", "fssr"]


def _drop_tol(r: FloatArray) -> float:
    """Squared column norm below which a residual column counts as zero."""
    scale = float(np.max(np.sum(r * r, axis=0))) if r.size else 0.0
    return float(scale * (max(r.shape) * np.finfo(np.float64).eps) ** 2 * 1e4)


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


def _active(constraints: SelectionConstraints | None) -> SelectionConstraints | None:
    return None if constraints is None or constraints.trivial else constraints


def _add(r: FloatArray, s: list[int], k: int, tol: float, cons: SelectionConstraints | None) -> int:
    """The next column of a forward step: an included one, else the best allowed gain."""
    if cons is not None and len(s) < len(cons.include):
        return cons.include[len(s)]
    e = residual_matrix(r, s)
    gain = _gain(e.T @ e, tol)
    gain[s] = -np.inf
    if cons is None:
        return int(np.argmax(gain))
    return pick_or_raise(cons, s, np.argsort(-gain, kind="stable"), k, r.shape[1])


def forward_selection(
    r: FloatArray, k: int, *, constraints: SelectionConstraints | None = None
) -> tuple[list[int], dict[str, Any]]:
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
    constraints : SelectionConstraints, optional
        The included columns come first; each step takes the best column
        after which the subset can still be completed.

    Returns
    -------
    indices : list of int
        k column indices of A (0-based), in selection order.
    details : dict
        Method diagnostics (empty for this method).
    """
    tol = _drop_tol(r)
    cons = _active(constraints)
    s: list[int] = []
    for _ in range(k):
        s.append(_add(r, s, k, tol, cons))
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
    q, t = np.linalg.qr(r[:, s])
    e = r - q @ (q.T @ r)
    g = e.T @ e
    f0 = float(np.trace(g))
    # Column a of Q T⁻ᵀ is (up to scale) the part of r_{s[a]} orthogonal to the others.
    qa = q @ inv_upper(t).T  # (n, k)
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


def fssr(
    r: FloatArray,
    k: int,
    *,
    max_swaps: int = 10_000,
    constraints: SelectionConstraints | None = None,
) -> tuple[list[int], dict[str, Any]]:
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
    constraints : SelectionConstraints, optional
        Additions as in :func:`forward_selection`; a swap is made only if the
        subset stays completable, and included columns are never swapped out.

    Returns
    -------
    indices : list of int
        k column indices of A (0-based), in selection order.
    details : dict
        Method diagnostics (``swaps`` and ``passes`` of the replacement loop).
    """
    tol = _drop_tol(r)
    cons = _active(constraints)
    s: list[int] = []
    swaps = 0
    passes = 0
    for _ in range(k):
        s.append(_add(r, s, k, tol, cons))
        while swaps < max_swaps:
            passes += 1
            obj, f0 = _swap_table(r, s, tol)
            # Relative margin: a tie or a rounding-level gain is not an improvement.
            limit = f0 - 1e-10 * max(f0, 1e-300)
            if cons is None:
                a, j = (int(v) for v in np.unravel_index(int(np.argmin(obj)), obj.shape))
                if not obj[a, j] < limit:
                    break
            else:
                found = _feasible_swap(obj, s, limit, k, cons, r.shape[1])
                if found is None:
                    break
                a, j = found
            s[int(a)] = int(j)
            swaps += 1
    return s, {"swaps": swaps, "passes": passes}


def _feasible_swap(
    obj: FloatArray, s: list[int], limit: float, k: int, cons: SelectionConstraints, n: int
) -> tuple[int, int] | None:
    """The best improving swap (slot a -> column j) that keeps ``s`` completable."""
    inc = set(cons.include)
    allowed = cons.allowed(n)
    for flat in np.argsort(obj, axis=None, kind="stable"):
        a, j = (int(v) for v in np.unravel_index(int(flat), obj.shape))
        if not obj[a, j] < limit:
            return None
        if s[a] in inc:
            continue
        t = list(s)
        t[a] = j
        ts = set(t)
        if cons.can_complete(t, [c for c in allowed if c not in ts], k, n):
            return a, j
    return None


def backward_elimination(
    r: FloatArray, k: int, *, constraints: SelectionConstraints | None = None
) -> tuple[list[int], dict[str, Any]]:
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
    constraints : SelectionConstraints, optional
        Start from the allowed (not excluded) columns; remove a column only
        if a feasible k-subset of the rest remains.

    Returns
    -------
    indices : list of int
        k column indices of A (0-based), in selection order.
    details : dict
        Method diagnostics (``removed``, the columns in removal order).
    """
    n = r.shape[1]
    rank = numerical_rank(r)
    cons = _active(constraints)
    removed: list[int] = []
    s = list(range(n)) if cons is None else cons.allowed(n)
    keep_ok = _removable(cons, k, n)
    if rank < n:
        order = cpqr_order(r)
        dependent = [int(i) for i in order[rank:]][::-1]
        for i in dependent:
            if len(s) == k:
                break
            if i in s and keep_ok(s, i):
                s.remove(i)
                removed.append(i)
    g = r.T @ r
    # H from a QR of the kept columns rather than inverting G: better conditioned.
    t: FloatArray = np.asarray(np.linalg.qr(r[:, s], mode="r"))
    t_inv = inv_upper(t)
    h = t_inv @ t_inv.T
    while len(s) > k:
        w = g[:, s] @ h  # (n, |S|)
        cost = np.sum(w * w, axis=0) / np.diag(h)
        if cons is None:
            a = int(np.argmin(cost))
        else:
            ok = [x for x in np.argsort(cost, kind="stable") if keep_ok(s, s[int(x)])]
            if not ok:
                raise SelectionError(
                    "backward elimination: no marker can be removed within the constraints"
                )
            a = int(ok[0])
        removed.append(s[a])
        keep = [x for x in range(len(s)) if x != a]
        h = h[np.ix_(keep, keep)] - np.outer(h[keep, a], h[a, keep]) / h[a, a]
        s = [s[x] for x in keep]
    return s, {"removed": removed}


def _removable(cons: SelectionConstraints | None, k: int, n: int) -> Any:
    """Predicate: may column i leave the current set s (a feasible k-subset remains)?"""

    def ok(s: list[int], i: int) -> bool:
        if cons is None:
            return True
        if i in cons.include:
            return False
        rest = [c for c in s if c != i]
        return cons.can_complete(list(cons.include), rest, k, n)

    return ok
