"""Stability measures between two selections (calibration.stability)."""

from __future__ import annotations

import itertools
from math import comb

import numpy as np
import pytest
from facestream.calibration.matrix import CalibrationError
from facestream.calibration.selection import residual_fro, select, triangular_factor
from facestream.calibration.stability import (
    compare_selections,
    jaccard,
    kuncheva,
    mean_matched_distance_mm,
    overlap,
    overlap_p_value,
    transfer_regret,
)


def test_overlap_and_jaccard():
    assert overlap([1, 2, 3, 4], [3, 4, 5, 6]) == 2
    assert jaccard([1, 2, 3, 4], [3, 4, 5, 6]) == pytest.approx(2 / 6)
    assert jaccard([], []) == 1.0


@pytest.mark.parametrize("r", [0, 2, 4, 8, 10])
def test_p_value_is_the_hypergeometric_tail(r):
    n, k = 57, 10
    tail = sum(comb(k, i) * comb(n - k, k - i) for i in range(r, k + 1)) / comb(n, k)
    assert overlap_p_value(r, n, k, k) == pytest.approx(tail, rel=1e-10)


def test_p_value_of_the_papers_overlaps():
    # 8 of 10 common by chance among 57 markers is very unlikely; 4 of 10 less so.
    assert 1e-6 < overlap_p_value(8, 57, 10, 10) < 2e-6
    assert 0.01 < overlap_p_value(4, 57, 10, 10) < 0.1


def test_kuncheva_known_values():
    n = 57
    a = list(range(10))
    assert kuncheva(a, a, n) == pytest.approx(1.0)
    # Chance-level overlap k²/n gives 0; fewer common markers give negative values.
    assert kuncheva(list(range(10)), list(range(10, 20)), n) == pytest.approx(-100 / (10 * 47))
    assert kuncheva(list(range(10)), list(range(8)) + [50, 51], n) == pytest.approx(
        (8 * 57 - 100) / (10 * 47)
    )
    with pytest.raises(CalibrationError, match="same size"):
        kuncheva([1, 2], [1], n)
    with pytest.raises(CalibrationError, match="undefined"):
        kuncheva(list(range(5)), list(range(5)), 5)


def test_mean_matched_distance_is_the_optimal_pairing():
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(12, 3)) * 20
    a, b = [0, 3, 5, 7], [1, 3, 8, 11]
    brute = min(
        np.mean([np.linalg.norm(pos[i] - pos[j]) for i, j in zip(a, perm, strict=True)])
        for perm in itertools.permutations(b)
    )
    assert mean_matched_distance_mm(a, b, pos) == pytest.approx(brute)
    assert mean_matched_distance_mm(a, a, pos) == 0.0


def test_transfer_regret_is_at_least_one_against_the_optimum():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(60, 8)) @ rng.normal(size=(8, 8))
    b = a + 0.3 * rng.normal(size=a.shape)
    ra, rb = triangular_factor(a), triangular_factor(b)
    best_b = select("exhaustive", rb, 3, objective="residual").indices
    s_a = select("fssr", ra, 3).indices
    reg = transfer_regret(rb, s_a, best_b)
    assert reg >= 1.0 - 1e-12
    assert reg == pytest.approx(residual_fro(rb, s_a) / residual_fro(rb, best_b))


def test_compare_selections_collects_everything():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(90, 10)) @ rng.normal(size=(10, 10))
    b = a + 0.1 * rng.normal(size=a.shape)
    ra, rb = triangular_factor(a), triangular_factor(b)
    sa, sb = select("cpqr", ra, 4).indices, select("cpqr", rb, 4).indices
    pos = rng.normal(size=(10, 3))
    st = compare_selections(sa, sb, r_a=ra, r_b=rb, positions_mm=pos,
                            best_residual_b=residual_fro(rb, sb))
    d = st.as_dict()
    assert d["overlap"] == overlap(sa, sb) and d["k"] == 4 and d["n"] == 10
    assert d["transfer_regret_vs_best"] == pytest.approx(d["transfer_regret"])
    assert set(d) >= {"overlap_p_value", "jaccard", "kuncheva", "mean_matched_distance_mm",
                      "transfer_regret_ba"}


def test_transfer_regret_divides_by_the_best_residual_on_b():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(80, 9)) @ rng.normal(size=(9, 9))
    b = a + 0.4 * rng.normal(size=a.shape)
    ra, rb = triangular_factor(a), triangular_factor(b)
    sa, sb = select("cpqr", ra, 3).indices, select("cpqr", rb, 3).indices
    best = select("exhaustive", rb, 3, objective="residual").indices
    best_res = residual_fro(rb, best)
    moved = residual_fro(rb, sa)
    st = compare_selections(sa, sb, r_a=ra, r_b=rb, positions_mm=rng.normal(size=(9, 3)),
                            best_residual_b=best_res)
    assert st.transfer_regret == pytest.approx(moved / best_res)
    assert st.transfer_regret >= 1.0 - 1e-12  # the certified optimum is the floor
    assert st.transfer_regret_same_method == pytest.approx(moved / residual_fro(rb, sb))
    assert st.best_residual_b_mm == pytest.approx(best_res)
    assert st.best_residual_source == "given"
    # Without a best residual, "best" falls back to the same method's own on b.
    st2 = compare_selections(sa, sb, r_a=ra, r_b=rb, positions_mm=rng.normal(size=(9, 3)))
    assert st2.transfer_regret == pytest.approx(st2.transfer_regret_same_method)
    assert st2.best_residual_source == "same method" and st2.transfer_regret_vs_best is None
