"""The reconstruction engine: values against the model, occlusion, head motion, marker sets."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration.kabsch import RigidTransform
from facestream.protocol.frames import MarkerFrame
from facestream.service.pipeline import FLAG_FILLED, FLAG_HEAD_POSE, FLAG_HELD, FramePipeline
from service_helpers import build_model, disp_at, expected_positions, make_frame


def test_reconstruction_is_rest_plus_ct_disp(model):
    pipe = FramePipeline(model)
    for i in range(5):
        res = pipe.process(make_frame(model, i))
        np.testing.assert_allclose(res.positions_mm, expected_positions(model, i), atol=1e-9)
        np.testing.assert_allclose(res.disp_selected_mm, disp_at(i, model.k), atol=1e-9)
        assert res.flags == 0


def test_mesh_vertices_are_rest_mesh_plus_w_disp():
    model = build_model(mesh_vertices=60)
    pipe = FramePipeline(model)
    res = pipe.process(make_frame(model, 3))
    assert res.mesh_vertices_mm is not None
    want = model.mesh.vertices_mm + model.mesh.weights @ disp_at(3, model.k)
    np.testing.assert_allclose(res.mesh_vertices_mm, want, atol=1e-9)
    assert FramePipeline(model, compute_mesh=False).result.mesh_vertices_mm is None


def test_occluded_selected_marker_is_filled_and_flagged(model):
    pipe = FramePipeline(model)
    res = pipe.process(make_frame(model, 10, occlude=2))
    assert res.flags & FLAG_FILLED
    assert res.n_missing == 1
    assert np.all(np.isfinite(res.positions_mm))
    # The observed selected markers are passed through exactly.
    sel = [model.layout.index_of_id(i) for i in model.selected_ids]
    want = expected_positions(model, 10)
    for j in (0, 1, 3):
        np.testing.assert_allclose(res.positions_mm[sel[j]], want[sel[j]], atol=1e-9)


def test_fill_solve_is_cached_per_pattern(model):
    pipe = FramePipeline(model)
    for i in range(20):
        pipe.process(make_frame(model, i, occlude=i % 2))
    assert len(pipe._fill_cache) == 2
    assert pipe.filled_frames == 20


def test_fill_matches_gaussian_conditional_mean(model):
    cov = np.array(
        [[2.0, 1.0, 0.2, 0.1], [1.0, 2.0, 0.3, 0.1], [0.2, 0.3, 2.0, 0.5], [0.1, 0.1, 0.5, 2.0]]
    )
    pipe = FramePipeline(model, fill_covariance=cov)
    res = pipe.process(make_frame(model, 4, occlude=0))
    obs = [1, 2, 3]
    gain = cov[np.ix_([0], obs)] @ np.linalg.inv(cov[np.ix_(obs, obs)])
    want = gain @ disp_at(4, 4)[obs]
    np.testing.assert_allclose(res.disp_selected_mm[0], want[0], rtol=1e-4)


def test_too_few_markers_holds_last_good_frame(model):
    pipe = FramePipeline(model, min_observed_fraction=0.75)
    good = pipe.process(make_frame(model, 1)).positions_mm.copy()
    res = pipe.process(make_frame(model, 2, drop_ids=(40, 36)))
    assert res.flags & FLAG_HELD
    assert res.frame_number == 2
    np.testing.assert_array_equal(res.positions_mm, good)
    assert pipe.held_frames == 1


def test_marker_set_changes_are_reported_with_missing_names(model):
    reports = []
    pipe = FramePipeline(model, on_marker_set=reports.append)
    pipe.process(make_frame(model, 0))
    pipe.process(make_frame(model, 1))
    pipe.process(make_frame(model, 2, drop_ids=(34,)))
    pipe.process(make_frame(model, 3))
    assert [r.ok for r in reports] == [True, False, True]
    assert reports[1].missing_selected == ("LIP_LC (34)",)
    assert "LIP_LC (34)" in reports[1].message(model.model_id)
    assert model.model_id in reports[1].message(model.model_id)


def test_wrong_model_names_every_missing_marker(model):
    reports = []
    pipe = FramePipeline(model, on_marker_set=reports.append)
    frame = MarkerFrame(0, 0, (11, 13, 21), ((0.0, 0.0, 0.0),) * 3)
    res = pipe.process(frame)
    assert res.flags & FLAG_HELD
    text = reports[0].message()
    for name in ("LIP_LCN (40)", "LIP_UC (36)", "LIP_LC (34)", "LIP_RC (38)"):
        assert name in text
    assert reports[0].ignored_ids == (11, 13, 21)


def test_head_motion_is_removed_and_pose_reported(model):
    angle = np.deg2rad(10.0)
    rot = np.array(
        [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    )
    motion = RigidTransform(rot, np.array([5.0, -3.0, 20.0]))
    clean = make_frame(model, 7, extra_ids=(1, 2, 3))
    moved = motion.apply(np.array(clean.positions_mm))
    frame = MarkerFrame(7, 0, clean.marker_ids, tuple(map(tuple, moved)))
    pipe = FramePipeline(model)
    res = pipe.process(frame)
    assert res.flags & FLAG_HEAD_POSE
    np.testing.assert_allclose(res.positions_mm, expected_positions(model, 7), atol=1e-6)
    np.testing.assert_allclose(res.head_pose[:3], [5.0, -3.0, 20.0], atol=1e-6)
    np.testing.assert_allclose(np.abs(res.head_pose[3:]), np.abs(motion.as_quaternion()), atol=1e-6)


def test_coefficient_shape_mismatch_is_a_clear_error(model):
    class Bad:
        layout = model.layout
        selected_ids = model.selected_ids
        head_marker_ids = ()
        rest_positions_mm = model.rest_positions_mm
        coefficients = np.zeros((2, 3))
        model_id = "bad"

    with pytest.raises(ValueError, match=r"model bad: coefficients have shape \(2, 3\)"):
        FramePipeline(Bad())


def test_fast_rigid_equals_calibration_kabsch():
    from facestream.calibration.kabsch import fit_rigid
    from facestream.service.pipeline import fast_rigid

    rng = np.random.default_rng(3)
    for _ in range(20):
        src = rng.normal(0, 50, size=(4, 3))
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        rot = np.array(
            [
                [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
            ]
        )
        tgt = src @ rot.T + rng.normal(0, 20, 3) + rng.normal(0, 0.5, size=(4, 3))
        ref = fit_rigid(src, tgt)
        got = fast_rigid(src, tgt)
        assert got is not None
        np.testing.assert_allclose(got[0], ref.rotation, atol=1e-8)
        np.testing.assert_allclose(got[1], ref.translation_mm, atol=1e-6)
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    assert fast_rigid(line, line + 1.0) is None


def test_pipeline_accepts_calibration_kabsch(model):
    from facestream.calibration.kabsch import fit_rigid

    frame = make_frame(model, 7, extra_ids=(1, 2, 3))
    a = FramePipeline(model).process(frame).positions_mm.copy()
    b = FramePipeline(model, fit_rigid=fit_rigid).process(frame).positions_mm
    np.testing.assert_allclose(a, b, atol=1e-9)
