"""The pipeline's plain path (all selected markers, no head markers) against the general one.

A run takes the plain path when one dot product proves every selected
coordinate finite and within ``max_abs_mm``; anything it cannot prove goes
through the general path. These tests pin down that the route never shows
in the result: values near the bound, corrupt values, and the per-frame
fields a general run leaves behind in the reused buffers.
"""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.service.pipeline import ArrayRun, FramePipeline
from facestream.service.results import FLAG_FILLED, FLAG_HEAD_POSE
from service_helpers import build_model, disp_at, expected_positions, make_frame


def _with_value(frame: MarkerFrame, marker: int, axis: int, value: float) -> MarkerFrame:
    positions = [list(p) for p in frame.positions_mm]
    positions[marker][axis] = value
    return MarkerFrame(
        frame.frame_number,
        frame.device_time_us,
        frame.marker_ids,
        tuple(tuple(p) for p in positions),
    )


def _run(frames: list[MarkerFrame]) -> ArrayRun:
    return ArrayRun(
        frames[0].marker_ids,
        np.array([f.frame_number for f in frames], dtype=np.int64),
        np.array([f.device_time_us for f in frames], dtype=np.int64),
        np.array([f.positions_array() for f in frames]),
    )


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e30, 1e200, -10_000.5])
def test_a_corrupt_selected_value_is_filled_on_a_plain_marker_set(bad: float) -> None:
    model = build_model(head=())
    pipe = FramePipeline(model)
    batch = pipe.process_frame(_with_value(make_frame(model, 3), 1, 2, bad))
    assert batch.flags[0] & FLAG_FILLED
    assert batch.n_missing[0] == 1
    assert batch.unobserved[0].tolist() == [False, True, False, False]
    assert np.all(np.abs(batch.positions_mm[0]) < 1e3)


def test_a_plausible_value_far_from_rest_is_reconstructed_not_filled() -> None:
    # 9.999 m is within the 10 m bound: not a gap, however far from rest.
    # (The plain path's dot product cannot clear it; the general path must.)
    model = build_model(head=())
    frame = _with_value(make_frame(model, 3), 1, 2, 9_999.0)
    batch = FramePipeline(model).process_frame(frame)
    assert batch.flags[0] == 0 and batch.n_missing[0] == 0
    disp = disp_at(3, model.k)
    disp[1, 2] = 9_999.0 - model.rest_positions_mm[model.layout.index_of_id(36)][2]
    want = model.rest_positions_mm + model.reconstruct(disp)
    np.testing.assert_allclose(batch.positions_mm[0], want, atol=1e-9)


def test_the_bound_is_the_configured_one_on_either_path() -> None:
    model = build_model(head=())
    pipe = FramePipeline(model, max_abs_mm=500.0)
    assert pipe.process_frame(_with_value(make_frame(model, 3), 0, 0, 499.0)).flags[0] == 0
    batch = pipe.process_frame(_with_value(make_frame(model, 4), 0, 0, 501.0))
    assert batch.flags[0] & FLAG_FILLED


def test_frames_after_a_general_run_get_a_plain_frames_fields() -> None:
    # A run with gaps writes flags, counts and masks into the reused buffers;
    # the clean runs after it must not read them back.
    model = build_model(head=())
    pipe = FramePipeline(model)
    gappy = [make_frame(model, i, occlude=i % 4) for i in range(5)]
    b = pipe.process_batch(_run(gappy))
    assert (b.flags[:5] & FLAG_FILLED).all() and b.unobserved[:5].any()
    for frames in ([make_frame(model, 5)], [make_frame(model, i) for i in range(6, 12)]):
        b = pipe.process_batch(_run(frames))
        n = len(frames)
        assert b.flags[:n].tolist() == [0] * n
        assert b.n_missing[:n].tolist() == [0] * n
        assert not b.unobserved[:n].any()
        assert np.isnan(b.head_rms_mm[:n]).all()
        for j, f in enumerate(frames):
            np.testing.assert_allclose(
                b.positions_mm[j], expected_positions(model, f.frame_number), atol=1e-9
            )


def test_a_frame_without_head_markers_after_one_with_them_has_no_pose() -> None:
    model = build_model(head=(1, 2, 3, 12))
    pipe = FramePipeline(model)
    b = pipe.process_frame(make_frame(model, 2, extra_ids=(1, 2, 3, 12)))
    assert b.flags[0] & FLAG_HEAD_POSE and np.isfinite(b.head_rms_mm[0])
    b = pipe.process_frame(make_frame(model, 3))
    assert b.flags[0] == 0
    assert np.isnan(b.head_rms_mm[0])
    np.testing.assert_allclose(b.positions_mm[0], expected_positions(model, 3), atol=1e-9)


def test_a_held_frame_repeats_the_last_plain_frame_bit_for_bit() -> None:
    model = build_model(head=())
    pipe = FramePipeline(model, min_observed_fraction=0.75)
    good = pipe.process_frame(make_frame(model, 1))
    want = good.positions_mm[0].copy(), good.disp_selected_mm[0].copy()
    held = pipe.process_frame(make_frame(model, 2, drop_ids=(40, 36)))
    np.testing.assert_array_equal(held.positions_mm[0], want[0])
    np.testing.assert_array_equal(held.disp_selected_mm[0], want[1])


def test_a_clean_head_frame_after_a_filled_one_reports_nothing_missing() -> None:
    # Head markers: both frames take the general path; the second must not
    # inherit the first one's gap count or mask.
    model = build_model(head=(1, 2, 3, 12))
    pipe = FramePipeline(model)
    b = pipe.process_frame(make_frame(model, 2, occlude=1, extra_ids=(1, 2, 3, 12)))
    assert b.flags[0] & FLAG_FILLED and b.n_missing[0] == 1 and b.unobserved[0, 1]
    b = pipe.process_frame(make_frame(model, 3, extra_ids=(1, 2, 3, 12)))
    assert b.flags[0] == FLAG_HEAD_POSE
    assert b.n_missing[0] == 0 and not b.unobserved[0].any()
    np.testing.assert_allclose(b.positions_mm[0], expected_positions(model, 3), atol=1e-6)


def test_a_run_with_fewer_positions_than_marker_ids_is_refused_naming_the_frame() -> None:
    model = build_model(head=())
    frames = [make_frame(model, 7)]
    run = _run(frames)
    short = ArrayRun(
        run.marker_ids, run.frame_numbers, run.device_times_us, run.positions_mm[:, :3]
    )
    with pytest.raises(ValueError, match=r"frame 7: a run of 4 marker ids carries positions of 3"):
        FramePipeline(model).process_batch(short)
