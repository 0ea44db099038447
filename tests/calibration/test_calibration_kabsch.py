"""Rigid alignment (Kabsch) against known motions."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration.kabsch import KabschError, RigidTransform, fit_rigid, fit_rigid_frames
from hypothesis import given, settings
from hypothesis import strategies as st


def _rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


HEAD_MM = np.array(
    [[-35, 55, 76.7], [0, 60, 83.8], [35, 55, 76.7], [-62, 10, 65.2], [62, 10, 65.2], [0, 2, 102.9]]
)

quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
shifts = st.lists(st.floats(-2000, 2000, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(q=quats, t=shifts)
def test_recovers_a_known_rigid_motion(q: list[float], t: list[float]) -> None:
    r = _rotation_from_quaternion(np.array(q))
    target = HEAD_MM @ r.T + np.array(t)
    fit = fit_rigid(HEAD_MM, target)
    np.testing.assert_allclose(fit.rotation, r, atol=1e-9)
    np.testing.assert_allclose(fit.translation_mm, t, atol=1e-6)
    assert fit.rms_mm < 1e-6
    np.testing.assert_allclose(fit.apply(HEAD_MM), target, atol=1e-6)
    np.testing.assert_allclose(fit.inverse().apply(target), HEAD_MM, atol=1e-6)
    qq = fit.as_quaternion()
    assert qq[0] >= 0
    np.testing.assert_allclose(_rotation_from_quaternion(qq), r, atol=1e-9)


def test_noisy_fit_has_rms_near_noise() -> None:
    rng = np.random.default_rng(1)
    r = _rotation_from_quaternion(np.array([0.9, 0.1, -0.2, 0.3]))
    target = HEAD_MM @ r.T + [10, 20, 30] + rng.normal(0, 0.2, HEAD_MM.shape)
    fit = fit_rigid(HEAD_MM, target)
    assert 0.05 < fit.rms_mm < 0.4
    assert np.degrees(np.arccos((np.trace(fit.rotation @ r.T) - 1) / 2)) < 0.5


def test_mirrored_target_still_gives_a_proper_rotation() -> None:
    mirrored = HEAD_MM * [-1, 1, 1]
    fit = fit_rigid(HEAD_MM, mirrored)
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)
    assert fit.rms_mm > 1.0


def test_weights_ignore_an_outlier() -> None:
    target = HEAD_MM + [5, 0, 0]
    target[0] += 50
    fit = fit_rigid(HEAD_MM, target, weights=[0, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(fit.translation_mm, [5, 0, 0], atol=1e-9)


@pytest.mark.parametrize(
    ("src", "dst", "pattern"),
    [
        (HEAD_MM[:2], HEAD_MM[:2], "at least 3 points"),
        (
            np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]),
            np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]),
            "collinear",
        ),
        (HEAD_MM, HEAD_MM[:5], r"both be \(m, 3\)"),
        (np.where(np.eye(6, 3, dtype=bool), np.nan, HEAD_MM), HEAD_MM, "NaN"),
    ],
)
def test_degenerate_input_raises(src: np.ndarray, dst: np.ndarray, pattern: str) -> None:
    with pytest.raises(KabschError, match=pattern):
        fit_rigid(src, dst)


def test_rigid_transform_validates_rotation() -> None:
    with pytest.raises(KabschError, match="proper orthonormal"):
        RigidTransform(np.diag([1.0, 1.0, -1.0]), np.zeros(3))


def test_compose_applies_first_then_self() -> None:
    a = RigidTransform(_rotation_from_quaternion(np.array([1.0, 0.2, 0, 0])), np.array([1.0, 2, 3]))
    b = RigidTransform(
        _rotation_from_quaternion(np.array([1.0, 0, 0.3, 0])), np.array([-4.0, 0, 1])
    )
    np.testing.assert_allclose(b.compose(a).apply(HEAD_MM), b.apply(a.apply(HEAD_MM)), atol=1e-9)


def test_batched_frames_match_single_fits_and_flag_bad_frames() -> None:
    rng = np.random.default_rng(2)
    frames = []
    truth = []
    for _ in range(20):
        r = _rotation_from_quaternion(rng.normal(size=4))
        t = rng.normal(0, 100, 3)
        frames.append(HEAD_MM @ r.T + t)
        truth.append(fit_rigid(HEAD_MM @ r.T + t, HEAD_MM))
    src = np.array(frames)
    src[3, :4] = np.nan  # only two head markers left: not fittable
    src[5, 0] = np.nan  # one missing: still fittable
    rot, trans, rms = fit_rigid_frames(src, HEAD_MM)
    assert np.isnan(rot[3]).all() and np.isnan(trans[3]).all() and np.isnan(rms[3])
    for f in (0, 5, 19):
        np.testing.assert_allclose(rot[f], truth[f].rotation, atol=1e-9)
        np.testing.assert_allclose(trans[f], truth[f].translation_mm, atol=1e-6)
    assert np.nanmax(rms) < 1e-6
