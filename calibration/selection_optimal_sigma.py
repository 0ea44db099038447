"""The certified selector for σ_k: branch and bound where the bound allows it.

Maximise σ_min(A_S) over k-subsets S (the paper's independence objective).
A node fixes columns F and a pool U; its bound is

    min(σ_min(R_F), σ_k(R_{F ∪ U})),

since adding columns can only lower σ_min (interlacing) and the smallest
singular value of k columns of a matrix is at most that matrix's k-th
singular value. Branching is binary on the pool column with the largest
norm after projecting out F (the CPQR choice): take it, or drop it. Nodes
with one column left are closed by one batched SVD over the pool.

The bound is weak when k is large (σ_min(R_F) says nothing about columns
still to come), so before searching, :func:`sigma_search` estimates the size
of its tree with Knuth's (1975) random-probe estimator: each probe dives from
the root to a leaf, at each node picking one of the children that survive
the incumbent at random, and the product of the survivor counts along the
dive is an unbiased estimate of the number of nodes at that depth. When the
estimate, at the node rate the probes measured, will not fit the budget,
the search is not run: the incumbent (the best σ_k of strong RRQR, GKS and
CPQR) is returned with
``certified=False``, the reason, and the gap certified by the root bound
σ_k(A) (no k columns can have a larger σ_min).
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
from facestream.calibration.selection_qr import cpqr, gks, strong_rrqr

__all__ = ["sigma_search", "estimate_tree"]

#: Probes of the tree-size estimate (each one dive from root to leaf).
PROBES = 48


def _smin(r: FloatArray, s: tuple[int, ...]) -> float:
    return float(np.linalg.svd(r[:, list(s)], compute_uv=False)[-1]) if s else math.inf


def _bound(r: FloatArray, f: tuple[int, ...], pool: tuple[int, ...], k: int) -> float:
    cols = list(f) + list(pool)
    if len(cols) < k:
        return -math.inf
    sk = float(np.linalg.svd(r[:, cols], compute_uv=False)[k - 1])
    return min(_smin(r, f), sk)


def _branch_column(r: FloatArray, f: tuple[int, ...], pool: tuple[int, ...]) -> int:
    """The pool column with the largest norm after projecting out F (CPQR's pick)."""
    p = list(pool)
    if f:
        q, _ = np.linalg.qr(r[:, list(f)])
        e = r[:, p] - q @ (q.T @ r[:, p])
    else:
        e = r[:, p]
    return p[int(np.argmax(np.sum(e * e, axis=0)))]


def _children(
    r: FloatArray,
    f: tuple[int, ...],
    pool: tuple[int, ...],
    k: int,
    n: int,
    cons: SelectionConstraints,
) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    j = _branch_column(r, f, pool)
    rest = tuple(c for c in pool if c != j)
    fin = (*f, j)
    pin = rest if cons.trivial else tuple(cons.candidates(fin, rest, n))
    out = []
    if cons.trivial or cons.can_complete(fin, pin, k, n):
        out.append((fin, pin))
    if cons.trivial or cons.can_complete(f, rest, k, n):
        out.append((f, rest))
    return out


def estimate_tree(
    r: FloatArray,
    k: int,
    incumbent: float,
    cons: SelectionConstraints,
    root: tuple[tuple[int, ...], tuple[int, ...]],
    probes: int = PROBES,
    seed: int = 0,
    stop_s: float | None = None,
) -> tuple[float, float]:
    """Knuth's estimate of the search's node count, and the seconds per node it measured."""
    n = r.shape[1]
    rng = np.random.default_rng(seed)
    total = 0.0
    visits = 0
    t0 = time.perf_counter()
    done = 0
    while done < probes:
        if done >= 8 and stop_s is not None:
            per_node = (time.perf_counter() - t0) / visits
            if total / done * per_node > 10 * stop_s:
                break  # "far beyond the budget" needs no precision
        done += 1
        f, pool = root
        weight = 1.0
        while True:
            total += weight
            visits += 1
            if len(f) >= k - 1 or len(f) + len(pool) < k:
                break
            alive = [
                (cf, cp)
                for cf, cp in _children(r, f, pool, k, n, cons)
                if len(cf) + len(cp) >= k and _bound(r, cf, cp, k) > incumbent
            ]
            if not alive:
                break
            weight *= len(alive)
            f, pool = alive[int(rng.integers(len(alive)))]
    per_node = (time.perf_counter() - t0) / max(visits, 1)
    return total / max(done, 1), per_node


def sigma_search(
    r: FloatArray, k: int, budget_s: float, nbest: int, cons: SelectionConstraints
) -> tuple[list[int], dict[str, Any]]:
    """Branch and bound for the largest σ_min (see the module docstring)."""
    t_start = time.perf_counter()
    n = r.shape[1]
    # The incumbent: the best σ_k of the independence heuristics (a few ms together).
    # None dominates: strong RRQR often equals CPQR, and GKS beats both on face data.
    active = None if cons.trivial else cons
    tried = []
    for name, fn in (("srrqr", strong_rrqr), ("gks", gks), ("cpqr", cpqr)):
        cand = tuple(sorted(fn(r, k, constraints=active)[0]))
        tried.append((_smin(r, cand), name, cand))
    inc_v, inc_name, inc_t = max(tried, key=lambda x: x[0])  # first of equals: srrqr
    best: list[tuple[float, tuple[int, ...]]] = [(inc_v, inc_t)]
    root_f = tuple(cons.include)
    root = (root_f, tuple(cons.candidates(root_f, range(n), n)))
    root_bound = float(np.linalg.svd(r[:, list(cons.allowed(n))], compute_uv=False)[k - 1])
    est_nodes, per_node = estimate_tree(r, k, best[0][0], cons, root, stop_s=budget_s)
    est_s = est_nodes * per_node
    base: dict[str, Any] = {
        "objective": "sigma",
        "incumbent": inc_name,
        "estimated_nodes": est_nodes,
        "estimated_s": est_s,
    }
    if est_s > budget_s:
        v, s = best[0]
        return list(s), base | {
            "certified": False,
            "gap": 1.0 - v / root_bound if root_bound > 0 else 0.0,
            "optimum": v,
            "bound": root_bound,
            "nodes": 0,
            "attempted": False,
            "nbest": [{"indices": list(s), "value": v}],
            "reason": f"not attempted: the sigma_k bound is too weak at k={k} (an estimated "
            f"{est_nodes:.3g} nodes, about {est_s:.3g} s, against a budget of "
            f"{budget_s:g} s); the gap is certified by sigma_k(A)",
        }
    seen = {inc_t}
    heap: list[tuple[float, int, int, tuple[int, ...], tuple[int, ...]]] = [
        (-math.inf, 0, 0, root[0], root[1])
    ]
    tie = itertools.count(1)
    nodes = 0
    stopped = False
    open_ub = -math.inf

    def threshold() -> float:
        return best[-1][0] if len(best) >= nbest else -math.inf

    def offer(v: float, s: tuple[int, ...]) -> None:
        key = tuple(sorted(s))
        if key in seen or v <= threshold():
            return
        seen.add(key)
        best.append((v, key))
        best.sort(key=lambda x: -x[0])
        if len(best) > nbest:
            seen.discard(best.pop()[1])

    while heap:
        neg_ub, _, _, f, pool = heap[0]
        ub = -neg_ub if neg_ub != -math.inf else math.inf
        if ub <= threshold() * (1 + 1e-12):
            break
        if time.perf_counter() - t_start > budget_s:
            stopped, open_ub = True, ub
            break
        heapq.heappop(heap)
        nodes += 1
        if len(f) == k:
            if cons.feasible(f, n):
                offer(_smin(r, f), f)
            continue
        if len(f) == k - 1:
            cands = [c for c in pool if cons.trivial or cons.feasible((*f, c), n)]
            if cands:
                stack = np.stack([r[:, [*f, c]] for c in cands])
                sv = np.linalg.svd(stack, compute_uv=False)[:, -1]
                for c, v in zip(cands, sv, strict=True):
                    offer(float(v), (*f, c))
            continue
        for cf, cp in _children(r, f, pool, k, n, cons):
            b = min(_bound(r, cf, cp, k), ub)
            if b > threshold() * (1 + 1e-12):
                heapq.heappush(heap, (-b, -len(cf), next(tie), cf, cp))
    if not best:
        raise SelectionError("no feasible subset found within the budget")
    v, s = best[0]
    bound = max(v, min(open_ub, root_bound)) if stopped else v
    details = base | {
        "certified": not stopped,
        "gap": 1.0 - v / bound if stopped and bound > 0 else 0.0,
        "optimum": v,
        "bound": bound,
        "nodes": nodes,
        "attempted": True,
        "nbest": [{"indices": list(x), "value": val} for val, x in best],
    }
    if stopped:
        details["reason"] = f"budget of {budget_s:g} s ran out after {nodes} nodes"
    return list(s), details
