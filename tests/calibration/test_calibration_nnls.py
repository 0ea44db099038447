"""GramNnls: the NNLS on the normal equations gives scipy's optimum from any start."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration import nnls as nnls_module
from facestream.calibration.nnls import GramNnls
from scipy.optimize import nnls


def _problem(rng: np.random.Generator, m: int = 60, s: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """A tall B with correlated columns and a d with about half the weights active."""
    b = rng.normal(size=(m, s)) @ (np.eye(s) + 0.8 * rng.random((s, s)))
    w = rng.random(s) * (rng.random(s) < 0.5)
    d = b @ w + rng.normal(0.0, 0.5, m)
    return b, d


def _starts(rng: np.random.Generator, s: int, truth: np.ndarray) -> list[np.ndarray]:
    flip = rng.random(s) < 0.3
    return [
        np.zeros(s, bool),
        np.ones(s, bool),
        truth > 0,
        (truth > 0) ^ flip,  # the frame before: some shapes in, some out
        rng.random(s) < 0.5,
    ]


@pytest.mark.parametrize("seed", range(40))
def test_every_start_gives_scipys_optimum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    b, d = _problem(rng)
    s = b.shape[1]
    solver = GramNnls(b.T @ b)
    expected = nnls(b, d)[0]
    allowed = np.ones(s, bool)
    for guess in _starts(rng, s, expected):
        got = solver.solve(b.T @ d, allowed, guess)
        np.testing.assert_allclose(got, expected, atol=1e-9 * max(1.0, expected.max()))
        assert np.array_equal(got > 0, expected > 0)


@pytest.mark.parametrize("seed", range(20))
def test_shapes_left_out_stay_zero_and_the_rest_is_scipys_optimum_on_them(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    b, d = _problem(rng)
    s = b.shape[1]
    allowed = rng.random(s) < 0.7
    expected = np.zeros(s)
    expected[allowed] = nnls(b[:, allowed], d)[0]
    solver = GramNnls(b.T @ b)
    for guess in _starts(rng, s, expected):
        got = solver.solve(b.T @ d, allowed, guess)
        assert not got[~allowed].any()
        np.testing.assert_allclose(got, expected, atol=1e-9 * max(1.0, expected.max()))


@pytest.mark.parametrize("iterations", [0, 1, 2])
def test_lawson_hanson_takes_over_from_a_cut_short_primal_dual_step(
    monkeypatch: pytest.MonkeyPatch, iterations: int
) -> None:
    # Where the primal-dual step would cycle, Lawson and Hanson's method goes on
    # from its last free set: here it is cut short on purpose.
    monkeypatch.setattr(nnls_module, "PDAS_ITERATIONS", iterations)
    for seed in range(15):
        rng = np.random.default_rng(200 + seed)
        b, d = _problem(rng)
        solver = GramNnls(b.T @ b)
        expected = nnls(b, d)[0]
        for guess in _starts(rng, b.shape[1], expected):
            got = solver.solve(b.T @ d, np.ones(b.shape[1], bool), guess)
            np.testing.assert_allclose(got, expected, atol=1e-9 * max(1.0, expected.max()))


def test_a_gram_with_a_dependent_column_is_refused() -> None:
    rng = np.random.default_rng(3)
    b = rng.normal(size=(30, 4))
    b = np.column_stack([b, b[:, 0] - b[:, 1]])
    with pytest.raises(np.linalg.LinAlgError, match="dependent columns|not positive definite"):
        GramNnls(b.T @ b)


@pytest.mark.parametrize(
    ("bad", "named"),
    [
        ({3: np.nan}, r"c\[3\] = nan"),
        ({0: np.inf, 19: -np.inf}, r"c\[0\] = inf, c\[19\] = -inf"),
        ({i: np.nan for i in range(7)}, r"c\[4\] = nan and 2 more \(of 20 entries\)"),
    ],
)
@pytest.mark.parametrize("with_guess", [False, True])
def test_a_c_that_is_not_finite_is_refused_with_its_entries_named(
    bad: dict[int, float], named: str, with_guess: bool
) -> None:
    # Without the check a NaN gave all-zero weights silently (scipy's nnls raised).
    b, d = _problem(np.random.default_rng(7))
    c = b.T @ d
    for i, value in bad.items():
        c[i] = value
    solver = GramNnls(b.T @ b)
    guess = np.ones(20, bool) if with_guess else None
    with pytest.raises(ValueError, match=named):
        solver.solve(c, np.ones(20, bool), guess)


def test_a_finite_c_whose_squares_overflow_is_still_solved() -> None:
    # The check's dot product overflows beyond |c| ~ 1e154; such a c is finite.
    b, d = _problem(np.random.default_rng(8))
    solver = GramNnls(b.T @ b)
    expected = solver.solve(b.T @ d, np.ones(20, bool))
    with np.errstate(over="ignore"):
        got = solver.solve(1e160 * (b.T @ d), np.ones(20, bool))
    np.testing.assert_allclose(got, 1e160 * expected, rtol=1e-9, atol=1e-9 * 1e160)
