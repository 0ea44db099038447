"""The reconstruction engine: values against the model, occlusion, head motion, marker sets."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration.kabsch import RigidTransform
from facestream.protocol.frames import MarkerFrame
from facestream.service.pipeline import ArrayRun, FramePipeline
from facestream.service.results import FLAG_FILLED, FLAG_HEAD_POSE, FLAG_HELD
from pipeline_helpers import one
from service_helpers import build_model, disp_at, expected_positions, make_frame


def test_reconstruction_is_rest_plus_ct_disp(model):
    pipe = FramePipeline(model)
    for i in range(5):
        res = one(pipe, make_frame(model, i))
        np.testing.assert_allclose(res.positions_mm, expected_positions(model, i), atol=1e-9)
        np.testing.assert_allclose(res.disp_selected_mm, disp_at(i, model.k), atol=1e-9)
        assert res.flags == 0


def test_mesh_vertices_are_rest_mesh_plus_w_disp():
    model = build_model(mesh_vertices=60)
    pipe = FramePipeline(model)
    res = one(pipe, make_frame(model, 3))
    assert res.mesh_vertices_mm is not None
    want = model.mesh.vertices_mm + model.mesh.weights @ disp_at(3, model.k)
    np.testing.assert_allclose(res.mesh_vertices_mm, want, atol=1e-9)
    no_mesh = FramePipeline(model, compute_mesh=False)
    assert one(no_mesh, make_frame(model, 3)).mesh_vertices_mm is None


def test_occluded_selected_marker_is_filled_and_flagged(model):
    pipe = FramePipeline(model)
    res = one(pipe, make_frame(model, 10, occlude=2))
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
        one(pipe, make_frame(model, i, occlude=i % 2))
    assert len(pipe.fill._cache) == 2
    assert pipe.stats.filled == 20


def test_fill_matches_gaussian_conditional_mean(model):
    cov = np.array(
        [[2.0, 1.0, 0.2, 0.1], [1.0, 2.0, 0.3, 0.1], [0.2, 0.3, 2.0, 0.5], [0.1, 0.1, 0.5, 2.0]]
    )
    pipe = FramePipeline(model, fill_covariance=cov)
    res = one(pipe, make_frame(model, 4, occlude=0))
    obs = [1, 2, 3]
    gain = cov[np.ix_([0], obs)] @ np.linalg.inv(cov[np.ix_(obs, obs)])
    want = gain @ disp_at(4, 4)[obs]
    np.testing.assert_allclose(res.disp_selected_mm[0], want[0], rtol=1e-4)


def test_too_few_markers_holds_last_good_frame(model):
    pipe = FramePipeline(model, min_observed_fraction=0.75)
    good = one(pipe, make_frame(model, 1)).positions_mm.copy()
    res = one(pipe, make_frame(model, 2, drop_ids=(40, 36)))
    assert res.flags & FLAG_HELD
    assert res.frame_number == 2
    np.testing.assert_array_equal(res.positions_mm, good)
    assert pipe.stats.held == 1


def test_marker_set_changes_are_reported_with_missing_names(model):
    reports = []
    pipe = FramePipeline(model, on_marker_set=reports.append)
    one(pipe, make_frame(model, 0))
    one(pipe, make_frame(model, 1))
    one(pipe, make_frame(model, 2, drop_ids=(34,)))
    one(pipe, make_frame(model, 3))
    assert [r.ok for r in reports] == [True, False, True]
    assert reports[1].missing_selected == ("LIP_LC (34)",)
    assert "LIP_LC (34)" in reports[1].message(model.model_id)
    assert model.model_id in reports[1].message(model.model_id)


def test_wrong_model_names_every_missing_marker(model):
    reports = []
    pipe = FramePipeline(model, on_marker_set=reports.append)
    frame = MarkerFrame(0, 0, (11, 13, 21), ((0.0, 0.0, 0.0),) * 3)
    res = one(pipe, frame)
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
    res = one(pipe, frame)
    assert res.flags & FLAG_HEAD_POSE
    np.testing.assert_allclose(res.positions_mm, expected_positions(model, 7), atol=1e-6)
    np.testing.assert_allclose(res.head_pose[:3], [5.0, -3.0, 20.0], atol=1e-6)
    # Signed components, w >= 0 on both sides: the pose is the motion itself,
    # not its inverse (whose vector part has the opposite sign).
    want = motion.as_quaternion() * np.sign(motion.as_quaternion()[0])
    got = res.head_pose[3:] * np.sign(res.head_pose[3])
    np.testing.assert_allclose(got, want, atol=1e-6)
    inverse = motion.inverse().as_quaternion()
    assert not np.allclose(got, inverse * np.sign(inverse[0]), atol=1e-3)


def test_coefficient_shape_mismatch_is_a_clear_error(model):
    # The pipeline takes a RegionModelFile, which refuses such a model when it is built.
    import dataclasses

    from facestream.calibration.model_file import ModelFileError

    with pytest.raises(ModelFileError, match=r"coefficients"):
        dataclasses.replace(model, coefficients=np.zeros((2, 3)), model_id="")


def test_single_and_stacked_head_fits_agree_on_near_collinear_markers(model):
    # A live run (runs of one) and a speed-0 replay (one long run) of the
    # same frames must give the same poses: one solver, one degeneracy rule.
    rng = np.random.default_rng(5)
    frames = []
    for i in range(60):
        f = make_frame(model, i, extra_ids=(1, 2, 3))
        pos = np.array(f.positions_mm)
        rows = [f.marker_ids.index(h) for h in model.head_marker_ids if h in f.marker_ids]
        base = pos[rows[0]]
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        for j, r in enumerate(rows):  # head markers on a line, 1 µm off it
            pos[r] = base + 20.0 * j * direction + rng.normal(0, 1e-3, 3)
        frames.append(MarkerFrame(i, 8333 * i, f.marker_ids, tuple(map(tuple, pos))))
    live = FramePipeline(model)
    singles = [one(live, f) for f in frames]
    stacked = FramePipeline(model)
    run = ArrayRun(
        frames[0].marker_ids,
        np.arange(60, dtype=np.int64),
        np.arange(60, dtype=np.int64) * 8333,
        np.stack([f.positions_array() for f in frames]),
    )
    b = stacked.process_batch(run)
    for i, s in enumerate(singles):
        assert s.flags == int(b.flags[i]), i
        np.testing.assert_allclose(s.positions_mm, b.positions_mm[i], atol=1e-9)
        if s.flags & FLAG_HEAD_POSE:
            np.testing.assert_allclose(s.head_pose, b.head_pose[i], atol=1e-9)


def test_head_fit_rms_is_reported_per_frame(model):
    clean = make_frame(model, 7, extra_ids=(1, 2, 3))
    pipe = FramePipeline(model)
    b = pipe.process_frame(clean)
    assert b.flags[0] & FLAG_HEAD_POSE
    assert b.head_rms_mm[0] < 1e-6
    # One head marker slid 3 mm along x: the rigid fit cannot follow it.
    pos = np.array(clean.positions_mm)
    pos[clean.marker_ids.index(1), 0] += 3.0
    b = pipe.process_frame(MarkerFrame(8, 0, clean.marker_ids, tuple(map(tuple, pos))))
    assert 0.5 < b.head_rms_mm[0] < 3.0
    # Without head markers there is no fit, and no RMS.
    b = pipe.process_frame(make_frame(model, 9))
    assert np.isnan(b.head_rms_mm[0])


class _WritingSink:
    """R2's sink: it scales the displacements it is offered, in place."""

    def offer_batch(self, batch, receive_ns) -> None:
        batch.disp_selected_mm[: batch.count] *= 0.5


def test_a_sink_cannot_write_into_the_batches_it_is_offered():
    # Held frames repeat the last good frame from these buffers: a sink that
    # wrote there would change frames still to come, so every array is read-only.
    model = build_model(mesh_vertices=12)
    pipe = FramePipeline(model, mesh_every_frame=True)
    batch = pipe.process_frame(make_frame(model, 1))
    with pytest.raises(ValueError, match="read-only"):
        _WritingSink().offer_batch(batch, np.zeros(1, dtype=np.int64))
    names = ("frame_numbers", "device_times_us", "flags", "positions_mm", "disp_selected_mm")
    names += ("head_pose", "head_rms_mm", "n_missing", "unobserved", "mesh_t_mm")
    assert [n for n in names if getattr(batch, n).flags.writeable] == []
    assert not batch.wire_flags().flags.writeable
    # The pipeline itself still writes: a held frame repeats frame 1's displacements.
    held = pipe.process_frame(make_frame(model, 2, occlude=None, drop_ids=model.selected_ids[1:]))
    assert held is batch and held.flags[0] & FLAG_HELD
    np.testing.assert_allclose(held.disp_selected_mm[0], disp_at(1, model.k), atol=1e-9)
    run = pipe.process_batch(_run_of(model, range(3, 70)))  # more rows: a new allocation
    assert run.count == 67 and not run.positions_mm.flags.writeable
    np.testing.assert_allclose(run.disp_selected_mm[66], disp_at(69, model.k), atol=1e-9)


def _run_of(model, numbers) -> ArrayRun:
    frames = [make_frame(model, i) for i in numbers]
    return ArrayRun(
        frames[0].marker_ids,
        np.array([f.frame_number for f in frames], dtype=np.int64),
        np.array([f.device_time_us for f in frames], dtype=np.int64),
        np.array([f.positions_mm for f in frames], dtype=np.float64),
    )
