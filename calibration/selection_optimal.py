"""The certified selector: the best k markers, proved best, or a certified gap.

:func:`optimal` answers the question the heuristics cannot: how far are CPQR
and FSSR from the best possible k markers? It is a best-first branch and
bound on the n x n factor R of A, in the leaps-and-bounds style of Furnival
& Wilson (1974), for either objective.

Residual (``objective="residual"``, the default). Minimise
f(S) = ‖A − A_S X‖_F² over least-squares X (all n markers, the selected ones
included, explained from the k selected). A node fixes a set F of selected
columns and a pool U of columns still allowed; t = k − |F| remain to pick.
With E = (I − P_F) R the residual of R after F, every completion S = F ∪ T
(T ⊂ U, |T| = t) projects E onto a t-dimensional subspace of span(E_U), so

    f(F ∪ T) ≥ ‖E‖_F² − (sum of the t largest eigenvalues of Eᵀ P_U E),

a Ky Fan bound that is at least the monotone bound f(F ∪ U) of leaps and
bounds and, at the root, the PCA bound Σ_{i>k} σ_i². The eigenvalues come
from the Gram of the residual, Eᵀ P_U E = G_{:,U} G_UU⁻¹ G_{U,:} with
G = EᵀE, and a child's Gram from the rank-one downdate G − g_j g_jᵀ / g_jj.
Branching is binary, on the column j of largest greedy gain ‖G e_j‖² / g_jj:
one child takes j, the other drops it from the pool, so the subsets are
split without overlap, and the dropping child's bound covers all remaining
completions of F with one eigenvalue call (the leaps-and-bounds economy). Nodes with
t <= 2 are closed exactly: every single and every pair of the pool is scored
at once from the same Gram formulas. The incumbent is FSSR's subset.

Why branch and bound and not a mixed-integer program. The residual is a
quadratic in the k x n coefficients with a big-M link to 57 binaries, which
needs a mixed-integer *quadratic* solver; scipy's HiGHS ``milp`` takes linear
objectives only, and a linearisation would need one variable per coefficient
and per row of R (3,249 continuous variables and their products) with LP
relaxations far weaker than the Ky Fan bound, which uses the problem's own
spectral structure at n x n cost.

σ_k (``objective="sigma"``, the paper's independence objective). Maximise
σ_min(A_S). A node's bound is min(σ_min(R_F), σ_k(R_{F ∪ U})): columns only
lower σ_min (interlacing), and σ_min of k columns of a matrix is at most its
k-th singular value. That bound is weak for large k, so the search first
estimates its own tree size (Knuth's random-probe estimator, a few hundred
dives) and, when that will not fit the budget, says so up front and returns
the best subset of strong RRQR, GKS and CPQR with the gap certified by the
root bound σ_k(A),
instead of burning the budget.

Budget. ``budget_s`` (default 60 s) bounds the search. When it runs out the
best subset found is returned with ``certified=False`` and the certified
relative gap 1 − lb/ub on the residual norm (mm), lb being the smallest bound
left open. ``nbest`` > 1 certifies the N best subsets.

Constraints (:class:`~facestream.calibration.selection_constraints.SelectionConstraints`)
start F at the included columns, drop excluded ones from every pool, drop
the columns that conflict with F (spacing, full regions, cost), cut nodes
that cannot be completed, and score only feasible completions; the bound
stays valid because it relaxes the constraints.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from typing import Any

import numpy as np
from facestream.calibration.selection_constraints import SelectionConstraints
from facestream.calibration.selection_factor import FloatArray, SelectionError
from numpy.typing import NDArray

__all__ = ["optimal"]

#: Relative tolerance of the pruning test: a bound within this of the
#: incumbent cannot hide a better subset beyond rounding.
PRUNE_RTOL = 1e-9


def optimal(
    r: FloatArray,
    k: int,
    *,
    objective: str = "residual",
    budget_s: float = 60.0,
    nbest: int = 1,
    constraints: SelectionConstraints | None = None,
) -> tuple[list[int], dict[str, Any]]:
    """The certified best k columns (or the best found and a certified gap).

    Parameters
    ----------
    r : ndarray, shape (p, n)
        Triangular factor of the displacement matrix A (``RᵀR = AᵀA``), mm.
    k : int
        Number of columns (markers) to select, 1 <= k <= rank(A).
    objective : {"residual", "sigma"}
        Minimise ‖A − A_S X‖_F (default) or maximise σ_min(A_S).
    budget_s : float
        Wall-time budget of the search, seconds.
    nbest : int
        How many of the best subsets to find and certify (default 1).
    constraints : SelectionConstraints, optional
        Include/exclude, region quotas, spacing, costs.

    Returns
    -------
    indices : list of int
        The best subset found, sorted.
    details : dict
        ``objective``; ``certified`` (bool); ``gap``, the certified relative
        gap (0 when certified; 1 − lb/ub of the residual norm, or
        1 − σ_found/σ_bound); ``optimum`` and ``bound``, mm; ``nodes``;
        ``time_s``; ``nbest``, a list of ``{"indices", "value"}``;
        ``reason`` when the search stopped early or was not attempted.

    Examples
    --------
    >>> import numpy as np
    >>> from facestream.calibration.selection_factor import triangular_factor
    >>> a = np.random.default_rng(0).normal(size=(200, 8)) @ np.diag(np.arange(1.0, 9.0))
    >>> s, d = optimal(triangular_factor(a), 3)
    >>> d["certified"], len(s)
    (True, 3)
    """
    if objective not in ("residual", "sigma"):
        raise SelectionError(f"optimal objective must be 'residual' or 'sigma', got {objective!r}")
    if not budget_s > 0:
        raise SelectionError(f"budget_s must be > 0, got {budget_s}")
    if int(nbest) < 1:
        raise SelectionError(f"nbest must be >= 1, got {nbest}")
    cons = constraints if constraints is not None else SelectionConstraints()
    t0 = time.perf_counter()
    if objective == "residual":
        s, details = _residual_search(np.asarray(r, np.float64), k, budget_s, int(nbest), cons)
    else:
        # Lazy: the sigma search lives beside the residual one but is rarely asked for.
        from facestream.calibration.selection_optimal_sigma import sigma_search

        s, details = sigma_search(np.asarray(r, np.float64), k, budget_s, int(nbest), cons)
    details["time_s"] = time.perf_counter() - t0
    return s, details


# --------------------------------------------------------------------------- residual


class _Best:
    """The N best feasible subsets found so far (value = f, lower is better)."""

    def __init__(self, nbest: int) -> None:
        self.nbest = nbest
        self.items: list[tuple[float, tuple[int, ...]]] = []
        self.seen: set[tuple[int, ...]] = set()

    @property
    def threshold(self) -> float:
        return self.items[-1][0] if len(self.items) >= self.nbest else math.inf

    def offer(self, value: float, subset: tuple[int, ...]) -> None:
        key = tuple(sorted(subset))
        if key in self.seen or value >= self.threshold:
            return
        self.seen.add(key)
        self.items.append((value, key))
        self.items.sort()
        if len(self.items) > self.nbest:
            _, dropped = self.items.pop()
            self.seen.discard(dropped)


def _residual_gram(r: FloatArray, f: tuple[int, ...]) -> FloatArray:
    """G = EᵀE with E = (I − P_F) R, from one QR of R_F (no error build-up)."""
    if not f:
        e = r
    else:
        q, _ = np.linalg.qr(r[:, list(f)])
        e = r - q @ (q.T @ r)
    g: FloatArray = e.T @ e
    return g


def _gains(g: FloatArray, pool: NDArray[np.int64], tol: float) -> FloatArray:
    """Decrease of f from adding each pool column: ‖G e_j‖² / g_jj (0 if g_jj ~ 0)."""
    d = np.diag(g)[pool]
    ok = d > tol
    out = np.zeros(pool.size)
    out[ok] = np.sum(g[:, pool[ok]] ** 2, axis=0) / d[ok]
    return out


def _leaf_values(
    g: FloatArray, pool: NDArray[np.int64], t: int, tol: float
) -> tuple[FloatArray, NDArray[np.int64]]:
    """f of F plus every t-subset of the pool (t = 1 or 2): values and subsets (m, t)."""
    total = float(np.trace(g))
    gain1 = _gains(g, pool, tol)
    if t == 1:
        return total - gain1, pool[:, None]
    gu = g[:, pool]
    d = np.diag(g)[pool]
    dd = np.where(d > tol, d, 1.0)
    guu = g[np.ix_(pool, pool)]
    ip = gu.T @ gu
    nn = np.diag(ip)
    # Column l of G after adding j: g_l − g_j g_jl / g_jj; its gain ‖·‖² / (its diagonal).
    num = nn[None, :] - 2.0 * guu * ip / dd[:, None] + guu**2 * nn[:, None] / dd[:, None] ** 2
    den = d[None, :] - guu**2 / dd[:, None]
    okd = (den > tol) & (d[:, None] > tol)
    gain2 = np.where(okd, num / np.where(okd, den, 1.0), 0.0)
    iu, ju = np.triu_indices(pool.size, 1)
    values = total - gain1[iu] - gain2[iu, ju]
    return values, np.column_stack([pool[iu], pool[ju]])


def _bounds(
    grams: list[FloatArray], pools: list[NDArray[np.int64]], ts: list[int], ridge: float
) -> list[float]:
    """Ky Fan bounds of nodes (G, pool, t): ‖E‖² − top-t eig(Eᵀ P_U E), batched.

    With G = EᵀE and L Lᵀ = G_UU (plus a rounding-level ridge), the nonzero
    eigenvalues of Eᵀ P_U E = G_{:,U} G_UU⁻¹ G_{U,:} are those of L⁻¹ G_{U,:} G_{:,U} L⁻ᵀ.
    Nodes whose pools have one size share one stacked Cholesky, solve and
    eigenvalue call (the two children of a branching always do).
    """
    if len({p.size for p in pools}) > 1:
        return [_bounds([g], [p], [t], ridge)[0] for g, p, t in zip(grams, pools, ts, strict=True)]
    x = np.stack([g[:, p] for g, p in zip(grams, pools, strict=True)])  # (c, n, m)
    idx = np.stack(pools)
    kk = np.take_along_axis(x, idx[:, :, None], axis=1) + np.eye(idx.shape[1]) * ridge
    try:
        low = np.linalg.cholesky(kk)
        y = np.linalg.solve(low, x.transpose(0, 2, 1))
    except np.linalg.LinAlgError:
        # Numerically dependent pool columns: a pseudo-inverse square root.
        vals, vecs = np.linalg.eigh(kk)
        inv_sqrt = np.where(vals > ridge * 10, 1.0 / np.sqrt(np.maximum(vals, ridge)), 0.0)
        y = (vecs * inv_sqrt[:, None, :]).transpose(0, 2, 1) @ x.transpose(0, 2, 1)
    ev = np.linalg.eigvalsh(y @ y.transpose(0, 2, 1))  # ascending
    return [
        float(np.trace(g) - np.sum(ev[i, -t:]))
        for i, (g, t) in enumerate(zip(grams, ts, strict=True))
    ]


def _residual_search(
    r: FloatArray, k: int, budget_s: float, nbest: int, cons: SelectionConstraints
) -> tuple[list[int], dict[str, Any]]:
    # Lazy: the facade imports this module; fssr is only the incumbent here.
    from facestream.calibration.selection_residual import fssr

    t_start = time.perf_counter()
    n = r.shape[1]
    scale = float(np.max(np.sum(r * r, axis=0))) if r.size else 0.0
    tol = scale * (max(r.shape) * np.finfo(np.float64).eps) ** 2 * 1e4
    ridge = scale * 1e-13
    best = _Best(nbest)
    inc, _ = fssr(r, k, constraints=None if cons.trivial else cons)
    g0 = _residual_gram(r, tuple(sorted(inc)))
    best.offer(float(np.trace(g0)), tuple(sorted(inc)))

    root_f = tuple(cons.include)
    root_pool = tuple(cons.candidates(root_f, range(n), n))
    # Heap items: (bound, −depth, tie, F, pool). Deeper first on equal bounds.
    heap: list[tuple[float, int, int, tuple[int, ...], tuple[int, ...]]] = [
        (0.0, -len(root_f), 0, root_f, root_pool)
    ]
    tie = itertools.count(1)
    nodes = 0
    stopped = False
    lb_open = math.inf
    while heap:
        lb, _, _, f, pool = heap[0]
        if lb >= best.threshold * (1 - PRUNE_RTOL):
            break
        if time.perf_counter() - t_start > budget_s:
            stopped = True
            lb_open = lb
            break
        heapq.heappop(heap)
        nodes += 1
        t = k - len(f)
        g = _residual_gram(r, f)
        pool_a = np.asarray(pool, dtype=np.int64)
        if t <= 2:
            _close_leaf(g, f, pool_a, t, tol, best, cons, n)
            continue
        # Binary leaps branching on the column of largest greedy gain: the child
        # that takes it (F + j) and the one that drops it (pool − j). The second
        # bounds every remaining completion at once, so one eigenvalue call cuts
        # what would be many children.
        gain = _gains(g, pool_a, tol)
        a = int(np.argmax(gain))
        j = int(pool_a[a])
        rest = np.delete(pool_a, a)
        thr = best.threshold * (1 - PRUNE_RTOL)
        dj = g[j, j] if g[j, j] > tol else math.inf
        g_in = g - np.outer(g[:, j], g[j, :]) / dj
        child_f = (*f, j)
        if cons.trivial:
            pool_in = rest
        else:
            pool_in = np.asarray(cons.candidates(child_f, rest, n), dtype=np.int64)
        kids: list[tuple[tuple[int, ...], FloatArray, NDArray[np.int64], int]] = []
        if pool_in.size >= t - 1 and (cons.trivial or cons.can_complete(child_f, pool_in, k, n)):
            kids.append((child_f, g_in, pool_in, t - 1))
        if rest.size >= t and (cons.trivial or cons.can_complete(f, rest, k, n)):
            kids.append((f, g, rest, t))
        if kids:
            bs = _bounds([x[1] for x in kids], [x[2] for x in kids], [x[3] for x in kids], ridge)
            for (kf, _, kp, _), b in zip(kids, bs, strict=True):
                b = max(b, lb)
                if b < thr:
                    heapq.heappush(heap, (b, -len(kf), next(tie), kf, tuple(int(v) for v in kp)))
    if not best.items:
        raise SelectionError("no feasible subset found within the budget")
    value, subset = best.items[0]
    opt_mm = math.sqrt(max(value, 0.0))
    if stopped:
        lb_mm = math.sqrt(max(min(lb_open, value), 0.0))
        gap = 1.0 - lb_mm / opt_mm if opt_mm > 0 else 0.0
        reason = f"budget of {budget_s:g} s ran out after {nodes} nodes"
    else:
        lb_mm, gap, reason = opt_mm, 0.0, ""
    details: dict[str, Any] = {
        "objective": "residual",
        "certified": not stopped,
        "gap": gap,
        "optimum": opt_mm,
        "bound": lb_mm,
        "nodes": nodes,
        "open_nodes": len(heap),
        "incumbent": "fssr",
        "nbest": [{"indices": list(s), "value": math.sqrt(max(v, 0.0))} for v, s in best.items],
    }
    if reason:
        details["reason"] = reason
    return list(subset), details


def _close_leaf(
    g: FloatArray,
    f: tuple[int, ...],
    pool: NDArray[np.int64],
    t: int,
    tol: float,
    best: _Best,
    cons: SelectionConstraints,
    n: int,
) -> None:
    """Score every completion of F by t <= 2 pool columns; offer the good feasible ones."""
    if t == 0:
        if cons.feasible(f, n):
            best.offer(float(np.trace(g)), f)
        return
    if pool.size < t:
        return
    values, subsets = _leaf_values(g, pool, t, tol)
    order = np.argsort(values, kind="stable")
    for idx in order:
        v = float(values[idx])
        if v >= best.threshold:
            break
        s = (*f, *(int(x) for x in subsets[idx]))
        if cons.trivial or cons.feasible(s, n):
            best.offer(v, s)
