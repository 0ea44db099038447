"""Known-answer tests of the column subset selectors (calibration.selection)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.linalg as sla
from facestream.calibration.selection import (
    METHODS,
    RankDeficientError,
    SelectionError,
    backward_elimination,
    factor_from_gram,
    forward_selection,
    fssr,
    residual_fro,
    select,
    sigma_min,
    strong_rrqr,
    triangular_factor,
)
from facestream.calibration.selection_residual import _swap_table
from hypothesis import given, settings
from hypothesis import strategies as st


def known_answer(n=24, k=5, frames=600, noise=0.02, seed=0):
    """A = A_S C + noise: each other column mixes two selected ones with |c| <= 0.5."""
    rng = np.random.default_rng(seed)
    s = np.sort(rng.choice(n, k, replace=False))
    a_s = rng.normal(size=(3 * frames, k)) * rng.uniform(5, 10, k)
    c = np.zeros((k, n))
    for j in range(n):
        par = rng.choice(k, 2, replace=False)
        c[par, j] = rng.uniform(0.2, 0.5, 2) * rng.choice([-1, 1], 2)
    c[:, s] = np.eye(k)
    a = a_s @ c + noise * rng.normal(size=(3 * frames, n))
    return a, [int(i) for i in s], c


def slow_residual(a, s):
    """‖A − A_S X‖_F by lstsq on the full A (the slow reference)."""
    if not s:
        return float(np.linalg.norm(a))
    x, *_ = np.linalg.lstsq(a[:, list(s)], a, rcond=None)
    return float(np.linalg.norm(a - a[:, list(s)] @ x))


def kahan(n, theta=1.2, pert=1e3):
    """Kahan's matrix: CPQR does not reveal its rank (needs a strong RRQR)."""
    c, s = math.cos(theta), math.sin(theta)
    r = np.triu(-c * np.ones((n, n)), 1) + np.eye(n)
    d = np.diag(s ** np.arange(n))
    k = d @ r
    # The classic tweak that keeps CPQR from pivoting (ties broken by a tiny shrink).
    return k @ np.diag(1 - np.arange(n) * np.finfo(float).eps * pert)


# ------------------------------------------------------------------ factors


@pytest.mark.parametrize("algorithm", ["auto", "cholqr2", "tsqr"])
@pytest.mark.parametrize("shape", [(500, 7), (97, 13), (40, 40)])
def test_triangular_factor_has_the_gram_of_a(algorithm, shape):
    a = np.random.default_rng(1).normal(size=shape) * np.logspace(0, 2, shape[1])
    r = triangular_factor(a, block_rows=32, algorithm=algorithm)
    assert r.shape == (shape[1], shape[1])
    assert np.allclose(np.tril(r, -1), 0)
    assert np.allclose(r.T @ r, a.T @ a, rtol=1e-10, atol=1e-8 * np.abs(a.T @ a).max())


def test_triangular_factor_pads_a_short_matrix():
    a = np.random.default_rng(2).normal(size=(3, 6))
    r = triangular_factor(a)
    assert r.shape == (6, 6)
    assert np.allclose(r.T @ r, a.T @ a)


def test_auto_factor_falls_back_to_tsqr_when_ill_conditioned():
    rng = np.random.default_rng(3)
    u, _ = np.linalg.qr(rng.normal(size=(400, 6)))
    a = u @ np.diag(np.logspace(0, -9, 6)) @ np.linalg.qr(rng.normal(size=(6, 6)))[0]
    r = triangular_factor(a)
    ref = np.abs(np.diag(np.linalg.qr(a, mode="r")))
    assert np.allclose(np.abs(np.diag(r)), ref, rtol=1e-5)


def test_factor_rejects_nan():
    a = np.ones((10, 2))
    a[3, 1] = np.nan
    with pytest.raises(SelectionError, match="NaN"):
        triangular_factor(a)


def test_factor_from_gram_reproduces_semidefinite_gram():
    rng = np.random.default_rng(4)
    b = rng.normal(size=(50, 4))
    a = np.column_stack([b, b[:, :2] @ [[1.0], [2.0]]])  # rank 4 of 5
    g = a.T @ a
    f = factor_from_gram(g)
    assert np.allclose(f.T @ f, g, atol=1e-9 * np.abs(g).max())


# ------------------------------------------------------------------ CPQR = dgeqp3


def _dgeqp3(a):
    return list(sla.qr(a, mode="r", pivoting=True)[1])


@pytest.mark.parametrize("seed", range(6))
def test_cpqr_pivots_equal_dgeqp3_on_random_matrices(seed):
    rng = np.random.default_rng(seed)
    m, n = int(rng.integers(60, 400)), int(rng.integers(3, 30))
    a = rng.normal(size=(m, n)) * rng.uniform(0.1, 10, n)
    res = select("cpqr", triangular_factor(a), n)
    assert list(res.indices) == _dgeqp3(a)


@pytest.mark.parametrize("seed", range(3))
def test_cpqr_pivots_equal_dgeqp3_on_structured_matrices(seed):
    # Low rank plus noise, graded columns, and the known-answer construction.
    rng = np.random.default_rng(10 + seed)
    low = rng.normal(size=(900, 4)) @ rng.normal(size=(4, 20)) + 1e-3 * rng.normal(size=(900, 20))
    graded = rng.normal(size=(300, 12)) @ np.diag(np.logspace(0, 4, 12))
    ka, _, _ = known_answer(seed=seed)
    for a in (low, graded, ka):
        n = a.shape[1]
        assert list(select("cpqr", triangular_factor(a), n).indices) == _dgeqp3(a)


# ------------------------------------------------------------------ known answers


@pytest.mark.parametrize("method", ["cpqr", "fssr", "backward", "gks", "srrqr"])
@pytest.mark.parametrize("seed", range(3))
def test_selectors_recover_the_known_subset(method, seed):
    a, s, _ = known_answer(seed=seed)
    res = select(method, triangular_factor(a), len(s))
    assert sorted(res.indices) == s
    assert res.method == method
    assert res.sigma_k == pytest.approx(np.linalg.svd(a[:, s], compute_uv=False)[-1], rel=1e-9)
    assert res.residual_fro == pytest.approx(slow_residual(a, s), rel=1e-9)


def test_exhaustive_recovers_the_known_subset():
    a, s, _ = known_answer(n=10, k=3, seed=5)
    for obj in ("sigma", "residual"):
        res = select("exhaustive", triangular_factor(a), 3, objective=obj)
        assert sorted(res.indices) == s
        assert res.details["certified"] is True


@pytest.mark.parametrize("method", METHODS)
def test_every_method_returns_k_distinct_indices(method):
    a, _, _ = known_answer(n=9, k=3, seed=7)
    res = select(method, triangular_factor(a), 4)
    assert res.k == 4 and len(set(res.indices)) == 4
    assert all(0 <= i < 9 for i in res.indices)
    assert res.time_s >= 0


# ------------------------------------------------------------------ FSSR / forward / backward


def test_swap_table_matches_slow_residuals():
    rng = np.random.default_rng(8)
    a = rng.normal(size=(80, 9)) @ np.diag(rng.uniform(1, 5, 9))
    r = triangular_factor(a)
    s = [1, 4, 6]
    obj, f0 = _swap_table(r, s, 0.0)
    assert f0 == pytest.approx(slow_residual(a, s) ** 2, rel=1e-9)
    for slot in range(3):
        for j in range(9):
            if j in s:
                assert obj[slot, j] == np.inf
            else:
                t = list(s)
                t[slot] = j
                assert obj[slot, j] == pytest.approx(slow_residual(a, t) ** 2, rel=1e-8)


def _assert_one_swap_optimal(a, s):
    base = slow_residual(a, s)
    n = a.shape[1]
    for slot in range(len(s)):
        for j in range(n):
            if j in s:
                continue
            t = list(s)
            t[slot] = j
            assert slow_residual(a, t) >= base * (1 - 1e-9), (slot, j)


@pytest.mark.parametrize("seed", range(4))
def test_fssr_ends_one_swap_optimal(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(120, 12)) @ rng.normal(size=(12, 12)) * rng.uniform(0.5, 3, 12)
    s, details = fssr(triangular_factor(a), 5)
    _assert_one_swap_optimal(a, s)
    assert len(set(s)) == 5


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(4, 9), k=st.integers(1, 3))
def test_fssr_one_swap_optimal_property(seed, n, k):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3 * n + 5, n)) @ rng.normal(size=(n, n))
    s, _ = fssr(triangular_factor(a), k)
    _assert_one_swap_optimal(a, s)


def test_fssr_is_no_worse_than_forward_selection():
    a, _, _ = known_answer(seed=11, noise=0.5)
    r = triangular_factor(a)
    assert residual_fro(r, fssr(r, 6)[0]) <= residual_fro(r, forward_selection(r, 6)[0]) * (
        1 + 1e-12
    )


def _slow_forward(a, k):
    s: list[int] = []
    for _ in range(k):
        cands = [j for j in range(a.shape[1]) if j not in s]
        s.append(min(cands, key=lambda j: slow_residual(a, s + [j])))
    return s


def _slow_backward(a, k):
    s = list(range(a.shape[1]))
    while len(s) > k:
        drop = min(s, key=lambda i: slow_residual(a, [x for x in s if x != i]))
        s.remove(drop)
    return s


@pytest.mark.parametrize("seed", range(3))
def test_forward_selection_equals_slow_reference(seed):
    rng = np.random.default_rng(20 + seed)
    a = rng.normal(size=(60, 10)) @ rng.normal(size=(10, 10))
    assert forward_selection(triangular_factor(a), 4)[0] == _slow_forward(a, 4)


@pytest.mark.parametrize("seed", range(3))
def test_backward_elimination_equals_slow_reference(seed):
    rng = np.random.default_rng(30 + seed)
    a = rng.normal(size=(60, 10)) @ rng.normal(size=(10, 10))
    s, details = backward_elimination(triangular_factor(a), 3)
    assert sorted(s) == sorted(_slow_backward(a, 3))
    assert len(details["removed"]) == 7


def test_backward_elimination_handles_rank_deficient_a():
    # Dependent columns cost nothing to remove (a tie), so they go first; from the
    # independent set that remains, elimination must follow the slow reference.
    rng = np.random.default_rng(40)
    b = rng.normal(size=(80, 5)) * [1, 2, 3, 4, 5]
    a = np.column_stack([b, b[:, 0] + b[:, 1], 2 * b[:, 2]])  # rank 5 of 7
    s, details = backward_elimination(triangular_factor(a), 3)
    first = details["removed"][:2]
    kept = [j for j in range(7) if j not in first]
    assert np.linalg.matrix_rank(a[:, kept]) == 5
    assert sorted(s) == sorted(_slow_backward_from(a, kept, 3))


def _slow_backward_from(a, start, k):
    s = list(start)
    while len(s) > k:
        drop = min(s, key=lambda i: slow_residual(a, [x for x in s if x != i]))
        s.remove(drop)
    return s


# ------------------------------------------------------------------ strong RRQR


@pytest.mark.parametrize("f", [1.1, 1.5, 2.0])
def test_strong_rrqr_bound_holds_on_kahan(f):
    n, k = 12, 11
    a = kahan(n)
    r = triangular_factor(a)
    s, details = strong_rrqr(r, k, f=f)
    rest = [j for j in range(n) if j not in s]
    t = np.linalg.qr(a[:, s + rest], mode="r")
    r11, r12, r22 = t[:k, :k], t[:k, k:], t[k:, k:]
    b = np.linalg.solve(r11, r12)
    assert np.abs(b).max() <= f * (1 + 1e-9)
    inv = np.linalg.inv(r11)
    gamma = np.linalg.norm(r22, axis=0)
    inv_omega = np.linalg.norm(inv, axis=1)
    rho = np.sqrt(b**2 + np.outer(inv_omega, gamma) ** 2)
    assert rho.max() <= f * (1 + 1e-9)


def test_strong_rrqr_swaps_and_raises_det_on_kahan():
    n, k = 12, 11
    r = triangular_factor(kahan(n))
    cp = select("cpqr", r, k)
    sr = select("srrqr", r, k, f=1.1)
    assert sr.details["swaps"] >= 1

    def logdet(s):
        return np.sum(np.log(np.abs(np.diag(np.linalg.qr(r[:, list(s)], mode="r")))))

    assert logdet(sr.indices) > logdet(cp.indices) + math.log(1.1)
    assert sr.sigma_k > cp.sigma_k


def test_strong_rrqr_rejects_f_not_above_one():
    r = triangular_factor(np.random.default_rng(0).normal(size=(20, 4)))
    with pytest.raises(SelectionError, match="f > 1"):
        select("srrqr", r, 2, f=1.0)


# ------------------------------------------------------------------ exhaustive


@pytest.mark.parametrize("k", [1, 2, 3, 4])
@pytest.mark.parametrize("seed", range(2))
def test_exhaustive_equals_brute_force(k, seed):
    rng = np.random.default_rng(50 + seed)
    n = 9
    a = rng.normal(size=(40, n)) @ rng.normal(size=(n, n))
    r = triangular_factor(a)
    combos = list(itertools.combinations(range(n), k))
    best_sigma = max(combos, key=lambda c: np.linalg.svd(a[:, c], compute_uv=False)[-1])
    best_res = min(combos, key=lambda c: slow_residual(a, c))
    got_sigma = select("exhaustive", r, k, objective="sigma")
    got_res = select("exhaustive", r, k, objective="residual")
    assert sorted(got_sigma.indices) == list(best_sigma)
    assert sorted(got_res.indices) == list(best_res)
    assert got_sigma.sigma_k == pytest.approx(sigma_min(r, best_sigma), rel=1e-9)
    assert got_res.residual_fro == pytest.approx(slow_residual(a, best_res), rel=1e-9)


def test_exhaustive_reports_an_exceeded_budget():
    a = np.random.default_rng(0).normal(size=(100, 20))
    with pytest.raises(SelectionError, match="visited 50 subsets"):
        select("exhaustive", triangular_factor(a), 6, objective="residual", max_nodes=50)


def test_exhaustive_rejects_unknown_objective():
    a = np.random.default_rng(0).normal(size=(30, 5))
    with pytest.raises(SelectionError, match="objective must be"):
        select("exhaustive", triangular_factor(a), 2, objective="entropy")


# ------------------------------------------------------------------ bad input


def test_k_larger_than_n_is_refused():
    r = triangular_factor(np.random.default_rng(0).normal(size=(30, 5)))
    with pytest.raises(SelectionError, match="k=6 is larger than the number of markers n=5"):
        select("cpqr", r, 6)


def test_k_below_one_is_refused():
    r = triangular_factor(np.random.default_rng(0).normal(size=(30, 5)))
    with pytest.raises(SelectionError, match="k must be at least 1"):
        select("fssr", r, 0)


@pytest.mark.parametrize("method", METHODS)
def test_rank_deficient_a_is_refused(method):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(90, 3)) @ rng.normal(size=(3, 8))  # rank 3
    with pytest.raises(RankDeficientError, match="only 3 linearly independent marker column"):
        select(method, triangular_factor(a), 4)


def test_unknown_method_is_refused():
    r = triangular_factor(np.random.default_rng(0).normal(size=(30, 5)))
    with pytest.raises(SelectionError, match="unknown selection method 'lasso'"):
        select("lasso", r, 2)


def test_unknown_parameter_is_refused():
    r = triangular_factor(np.random.default_rng(0).normal(size=(30, 5)))
    with pytest.raises(SelectionError, match="bad parameter"):
        select("cpqr", r, 2, f=3.0)


# ------------------------------------------------------------------ rank of float32 C3D data


@pytest.mark.parametrize("lab_offset_mm", [0.0, 1500.0])
def test_rank_deficient_c3d_data_is_refused(tmp_path, lab_offset_mm):
    # Six markers move freely; the other 51 are exact combinations of them
    # (scalar coefficients, as in the model). Written as float32 C3D, rounding
    # leaves the dependent columns a tiny independent part, which must not
    # count as rank.
    from facestream.calibration.c3d_io import write_c3d
    from facestream.calibration.layout import default_layout
    from facestream.calibration.matrix import build_displacement_matrix
    from facestream.calibration.recordings import estimate_rest_pose, load_session
    from facestream.calibration.selection import RANK_RTOL, RankDeficientError, numerical_rank

    lay = default_layout()
    rng = np.random.default_rng(0)
    c = rng.normal(size=(6, lay.n_markers)) * 0.5
    for i in range(3):
        base = np.cumsum(rng.normal(size=(240, 6, 3)), axis=0) * 0.3
        base[:30] = 0.0
        pos = lay.rest_positions_mm[None] + np.einsum("tsd,sn->tnd", base, c) + lab_offset_mm
        write_c3d(tmp_path / f"s{i + 1}.c3d", lay.names, pos, 120.0)
    recs = load_session(tmp_path, lay)
    a = build_displacement_matrix(recs, estimate_rest_pose(recs)).matrix_mm
    r = triangular_factor(a)
    sv = np.linalg.svd(r, compute_uv=False)
    assert sv[6] / sv[0] > 1e3 * np.finfo(np.float64).eps  # the float64 rule would say 57
    assert sv[6] / sv[0] < RANK_RTOL
    assert numerical_rank(r) == 6
    with pytest.raises(RankDeficientError, match=r"only 6 linearly independent .* k=10"):
        select("cpqr", r, 10)
    assert len(select("cpqr", r, 6).indices) == 6
