"""The exhaustive selector: branch-and-bound that certifies the optimum.

:func:`exhaustive` visits column subsets best-first on a bound and cuts every
branch that cannot beat the incumbent, for either objective: the largest
σ_k(A_S) (``objective="sigma"``, incumbent from strong RRQR) or the smallest
residual ‖A − A_S X‖_F (``objective="residual"``, incumbent from FSSR). It
answers small k only (its node budget says when it cannot close) and serves
to measure how far the fast selectors are from the optimum.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from facestream.calibration.selection_constraints import SelectionConstraints
from facestream.calibration.selection_factor import (
    FloatArray,
    SelectionError,
    residual_fro,
    sigma_min,
)
from facestream.calibration.selection_qr import strong_rrqr
from facestream.calibration.selection_residual import fssr

__all__ = ["estimate_nodes", "exhaustive"]


def exhaustive(
    r: FloatArray,
    k: int,
    *,
    objective: str = "sigma",
    max_nodes: int = 2_000_000,
    progress: Callable[[int], None] | None = None,
    constraints: SelectionConstraints | None = None,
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
    constraints : SelectionConstraints, optional
        Only feasible subsets count; partial subsets that break a spacing,
        region maximum or cost limit, or that skipped an included column, are cut.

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
    cons = None if constraints is None or constraints.trivial else constraints
    best_val, best = _incumbent(r, k, objective, cons)
    inc = sorted(cons.include) if cons is not None else []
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
            if cons is not None and not _partial_ok(cons, cand, inc, k, n):
                continue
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
                if val > best_val and (cons is None or cons.feasible(cand, n)):
                    best_val, best = val, list(cand)
            elif bound > best_val:
                heapq.heappush(heap, (-bound, cand))
    value = best_val if objective == "sigma" else -best_val
    return best, {"objective": objective, "nodes": nodes, "optimum": value, "certified": True}


def _incumbent(
    r: FloatArray, k: int, objective: str, cons: SelectionConstraints | None
) -> tuple[float, list[int]]:
    """Start value ("higher is better") and subset: strong RRQR (sigma) or FSSR."""
    if objective == "sigma":
        start, _ = strong_rrqr(r, k, constraints=cons)
        return sigma_min(r, start), sorted(start)
    start, _ = fssr(r, k, constraints=cons)
    return -residual_fro(r, start), sorted(start)


def _partial_ok(
    cons: SelectionConstraints, cand: tuple[int, ...], inc: list[int], k: int, n: int
) -> bool:
    """Cheap cuts: no excluded column, no skipped included one, no broken limit."""
    last = cand[-1]
    if any(i < last and i not in cand for i in inc):
        return False
    return cons.feasible_partial(cand, n) and len(cand) <= k


def estimate_nodes(
    r: FloatArray,
    k: int,
    *,
    objective: str = "sigma",
    probes: int = 64,
    seed: int = 0,
    limit: float = math.inf,
) -> float:
    """Knuth's estimate of the subsets :func:`exhaustive` would visit (no constraints).

    Each probe dives from the root, at each node counting the children
    evaluated and stepping into one surviving child at random; the counts
    weighted by the product of survivor numbers along the dive are an unbiased
    estimate of the visits. The incumbent is the search's start value, which
    only improves, so the estimate errs high. A caller compares it with
    ``max_nodes`` before starting a search that cannot close.

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A, mm.
    k : int
        Number of columns.
    objective : {"sigma", "residual"}
    probes : int
        Number of dives (each costs about k batched SVDs).
    seed : int
        Seed of the dives' random choices (the estimate is reproducible).
    limit : float
        Stop early, after at least 8 dives, once the running estimate is
        above 10 x ``limit`` (the answer "far too many" needs no precision).

    Returns
    -------
    float
        Estimated number of visited subsets.
    """
    n = r.shape[1]
    best_val, _ = _incumbent(r, k, objective, None)
    rng = np.random.default_rng(seed)
    total = 0.0
    for done in range(probes):
        if done >= 8 and total / done > 10 * limit:
            return total / done
        part: tuple[int, ...] = ()
        weight = 1.0
        while len(part) < k:
            last = part[-1] if part else -1
            need = k - len(part)
            js = list(range(last + 1, n - need + 1))
            if not js:
                break
            total += weight * len(js)
            if len(part) + 1 == k:
                break
            cols = [list(part) + [j] for j in js]
            if objective == "sigma":
                stack = np.stack([r[:, c] for c in cols])
                bounds = np.linalg.svd(stack, compute_uv=False)[:, -1]
            else:
                bounds = np.array([-residual_fro(r, c + list(range(c[-1] + 1, n))) for c in cols])
            alive = [j for j, b in zip(js, bounds, strict=True) if b > best_val]
            if not alive:
                break
            weight *= len(alive)
            part = (*part, alive[int(rng.integers(len(alive)))])
    return total / probes
