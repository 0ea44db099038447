"""The head pose as a signal: the zero-phase smoother and the causal One-Euro filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from facestream.calibration.kabsch import rotations_of_quaternions
from facestream.calibration.pose_filter import (
    DEFAULT_POSE_CUTOFF_HZ,
    OneEuroPoseFilter,
    continuous_quaternions,
    smooth_poses,
)

RATE_HZ = 120.0


def _quaternions_of_angles(angle_rad: np.ndarray, axis: np.ndarray) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    half = 0.5 * angle_rad[:, None]
    return np.concatenate([np.cos(half), np.sin(half) * axis[None, :]], axis=1)


def _angle_between(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle between two quaternion sequences, rad."""
    dots = np.abs(np.einsum("ij,ij->i", q1, q2)).clip(0.0, 1.0)
    out: np.ndarray = 2.0 * np.arccos(dots)
    return out


def _head_motion(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A slow 3-degree nod and a 4 mm sway, and the same measured with noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE_HZ
    angle = np.deg2rad(3.0) * np.sin(2 * math.pi * 0.4 * t)
    q_true = _quaternions_of_angles(angle, np.array([1.0, 0.2, 0.0]))
    t_true = np.stack([4.0 * np.sin(2 * math.pi * 0.3 * t), np.zeros(n), 2.0 * np.cos(t)], axis=1)
    noisy = q_true + rng.normal(0.0, 0.002, size=q_true.shape)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    t_noisy = t_true + rng.normal(0.0, 0.2, size=t_true.shape)
    return q_true, t_true, noisy, t_noisy


def test_smoother_removes_pose_noise_and_keeps_head_motion() -> None:
    q_true, t_true, q_meas, t_meas = _head_motion(1200)
    valid = np.ones(len(q_true), dtype=bool)
    q_s, t_s, has = smooth_poses(q_meas, t_meas, valid, RATE_HZ)
    assert has.all()
    raw_deg = np.rad2deg(_angle_between(q_meas, q_true))
    smooth_deg = np.rad2deg(_angle_between(q_s, q_true))
    raw_rms = float(np.sqrt(np.mean(raw_deg**2)))
    assert float(np.sqrt(np.mean(smooth_deg**2))) < raw_rms / 2.5
    t_raw = float(np.sqrt(np.mean((t_meas - t_true) ** 2)))
    t_err = float(np.sqrt(np.mean((t_s - t_true) ** 2)))
    assert t_err < t_raw / 2.5
    # The 3-degree motion itself passes: the smoothed pose is not a constant.
    nod_deg = np.rad2deg(2 * np.arcsin(q_s[:, 1] * np.sign(q_s[:, 0])))
    assert float(np.ptp(nod_deg)) > 5.0  # +-3 degrees about a mostly-x axis
    np.testing.assert_allclose(np.linalg.norm(q_s, axis=1), 1.0, atol=1e-12)


def test_smoother_is_blind_to_quaternion_signs() -> None:
    _, _, q_meas, t_meas = _head_motion(600, seed=1)
    flips = np.where(np.random.default_rng(2).random(len(q_meas)) < 0.5, -1.0, 1.0)
    valid = np.ones(len(q_meas), dtype=bool)
    q_a, t_a, _ = smooth_poses(q_meas, t_meas, valid, RATE_HZ)
    q_b, t_b, _ = smooth_poses(q_meas * flips[:, None], t_meas, valid, RATE_HZ)
    np.testing.assert_allclose(rotations_of_quaternions(q_a), rotations_of_quaternions(q_b),
                               atol=1e-12)
    np.testing.assert_allclose(t_a, t_b, atol=1e-12)
    cont = continuous_quaternions(q_meas * flips[:, None])
    assert (np.einsum("ij,ij->i", cont[1:], cont[:-1]) > 0).all()


def test_smoother_bridges_interior_gaps_and_leaves_the_ends_without_pose() -> None:
    q_true, t_true, q_meas, t_meas = _head_motion(600, seed=3)
    valid = np.ones(len(q_true), dtype=bool)
    valid[:10] = False
    valid[200:230] = False
    valid[-5:] = False
    q_s, t_s, has = smooth_poses(q_meas, t_meas, valid, RATE_HZ)
    assert not has[:10].any() and not has[-5:].any() and has[10:-5].all()
    assert np.isnan(t_s[:10]).all()
    # Bridged frames follow the slow motion, to about one frame's pose noise
    # (the bridge starts from the measured poses at its ends).
    raw_deg = np.rad2deg(_angle_between(q_meas, q_true))
    bridged_deg = np.rad2deg(_angle_between(q_s[200:230], q_true[200:230]))
    assert float(np.max(bridged_deg)) < 1.5 * float(np.sqrt(np.mean(raw_deg**2)))
    assert float(np.max(np.abs(t_s[200:230] - t_true[200:230]))) < 0.5


def test_zero_cutoff_returns_the_poses_unfiltered() -> None:
    _, _, q_meas, t_meas = _head_motion(300, seed=4)
    valid = np.ones(len(q_meas), dtype=bool)
    q_s, t_s, _ = smooth_poses(q_meas, t_meas, valid, RATE_HZ, cutoff_hz=0.0)
    np.testing.assert_allclose(rotations_of_quaternions(q_s), rotations_of_quaternions(q_meas),
                               atol=1e-12)
    np.testing.assert_allclose(t_s, t_meas)


def test_one_euro_smooths_a_still_head_and_keeps_its_state_between_batches() -> None:
    rng = np.random.default_rng(5)
    n = 600
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) + rng.normal(0, 0.002, size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = np.array([10.0, 20.0, 30.0]) + rng.normal(0, 0.2, size=(n, 3))
    whole = OneEuroPoseFilter(RATE_HZ)
    q_w, t_w = whole.filter(q, t)
    # Noise at rest is cut by the low cutoff (after the first second).
    assert float(np.std(t_w[120:, 0])) < float(np.std(t[120:, 0])) / 2.5
    ident = np.tile([1.0, 0.0, 0.0, 0.0], (n - 120, 1))
    assert float(np.mean(_angle_between(q_w[120:], ident))) < float(
        np.mean(_angle_between(q[120:], ident))
    ) / 2.0
    # Frame by frame (the live path) = one batch.
    split = OneEuroPoseFilter(RATE_HZ)
    parts = [split.filter(q[i : i + 1], t[i : i + 1]) for i in range(n)]
    np.testing.assert_allclose(np.concatenate([p[1] for p in parts]), t_w, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([p[0] for p in parts]), q_w, atol=1e-12)


def test_one_euro_latency_is_stated_and_a_ramp_lags_by_about_that() -> None:
    filt = OneEuroPoseFilter(RATE_HZ, beta=0.0)
    assert filt.latency_s() == pytest.approx(1.0 / (2 * math.pi * DEFAULT_POSE_CUTOFF_HZ))
    n = 480
    speed_mm_s = 10.0
    x = speed_mm_s * np.arange(n) / RATE_HZ
    t = np.stack([x, np.zeros(n), np.zeros(n)], axis=1)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    _, t_f = filt.filter(q, t)
    lag_s = float(x[-1] - t_f[-1, 0]) / speed_mm_s
    # A discrete first-order low-pass lags by 1/(2 pi fc) less one frame.
    assert lag_s == pytest.approx(filt.latency_s(), abs=1.5 / RATE_HZ)
    # A faster head raises the cutoff: less lag with beta > 0.
    fast = OneEuroPoseFilter(RATE_HZ, beta=0.05)
    assert fast.latency_s(100.0) < fast.latency_s(0.0) / 3


def test_one_euro_holds_through_invalid_frames_and_rejects_bad_settings() -> None:
    filt = OneEuroPoseFilter(RATE_HZ)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
    t = np.arange(12, dtype=float).reshape(4, 3)
    valid = np.array([False, True, False, True])
    q_f, t_f = filt.filter(q, t, valid)
    assert np.isnan(t_f[0]).all()
    np.testing.assert_allclose(t_f[2], t_f[1])
    filt.reset()
    _, t_r = filt.filter(q[:1], t[:1] + 100.0)
    np.testing.assert_allclose(t_r[0], t[0] + 100.0)
    with pytest.raises(ValueError, match="positive"):
        OneEuroPoseFilter(0.0)
    with pytest.raises(ValueError, match="beta"):
        OneEuroPoseFilter(RATE_HZ, beta=-1.0)
