"""The certified selector and the selection constraints, against brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from facestream.calibration.selection import (
    METHODS,
    RegionQuota,
    SelectionConstraints,
    SelectionError,
    estimate_nodes,
    exhaustive,
    residual_fro,
    select,
    sigma_min,
    triangular_factor,
)


def face_like(n, frames=120, rank=6, noise=0.05, seed=0):
    """Few smooth sources mixed into n columns, plus per-column noise (like markers)."""
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(3 * frames, rank)) * rng.uniform(1, 6, rank)
    mix = rng.normal(size=(rank, n))
    return src @ mix + noise * rng.normal(size=(3 * frames, n)) * rng.uniform(0.5, 2, n)


def brute(r, k, objective="residual", ok=None):
    """Every feasible k-subset, best first: (value, subset)."""
    n = r.shape[1]
    out = []
    for c in itertools.combinations(range(n), k):
        if ok is not None and not ok(c):
            continue
        if objective == "residual":
            out.append((residual_fro(r, c), c))
        else:
            out.append((-sigma_min(r, c), c))
    out.sort()
    return out


# ------------------------------------------------------------------ certified = brute force


@pytest.mark.parametrize("seed", range(2))
def test_optimal_residual_equals_brute_force_for_every_k(seed):
    n = 16 if seed == 0 else 13
    r = triangular_factor(face_like(n, seed=seed))
    for k in range(1, n + 1):
        res = select("optimal", r, k)
        ref_val, ref = brute(r, k)[0]
        assert res.details["certified"] is True
        assert res.details["gap"] == 0.0
        assert res.residual_fro == pytest.approx(ref_val, rel=1e-9, abs=1e-9), k
        if k < n:
            assert sorted(res.indices) == list(ref), k


@pytest.mark.parametrize("seed", range(2))
def test_optimal_sigma_equals_brute_force_for_every_k(seed):
    n = 11
    r = triangular_factor(face_like(n, seed=10 + seed, rank=9, noise=0.3))
    for k in range(1, n + 1):
        res = select("optimal", r, k, objective="sigma", budget_s=30.0)
        ref_val, ref = brute(r, k, "sigma")[0]
        assert res.details["certified"] is True, res.details.get("reason")
        assert res.sigma_k == pytest.approx(-ref_val, rel=1e-9), k
        assert sorted(res.indices) == list(ref), k


def test_nbest_lists_the_n_best_subsets_in_order():
    r = triangular_factor(face_like(12, seed=3))
    res = select("optimal", r, 4, nbest=5)
    got = res.details["nbest"]
    ref = brute(r, 4)[:5]
    assert [tuple(g["indices"]) for g in got] == [c for _, c in ref]
    assert [g["value"] for g in got] == pytest.approx([v for v, _ in ref], rel=1e-9)


def test_an_exhausted_budget_reports_a_certified_gap():
    r = triangular_factor(face_like(16, seed=4))
    res = select("optimal", r, 6, budget_s=1e-9)
    true_best = brute(r, 6)[0][0]
    d = res.details
    assert d["certified"] is False
    assert "budget" in d["reason"]
    assert d["bound"] <= true_best * (1 + 1e-9)  # the bound is a true lower bound
    assert d["optimum"] >= true_best * (1 - 1e-9)
    assert d["gap"] == pytest.approx(1 - d["bound"] / d["optimum"])
    assert 0.0 <= d["gap"] <= 1.0


def test_sigma_search_says_up_front_when_it_cannot_finish():
    rng = np.random.default_rng(5)
    r = triangular_factor(rng.normal(size=(400, 40)))
    res = select("optimal", r, 12, objective="sigma", budget_s=0.5)
    d = res.details
    assert d["attempted"] is False and d["certified"] is False
    assert "not attempted" in d["reason"] and d["estimated_nodes"] > 1e3
    assert d["time_s"] < 5.0
    # σ_k(A) bounds σ_min of any k columns: the reported gap is certified.
    assert d["bound"] == pytest.approx(np.linalg.svd(r, compute_uv=False)[11])
    assert d["bound"] >= res.sigma_k


def test_sigma_search_starts_from_the_best_independence_heuristic():
    # Refused up front or not, the σ_k answer is never below what GKS, CPQR or
    # strong RRQR found: the incumbent is the best of them, and its name is reported.
    for seed in range(4):
        r = triangular_factor(face_like(30, rank=12, noise=0.3, seed=seed))
        res = select("optimal", r, 10, objective="sigma", budget_s=0.2)
        heur = {m: select(m, r, 10).sigma_k for m in ("gks", "cpqr", "srrqr")}
        assert res.sigma_k >= max(heur.values()) * (1 - 1e-12), (seed, heur)
        assert res.details["incumbent"] in heur
        assert heur[res.details["incumbent"]] == pytest.approx(max(heur.values()))


def test_optimal_rejects_bad_parameters():
    r = triangular_factor(face_like(6))
    with pytest.raises(SelectionError, match="objective must be 'residual' or 'sigma'"):
        select("optimal", r, 2, objective="entropy")
    with pytest.raises(SelectionError, match="budget_s must be > 0"):
        select("optimal", r, 2, budget_s=0)
    with pytest.raises(SelectionError, match="nbest must be >= 1"):
        select("optimal", r, 2, nbest=0)


@pytest.mark.parametrize("objective", ["sigma", "residual"])
def test_estimate_nodes_predicts_the_exhaustive_search(objective):
    rng = np.random.default_rng(6)
    r = triangular_factor(rng.normal(size=(300, 30)) @ np.diag(rng.uniform(1, 3, 30)))
    for k in (2, 3, 4):
        est = estimate_nodes(r, k, objective=objective)
        visited = exhaustive(r, k, objective=objective, max_nodes=10**6)[1]["nodes"]
        assert 0.3 * visited <= est <= 3 * visited, (k, est, visited)
    # Stopping early still says "far more than the limit".
    assert estimate_nodes(r, 6, objective="residual", limit=100) > 1000


# ------------------------------------------------------------------ constraints


def _positions(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 60, size=(n, 3))


def _constraints(n, positions):
    costs = np.ones(n)
    costs[[1, 2, 3]] = 3.0
    return SelectionConstraints(
        include=(5,),
        exclude=(0, 7),
        quotas=(
            RegionQuota("left_eyelid", (9, 10, 11), 1, None),
            RegionQuota("right_eyelid", (12, 13), 1, 1),
        ),
        min_spacing_mm=12.0,
        positions_mm=positions,
        costs=costs,
        max_cost=7.0,
    )


def _holds(c, s, n, positions):
    s = list(s)
    assert len(set(s)) == len(s)
    assert 5 in s and 0 not in s and 7 not in s
    assert len({9, 10, 11} & set(s)) >= 1
    assert len({12, 13} & set(s)) == 1
    d = np.linalg.norm(positions[s][:, None] - positions[s][None], axis=-1)
    assert np.all(d[~np.eye(len(s), dtype=bool)] >= 12.0)
    cost = np.ones(n)
    cost[[1, 2, 3]] = 3.0
    assert cost[s].sum() <= 7.0 + 1e-9
    assert c.feasible(s, n)


@pytest.mark.parametrize("method", METHODS)
def test_constraints_hold_in_every_selector(method):
    n, k = 14, 5
    pos = _positions(n)
    c = _constraints(n, pos)
    r = triangular_factor(face_like(n, seed=7))
    params = {"max_nodes": 10**6} if method == "exhaustive" else {}
    res = select(method, r, k, constraints=c, **params)
    _holds(c, res.indices, n, pos)


@pytest.mark.parametrize("objective", ["residual", "sigma"])
def test_constrained_optimum_equals_brute_force_over_feasible_subsets(objective):
    n = 14
    pos = _positions(n)
    c = _constraints(n, pos)
    r = triangular_factor(face_like(n, seed=8))
    for k in (3, 4, 5, 6):
        ref = brute(r, k, objective, ok=lambda s: c.feasible(s, n))
        if not ref:
            with pytest.raises(SelectionError, match="no .* markers satisfy the constraints"):
                select("optimal", r, k, objective=objective, constraints=c)
            continue
        res = select("optimal", r, k, objective=objective, constraints=c, nbest=2)
        assert res.details["certified"] is True
        assert sorted(res.indices) == list(ref[0][1]), k
        assert [tuple(x["indices"]) for x in res.details["nbest"]] == [s for _, s in ref[:2]]
        ex = select("exhaustive", r, k, objective=objective, constraints=c)
        assert sorted(ex.indices) == list(ref[0][1]), k


def test_include_and_exclude_alone_in_every_selector():
    n, k = 12, 4
    r = triangular_factor(face_like(n, seed=9))
    free = select("fssr", r, k)
    c = SelectionConstraints(include=(11,), exclude=(int(free.indices[0]),))
    for method in METHODS:
        s = select(method, r, k, constraints=c).indices
        assert 11 in s and free.indices[0] not in s, method
        assert s[0] == 11 or method in ("backward", "optimal", "exhaustive"), method


def test_unconstrained_paths_are_unchanged_by_an_empty_constraint_object():
    r = triangular_factor(face_like(15, seed=11))
    for method in METHODS:
        a = select(method, r, 5)
        b = select(method, r, 5, constraints=SelectionConstraints())
        assert a.indices == b.indices, method


def test_constrained_cpqr_without_binding_limits_pivots_as_dgeqp3():
    # A spacing below every distance binds nothing, but takes the constrained path.
    n = 12
    pos = _positions(n) * 10
    r = triangular_factor(face_like(n, seed=12))
    c = SelectionConstraints(min_spacing_mm=1e-6, positions_mm=pos)
    assert select("cpqr", r, 6, constraints=c).indices == select("cpqr", r, 6).indices


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"include": (1,), "exclude": (1,)}, "both included and excluded"),
        ({"min_spacing_mm": 5.0}, "needs the markers' rest positions"),
        ({"costs": np.ones(6)}, "need a max_cost"),
        ({"costs": -np.ones(6), "max_cost": 1.0}, "costs must be"),
    ],
)
def test_malformed_constraints_are_refused(kwargs, match):
    with pytest.raises(SelectionError, match=match):
        SelectionConstraints(**kwargs)


def test_unsatisfiable_constraints_are_refused_before_selection():
    r = triangular_factor(face_like(8, seed=13))
    with pytest.raises(SelectionError, match="do not fit in k=2"):
        select("cpqr", r, 2, constraints=SelectionConstraints(include=(0, 1, 2)))
    with pytest.raises(SelectionError, match="out of range"):
        select("fssr", r, 2, constraints=SelectionConstraints(exclude=(9,)))
    close = np.zeros((8, 3))  # all markers at one point: no two can be selected
    c = SelectionConstraints(min_spacing_mm=1.0, positions_mm=close)
    with pytest.raises(SelectionError, match="no 2 markers satisfy the constraints"):
        select("optimal", r, 2, constraints=c)
    with pytest.raises(SelectionError, match="at least 3 of its 2"):
        RegionQuota("lid", (0, 1), 3)
    assert math.isfinite(select("optimal", r, 1, constraints=c).residual_fro)
