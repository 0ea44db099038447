"""Rigid alignment (Kabsch / Horn) against known motions; one degeneracy rule on every path."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration.kabsch import (
    DEGENERATE_GAP_RTOL,
    KabschError,
    RigidTransform,
    fit_rigid,
    fit_rigid_frames,
    quaternions_from_rotations,
    solve_rigid,
)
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
    # Signed components: a rotation and its inverse (w, -x, -y, -z) must be told apart.
    want = np.array(q) / np.linalg.norm(q)
    _assert_same_quaternion(fit.as_quaternion(), want)
    _assert_same_quaternion(fit.inverse().as_quaternion(), want * [1, -1, -1, -1])


def _assert_same_quaternion(got: np.ndarray, want: np.ndarray) -> None:
    """Component-wise, after sign-fixing ``want`` with the w >= 0 convention."""
    assert got[0] >= 0
    want = want if want[0] >= 0 else -want
    if abs(want[0]) < 1e-9:  # a half-turn to rounding: w's sign is rounding, so either q
        got = got * np.sign(got @ want)
    np.testing.assert_allclose(got, want, atol=1e-9)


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


def test_quaternions_are_stacked_signed_and_tell_a_rotation_from_its_inverse() -> None:
    rng = np.random.default_rng(5)
    q = rng.normal(size=(2, 50, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[q[..., 0] < 0] *= -1
    r = np.array([_rotation_from_quaternion(x) for x in q.reshape(-1, 4)]).reshape(2, 50, 3, 3)
    got = quaternions_from_rotations(r)
    assert got.shape == (2, 50, 4)
    np.testing.assert_allclose(got, q, atol=1e-12)
    inverse = quaternions_from_rotations(np.swapaxes(r, -1, -2))
    np.testing.assert_allclose(inverse, q * [1, -1, -1, -1], atol=1e-12)
    assert quaternions_from_rotations(np.eye(3)).tolist() == [1.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("rotation", "expected"),
    [
        (np.diag([1.0, -1.0, -1.0]), [0.0, 1.0, 0.0, 0.0]),
        (np.diag([-1.0, -1.0, 1.0]), [0.0, 0.0, 0.0, 1.0]),
        # a half-turn about (0, -1, 1)/sqrt(2): x is 0, so y decides the sign
        (_rotation_from_quaternion(np.array([0.0, 0.0, -1.0, 1.0])), [0, 0, 0.5**0.5, -(0.5**0.5)]),
    ],
)
def test_half_turn_quaternions_make_the_first_nonzero_component_positive(
    rotation: np.ndarray, expected: list[float]
) -> None:
    np.testing.assert_allclose(quaternions_from_rotations(rotation), expected, atol=1e-15)


def _random_motions(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    rot = np.array([_rotation_from_quaternion(rng.normal(size=4)) for _ in range(n)])
    return rot, rng.normal(0, 300, (n, 3))


def test_solve_rigid_stacks_frames_and_matches_fit_rigid() -> None:
    rng = np.random.default_rng(3)
    rot, trans = _random_motions(rng, 40)
    observed = np.einsum("nij,mj->nmi", rot, HEAD_MM) + trans[:, None] + rng.normal(
        0, 0.2, (40,) + HEAD_MM.shape
    )
    fits = solve_rigid(observed, HEAD_MM)
    assert fits.rotation.shape == (40, 3, 3) and fits.translation_mm.shape == (40, 3)
    assert fits.ok.all()
    for i in (0, 17, 39):
        one = fit_rigid(observed[i], HEAD_MM)
        np.testing.assert_allclose(fits.rotation[i], one.rotation, atol=1e-12)
        np.testing.assert_allclose(fits.translation_mm[i], one.translation_mm, atol=1e-9)
        assert fits.rms_mm[i] == pytest.approx(one.rms_mm, rel=1e-9)
    # target ≈ rotation @ source + translation_mm, the rotation undoing the motion
    np.testing.assert_allclose(fits.rotation, np.swapaxes(rot, 1, 2), atol=0.01)
    # A per-frame target gives the same answer as the shared one.
    same = solve_rigid(observed, np.broadcast_to(HEAD_MM, observed.shape))
    np.testing.assert_allclose(same.rotation, fits.rotation, atol=1e-12)


def test_solve_rigid_mask_ignores_hidden_points_even_when_nan() -> None:
    rng = np.random.default_rng(4)
    rot, trans = _random_motions(rng, 3)
    observed = np.einsum("nij,mj->nmi", rot, HEAD_MM) + trans[:, None]
    observed += rng.normal(0, 0.2, observed.shape)
    mask = np.ones(observed.shape[:2], dtype=bool)
    mask[1, [0, 4]] = False
    mask[2, 2:] = False  # two points left: no fit
    observed[~mask] = np.nan
    fits = solve_rigid(observed, HEAD_MM, mask)
    assert fits.ok.tolist() == [True, True, False]
    sub = fit_rigid(observed[1][mask[1]], HEAD_MM[mask[1]])
    np.testing.assert_allclose(fits.rotation[1], sub.rotation, atol=1e-12)
    np.testing.assert_allclose(fits.translation_mm[1], sub.translation_mm, atol=1e-9)
    assert fits.rms_mm[1] == pytest.approx(sub.rms_mm, rel=1e-9)
    # Where ok is False: the identity, no translation, no RMS.
    np.testing.assert_array_equal(fits.rotation[2], np.eye(3))
    np.testing.assert_array_equal(fits.translation_mm[2], np.zeros(3))
    assert np.isnan(fits.rms_mm[2])


def test_solve_rigid_weights_match_fit_rigid_weights() -> None:
    rng = np.random.default_rng(6)
    target = HEAD_MM + rng.normal(0, 1.0, HEAD_MM.shape)
    weights = np.array([0.0, 2.0, 1.0, 0.5, 1.0, 3.0])
    fits = solve_rigid(HEAD_MM[None], target, weights=weights)
    ref = fit_rigid(HEAD_MM, target, weights=weights)
    np.testing.assert_allclose(fits.rotation[0], ref.rotation, atol=1e-12)
    assert fits.rms_mm[0] == pytest.approx(ref.rms_mm, rel=1e-9)
    # weight 0 is the same as masking the point out
    masked = solve_rigid(HEAD_MM[None], target, HEAD_MM[None, :, 0] != HEAD_MM[0, 0], weights)
    np.testing.assert_allclose(masked.rotation, fits.rotation, atol=1e-12)


def _near_collinear_trials(
    rng: np.random.Generator, off_line_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four head markers along a line, each ``off_line_mm`` off it, seen after a motion.

    Returns (observed (n, 4, 3), rest (n, 4, 3), true rotation observed -> rest).
    """
    n = len(off_line_mm)
    rest = np.empty((n, 4, 3))
    for i, off in enumerate(off_line_mm):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        perp = rng.normal(size=(4, 3))
        perp -= np.outer(perp @ d, d)
        perp /= np.linalg.norm(perp, axis=1, keepdims=True)
        along_mm = np.sort(rng.uniform(-40, 40, 4))
        rest[i] = rng.normal(0, 50, 3) + along_mm[:, None] * d + off * perp
    rot, trans = _random_motions(rng, n)
    observed = np.einsum("nij,nmj->nmi", rot, rest) + trans[:, None]
    return observed, rest, np.swapaxes(rot, 1, 2)


def _agree_on_every_path(observed: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Solve each trial alone, all stacked, and through fit_rigid; assert they agree."""
    stacked = solve_rigid(observed, rest)
    for i in range(len(observed)):
        one = solve_rigid(observed[i : i + 1], rest[i])
        assert one.ok[0] == stacked.ok[i], i
        try:
            boundary: RigidTransform | None = fit_rigid(observed[i], rest[i])
        except KabschError as exc:
            assert "collinear" in str(exc)
            boundary = None
        assert (boundary is not None) == bool(stacked.ok[i]), i
        if boundary is None:
            np.testing.assert_array_equal(one.rotation[0], np.eye(3))
            continue
        for r, t in ((one.rotation[0], one.translation_mm[0]),
                     (boundary.rotation, boundary.translation_mm)):
            np.testing.assert_allclose(r, stacked.rotation[i], atol=1e-12)
            np.testing.assert_allclose(t, stacked.translation_mm[i], atol=1e-9)
    return stacked.ok


def test_near_collinear_markers_get_the_same_answer_on_every_path() -> None:
    # 1 µm off a line, 300 random trials: the three former solvers gave a pose
    # in 164, 22 and 300 of them; now one rule decides for all paths alike.
    rng = np.random.default_rng(11)
    observed, rest, _ = _near_collinear_trials(rng, np.full(300, 1e-3))
    ok = _agree_on_every_path(observed, rest)
    assert ok.sum() < 30  # mostly collinear by the rule; the few fits have short lines


def test_degeneracy_rule_agrees_across_its_threshold_and_fits_are_accurate() -> None:
    # Offsets from 0.1 µm to 1 mm span the rule's threshold (about 1e-4 of
    # the line's spread), so both outcomes occur; where a fit is made the
    # rotation about the line keeps about half the digits.
    rng = np.random.default_rng(12)
    observed, rest, truth = _near_collinear_trials(rng, 10 ** rng.uniform(-4, 0, 300))
    ok = _agree_on_every_path(observed, rest)
    assert 50 < ok.sum() < 250
    fits = solve_rigid(observed, rest)
    np.testing.assert_allclose(fits.rotation[ok], truth[ok], atol=1e-6)


def test_solver_quaternion_is_the_one_convention() -> None:
    # Horn's eigenvector is the fit's quaternion; it must equal the one
    # quaternion routine's answer for the fitted rotation, signs included.
    from facestream.calibration.kabsch import quaternions_from_rotations, solve_rigid

    rng = np.random.default_rng(11)
    src = rng.normal(0, 40, size=(50, 5, 3))
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rot = np.stack([RigidTransform(np.eye(3), np.zeros(3)).rotation for _ in range(50)])
    for i, (w, x, y, z) in enumerate(q):
        rot[i] = [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    dst = np.einsum("nij,nmj->nmi", rot, src) + rng.normal(0, 5, size=(50, 1, 3))
    fits = solve_rigid(src, dst)
    assert fits.ok.all()
    np.testing.assert_allclose(fits.quaternion, quaternions_from_rotations(fits.rotation),
                               atol=1e-9)
    np.testing.assert_allclose(fits.quaternion, q * np.sign(q[:, :1]), atol=1e-9)
    one = solve_rigid(src[:1], dst[:1])
    np.testing.assert_allclose(one.quaternion, fits.quaternion[:1], atol=1e-12)


def _stacked_eigh(observed: np.ndarray, target: np.ndarray):  # type: ignore[no-untyped-def]
    # Two copies of the frame: a stack of two never takes the scalar path.
    return solve_rigid(np.concatenate([observed, observed]), target)


@settings(max_examples=80, deadline=None)
@given(quats, shifts, st.floats(0.0, 2.0), st.integers(0, 2**32 - 1))
def test_scalar_single_frame_equals_the_stacked_eigh(q, shift, noise_mm, seed) -> None:
    # A live frame is solved in scalars (rigid_qcp) where the gap is wide: it
    # must give the stacked eigh's rotation, translation, RMS and quaternion,
    # signs included, for any rotation (half-turns too) and noise.
    from facestream.calibration.rigid_qcp import solve_one

    rng = np.random.default_rng(seed)
    rot = _rotation_from_quaternion(np.array(q))
    observed = (HEAD_MM @ rot.T + np.array(shift) + rng.normal(0, noise_mm, HEAD_MM.shape))[None]
    one = solve_rigid(observed, HEAD_MM)
    stacked = _stacked_eigh(observed, HEAD_MM)
    assert one.ok[0] and stacked.ok[0]
    assert solve_one(observed[0].tolist(), HEAD_MM.tolist()) is not None  # the scalar path ran
    np.testing.assert_allclose(one.rotation[0], stacked.rotation[0], atol=1e-12)
    np.testing.assert_allclose(one.translation_mm[0], stacked.translation_mm[0], atol=1e-9)
    np.testing.assert_allclose(one.rms_mm[0], stacked.rms_mm[0], atol=1e-9)
    want = stacked.quaternion[0]
    if abs(want[0]) < 1e-9:  # a half-turn: w's sign is rounding on either path
        want = want * np.sign(want @ one.quaternion[0])
    np.testing.assert_allclose(one.quaternion[0], want, atol=1e-12)


def test_scalar_path_defers_narrow_gaps_to_eigh() -> None:
    from facestream.calibration.rigid_qcp import WIDE_GAP, solve_one

    rng = np.random.default_rng(5)
    observed, rest, _ = _near_collinear_trials(rng, np.full(20, 0.5))  # gap ~1e-4: narrow
    for i in range(len(observed)):
        assert solve_one(observed[i].tolist(), rest[i].tolist()) is None
    # A flat but wide set is solved in scalars, and agrees.
    flat = HEAD_MM.copy()
    flat[:, 2] = 0.0
    got = solve_one(flat.tolist(), flat.tolist())
    assert got is not None
    np.testing.assert_allclose(np.array(got[0]).reshape(3, 3), np.eye(3), atol=1e-12)
    assert WIDE_GAP > 1e3 * DEGENERATE_GAP_RTOL
