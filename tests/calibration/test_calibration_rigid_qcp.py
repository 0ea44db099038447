"""The scalar fit's gap test: it solves exactly the frames whose eigen-gap eigh calls wide.

:func:`facestream.calibration.rigid_qcp.solve_one` decides "wide or not"
from the signs of the deflated cubic and its derivatives (Budan-Fourier),
without computing the second eigenvalue. Its decision must be the one the
eigenvalues themselves give, on both sides of :data:`WIDE_GAP`.
"""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration.horn_maps import key_matrix
from facestream.calibration.rigid_qcp import WIDE_GAP, solve_one


def _relative_gap(source: np.ndarray, target: np.ndarray) -> float:
    a = source - source.mean(axis=0)
    b = target - target.mean(axis=0)
    lam = np.linalg.eigvalsh(key_matrix(a.T @ b))
    return float((lam[3] - lam[2]) / (lam[3] + lam[2]))


def _trial(rng: np.random.Generator, spread: float, m: int) -> tuple[np.ndarray, np.ndarray]:
    """m points near a line (perpendicular spread ``spread`` of 60 mm), moved rigidly + noise."""
    t = rng.uniform(-60.0, 60.0, m)
    source = np.outer(t, [1.0, 0.2, 0.1]) + spread * 60.0 * rng.normal(size=(m, 3))
    source += [0.0, 60.0, 90.0]
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    rot = np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )
    target = source @ rot.T + rng.normal(0.0, 50.0, 3) + rng.normal(0.0, 0.3, (m, 3))
    return source, target


@pytest.mark.parametrize("m", [3, 4, 6])
def test_solved_exactly_where_the_eigenvalues_say_the_gap_is_wide(m: int) -> None:
    rng = np.random.default_rng(m)
    wide = narrow = 0
    for spread in np.geomspace(1e-3, 1.0, 400):
        source, target = _trial(rng, float(spread), m)
        gap = _relative_gap(source, target)
        if abs(gap - WIDE_GAP) < 1e-9:  # on the line itself either answer is right
            continue
        got = solve_one(source.tolist(), target.tolist())
        assert (got is not None) == (gap >= WIDE_GAP), (spread, gap)
        wide += got is not None
        narrow += got is None
    assert wide > 50 and narrow > 50  # both sides of the threshold were tried


def test_a_perfect_fit_and_coincident_points() -> None:
    rng = np.random.default_rng(1)
    source, _ = _trial(rng, 0.5, 4)
    got = solve_one(source.tolist(), source.tolist())  # the identity, gap wide
    assert got is not None
    np.testing.assert_allclose(np.array(got[0]).reshape(3, 3), np.eye(3), atol=1e-12)
    same = [(1.0, 2.0, 3.0)] * 4  # no rotation is defined: eigh decides (and refuses)
    assert solve_one(same, same) is None
