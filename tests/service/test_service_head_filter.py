"""serve --head-filter one-euro: the head pose through a causal filter before it is applied."""

from __future__ import annotations

import io

import numpy as np
import pytest
from facestream.calibration.kabsch import RigidTransform
from facestream.calibration.pose_filter import OneEuroPoseFilter
from facestream.protocol.frames import MarkerFrame
from facestream.service.config import ConfigError, ServeConfig
from facestream.service.pipeline import FramePipeline
from facestream.service.results import FLAG_HEAD_POSE
from facestream.service.server import StreamServer
from pipeline_helpers import one
from service_helpers import HEAD_IDS, expected_positions, make_frame

MOTION = RigidTransform(
    np.array([[np.cos(0.1), 0, np.sin(0.1)], [0, 1, 0], [-np.sin(0.1), 0, np.cos(0.1)]]),
    np.array([5.0, -3.0, 400.0]),
)


def _moved_frames(model, n: int, noise_mm: float, seed: int = 0) -> list[MarkerFrame]:  # type: ignore[no-untyped-def]
    """A still head in a lab frame, its reference markers noisy; facial markers exact."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        clean = make_frame(model, i, extra_ids=HEAD_IDS)
        pos = np.array(clean.positions_mm)
        pos[-len(HEAD_IDS):] += rng.normal(0.0, noise_mm, size=(len(HEAD_IDS), 3))
        moved = MOTION.apply(pos)
        frames.append(MarkerFrame(i, i * 8333, clean.marker_ids, tuple(map(tuple, moved))))
    return frames


def _errors(model, pipe: FramePipeline, frames: list[MarkerFrame]) -> np.ndarray:  # type: ignore[no-untyped-def]
    errs = []
    for f in frames:
        res = one(pipe, f)
        assert res.flags & FLAG_HEAD_POSE
        errs.append(np.sqrt(np.mean((res.positions_mm - expected_positions(model, f.frame_number))
                                    ** 2)))
    return np.array(errs)


def test_the_filter_removes_head_marker_noise_from_every_marker(model) -> None:  # type: ignore[no-untyped-def]
    # Three nearly collinear forehead markers: a noisy pose, so a large error per frame.
    for noise_mm, gain in ((0.1, 0.6), (0.3, 0.8)):
        frames = _moved_frames(model, 360, noise_mm=noise_mm)
        plain = _errors(model, FramePipeline(model), frames)
        filtered = _errors(model, FramePipeline(model, head_filter=OneEuroPoseFilter(120.0)),
                           frames)
        # After the filter settles (a second), the pose noise on every marker is a fraction
        # (the noisier the pose, the faster it looks, the less the One-Euro filter smooths).
        assert float(np.mean(filtered[120:])) < gain * float(np.mean(plain[120:]))


def test_a_noise_free_still_head_passes_unchanged(model) -> None:  # type: ignore[no-untyped-def]
    frames = _moved_frames(model, 30, noise_mm=0.0)
    pipe = FramePipeline(model, head_filter=OneEuroPoseFilter(120.0))
    plain = FramePipeline(model)
    for f in frames:
        a, b = one(pipe, f), one(plain, f)
        np.testing.assert_allclose(a.positions_mm, b.positions_mm, atol=1e-6)
        np.testing.assert_allclose(a.head_pose, b.head_pose, atol=1e-9)
        np.testing.assert_allclose(a.head_pose[:3], MOTION.translation_mm, atol=1e-6)


def test_serve_option_builds_the_filter_at_the_model_rate(model, model_path) -> None:  # type: ignore[no-untyped-def]
    cfg = ServeConfig(model=str(model_path), source=("udp://127.0.0.1:0",))
    assert StreamServer(cfg.validate(), model, out=io.StringIO()).pipeline.head_filter is None
    cfg_f = ServeConfig(model=str(model_path), source=("udp://127.0.0.1:0",),
                        head_filter="one-euro").validate()
    filt = StreamServer(cfg_f, model, out=io.StringIO()).pipeline.head_filter
    assert isinstance(filt, OneEuroPoseFilter) and filt.rate_hz == model.rate_hz
    assert filt.latency_s() == pytest.approx(0.0796, abs=1e-4)
    with pytest.raises(ConfigError, match="head_filter"):
        ServeConfig(model=str(model_path), source=("replay:///x.log",),
                    head_filter="kalman").validate()
