"""The head pose is bridged across short gaps only: a long one keeps no pose, and says so."""

from __future__ import annotations

import numpy as np
from facestream.calibration.pose_filter import MAX_POSE_BRIDGE_S, smooth_poses

RATE_HZ = 120.0


def _nod(n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / RATE_HZ
    half = np.radians(8.0) * np.sin(2 * np.pi * 0.4 * t) / 2  # an 8 degree nod at 0.4 Hz
    q = np.stack([np.cos(half), np.sin(half), np.zeros(n), np.zeros(n)], axis=1)
    p = np.stack([np.zeros(n), 5.0 * np.sin(2 * np.pi * 0.4 * t), np.full(n, 400.0)], axis=1)
    return q, p


def test_a_short_gap_is_bridged_and_a_long_one_is_not() -> None:
    n = 1200
    q, p = _nod(n)
    valid = np.ones(n, dtype=bool)
    short = slice(200, 200 + int(0.1 * RATE_HZ))
    long = slice(600, 600 + int(3.0 * RATE_HZ))
    valid[short] = False
    valid[long] = False
    q_out, p_out, has_pose = smooth_poses(q, p, valid, RATE_HZ)
    assert has_pose[short].all()  # 0.1 s: a line is close enough
    assert not has_pose[long].any()  # 3 s of nodding: no pose rather than a guess
    assert np.isnan(p_out[long]).all()
    assert int(round(MAX_POSE_BRIDGE_S * RATE_HZ)) < long.stop - long.start
    # Either side of the long gap is filtered on its own: the poses there stay true.
    near = np.r_[450:590, 970:1100]
    assert np.max(np.abs(p_out[near] - p[near])) < 0.05
    dots = np.abs(np.sum(q_out[near] * q[near], axis=1))
    assert np.degrees(2 * np.arccos(np.clip(dots, -1, 1))).max() < 0.1
