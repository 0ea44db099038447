"""RigFit: a synthesized range-of-motion take gives back the rig that made it."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration.regions import NotFittedError
from facestream.calibration.rig import ARKIT_ANTAGONISTS, ARKIT_NAMES, UNSEEN_NAMES
from facestream.calibration.rig_default import default_rig
from facestream.calibration.rig_fit import Pose, RigFit

NOISE_MM = 0.2


def _rom_take(rig, rng):
    """Neutral, then each seen shape held 20 frames at weight 1, back to neutral between."""
    seen = [n for n in ARKIT_NAMES if n not in UNSEEN_NAMES]
    poses, t = [], 10
    for name in seen:
        poses.append(Pose(name, t, t + 20, {name: 1.0}))
        t += 30
    poses.append(Pose("smile both, half", t, t + 20,
                      {"mouthSmileLeft": 0.5, "mouthSmileRight": 0.5}))
    t += 30
    weights = np.zeros((t, len(ARKIT_NAMES)))
    for p in poses:
        for shape, w in p.weights.items():
            weights[p.start : p.stop, ARKIT_NAMES.index(shape)] = w
    disp = rig.displacements(weights) + rng.normal(0.0, NOISE_MM, (t, rig.n_markers, 3))
    return disp, poses


def _fit(rig, disp, poses):
    return RigFit().fit(disp, poses, names=rig.names, rest_positions_mm=rig.rest_positions_mm,
                        marker_names=rig.marker_names, layout_name=rig.layout_name)


def test_rom_take_recovers_the_rig_and_reports_pose_residuals() -> None:
    truth = default_rig()
    disp, poses = _rom_take(truth, np.random.default_rng(7))
    fit = _fit(truth, disp, poses)
    err = fit.rig_.displacements_mm - truth.displacements_mm
    assert float(np.sqrt(np.mean(err**2))) < 0.1  # mm; each field averages 20+ noisy frames
    unseen = [ARKIT_NAMES.index(n) for n in UNSEEN_NAMES]
    assert not fit.rig_.displacements_mm[unseen].any()
    assert set(fit.pose_residual_rms_mm_) == {p.name for p in poses}
    assert all(0.15 < r < 0.25 for r in fit.pose_residual_rms_mm_.values())  # the noise alone
    # The fitted rig solves a take as well as the true one.
    rng = np.random.default_rng(8)
    w = np.zeros((200, 52))
    w[:, ARKIT_NAMES.index("jawOpen")] = rng.random(200)
    w[:, ARKIT_NAMES.index("browInnerUp")] = rng.random(200)
    d = truth.displacements(w) + rng.normal(0.0, NOISE_MM, (200, truth.n_markers, 3))
    assert float(np.abs(fit.rig_.solve_displacements(d) - w).mean()) < 0.05
    # It keeps the ARKit antagonists apart, or the pairs it is given.
    assert fit.rig_.antagonists == ARKIT_ANTAGONISTS
    own = RigFit(antagonists=[("jawLeft", "jawRight"), ("jawOpen", "notAShape")]).fit(
        disp, poses, names=truth.names, rest_positions_mm=truth.rest_positions_mm,
        marker_names=truth.marker_names, layout_name=truth.layout_name)
    assert own.rig_.antagonists == (("jawLeft", "jawRight"),)


def test_a_pose_that_does_not_match_the_take_shows_in_its_residual() -> None:
    truth = default_rig()
    disp, poses = _rom_take(truth, np.random.default_rng(9))
    jaw = next(p for p in poses if p.name == "jawOpen")
    disp[jaw.start + 10 : jaw.stop] *= 0.5  # the performer relaxed half-way through
    fit = _fit(truth, disp, poses)
    assert fit.pose_residual_rms_mm_["jawOpen"] > 1.0
    assert fit.pose_residual_rms_mm_["cheekPuff"] < 0.25


def test_bad_poses_and_fitted_attributes_before_fit() -> None:
    truth = default_rig()
    disp = np.zeros((50, truth.n_markers, 3))
    with pytest.raises(NotFittedError, match="rig_ is not available before fit"):
        _ = RigFit().rig_
    with pytest.raises(ValueError, match="span 5..5 is empty"):
        Pose("x", 5, 5, {"jawOpen": 1.0})
    with pytest.raises(ValueError, match="overlaps another pose"):
        _fit(truth, disp, [Pose("a", 0, 10, {"jawOpen": 1.0}),
                           Pose("b", 5, 15, {"cheekPuff": 1.0})])
    with pytest.raises(ValueError, match="unknown shape 'smile'"):
        _fit(truth, disp, [Pose("a", 0, 10, {"smile": 1.0})])
    with pytest.raises(ValueError, match="pose 'look': eyeLookUpLeft is a gaze or tongue shape"):
        _fit(truth, disp, [Pose("look", 0, 10, {"eyeLookUpLeft": 1.0})])
    with pytest.raises(ValueError, match="ends at 60, the take at 50"):
        _fit(truth, disp, [Pose("a", 40, 60, {"jawOpen": 1.0})])


def test_frames_left_out_by_valid_do_not_enter_the_fit() -> None:
    truth = default_rig()
    disp, poses = _rom_take(truth, np.random.default_rng(11))
    jaw = next(p for p in poses if p.name == "jawOpen")
    valid = np.ones(len(disp), dtype=bool)
    valid[jaw.start : jaw.start + 15] = False
    kept = _fit(truth, disp, poses).rig_.displacements_mm
    disp[~valid] = np.nan  # what a gap too long to fill leaves
    disp[jaw.start] = 1e6  # and anything else: the frame is not read
    fit = RigFit().fit(disp, poses, names=truth.names, rest_positions_mm=truth.rest_positions_mm,
                       marker_names=truth.marker_names, layout_name="face57", valid=valid)
    j = ARKIT_NAMES.index("jawOpen")
    err = fit.rig_.displacements_mm[j] - truth.displacements_mm[j]
    assert float(np.sqrt(np.mean(err**2))) < 0.15  # 5 frames of 0.2 mm noise left
    others = [i for i in range(52) if i != j]
    np.testing.assert_allclose(fit.rig_.displacements_mm[others], kept[others], atol=1e-9)
    assert np.isfinite(fit.pose_residual_rms_mm_["jawOpen"])
    valid[jaw.start : jaw.stop] = False
    with pytest.raises(ValueError, match="pose 'jawOpen': no frame of its span can be fitted"):
        RigFit().fit(disp, poses, names=truth.names, rest_positions_mm=truth.rest_positions_mm,
                     marker_names=truth.marker_names, layout_name="face57", valid=valid)
    with pytest.raises(ValueError, match="pose names repeat"):
        _fit(truth, np.zeros((50, truth.n_markers, 3)),
             [Pose("a", 0, 10, {"jawOpen": 1.0}), Pose("a", 20, 30, {"cheekPuff": 1.0})])
