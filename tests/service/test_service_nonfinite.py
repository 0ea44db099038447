"""Non-finite values from a peer are hidden markers; a processing bug is reported, not fatal."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.service.ingest import Ingest
from facestream.service.pipeline import FramePipeline
from facestream.service.results import FLAG_FILLED
from facestream.service.status import ServerStats
from service_helpers import build_model, expected_positions, make_frame


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_selected_marker_is_filled_not_forwarded(bad: float) -> None:
    model = build_model(head=())
    frame = make_frame(model, 5)
    positions = [list(p) for p in frame.positions_mm]
    positions[2][1] = bad
    frame = MarkerFrame(frame.frame_number, frame.device_time_us, frame.marker_ids,
                        tuple(tuple(p) for p in positions))
    result = FramePipeline(model).process_frame(frame)
    assert result.flags[0] & FLAG_FILLED
    assert np.all(np.isfinite(result.positions_mm[0]))


class ExplodingOnce:
    def __init__(self) -> None:
        self.seen: list[int] = []
        self.last_positions: np.ndarray | None = None

    def offer_batch(self, batch, receive_ns) -> None:
        self.seen.extend(int(f) for f in batch.frame_numbers[: batch.count])
        self.last_positions = batch.positions_mm[batch.count - 1].copy()
        if len(self.seen) == 2:
            raise RuntimeError("sink bug")


def test_a_processing_error_is_reported_and_the_stream_continues() -> None:
    model = build_model(head=())
    sink = ExplodingOnce()
    messages: list[str] = []
    stats = ServerStats()
    ingest = Ingest(FramePipeline(model), stats, sinks=[sink], say=messages.append)
    # Five UDP datagrams handed over at once, each one a separate frame event.
    for i in range(5):
        ingest.on_data("udp", encode_packet(make_frame(model, i)), 0, "test")
    assert sink.seen == [0, 1, 2, 3, 4]
    assert stats.processing_errors == 1
    assert any("sink bug" in m for m in messages)
    np.testing.assert_allclose(sink.last_positions, expected_positions(model, 4), atol=1e-3)


@pytest.mark.parametrize("bad", [1e30, -2e4, np.inf])
def test_implausible_and_infinite_values_are_unobserved_everywhere(bad: float) -> None:
    # A selected marker at 1e30 mm is filled, never forwarded; a head marker
    # at +inf (or 20 m) is left out of the head fit, which the other three
    # reference markers still determine.
    from facestream.protocol.frame_flags import FLAG_HEAD_POSE

    model = build_model(head=(1, 2, 3, 12))  # FH_R, FH_C, FH_L, NBR
    frame = make_frame(model, 6, extra_ids=(1, 2, 3, 12))
    positions = [list(p) for p in frame.positions_mm]
    positions[1][0] = bad  # a selected marker
    frame = MarkerFrame(frame.frame_number, frame.device_time_us, frame.marker_ids,
                        tuple(tuple(p) for p in positions))
    batch = FramePipeline(model).process_frame(frame)
    assert batch.flags[0] & FLAG_FILLED
    assert batch.n_missing[0] == 1
    assert np.all(np.abs(batch.positions_mm[0]) < 1e4)
    # Now a head reference marker.
    frame = make_frame(model, 6, extra_ids=(1, 2, 3, 12))
    positions = [list(p) for p in frame.positions_mm]
    positions[frame.marker_ids.index(1)][2] = bad
    frame = MarkerFrame(6, 0, frame.marker_ids, tuple(tuple(p) for p in positions))
    batch = FramePipeline(model).process_frame(frame)
    assert np.all(np.isfinite(batch.positions_mm[0]))
    assert np.all(np.isfinite(batch.head_pose[0]))
    assert batch.flags[0] & FLAG_HEAD_POSE
    np.testing.assert_allclose(batch.positions_mm[0], expected_positions(model, 6), atol=1e-3)


def test_an_implausible_value_is_caught_beside_an_occluded_marker() -> None:
    # max() of an array with a NaN is NaN: the bound check must not be fooled
    # by an occluded marker in the same frame.
    model = build_model(head=())
    frame = make_frame(model, 5)
    positions = [list(p) for p in frame.positions_mm]
    positions[0][0] = np.nan
    positions[2][1] = 5e6  # 5 km
    frame = MarkerFrame(5, 0, frame.marker_ids, tuple(tuple(p) for p in positions))
    batch = FramePipeline(model).process_frame(frame)
    assert batch.n_missing[0] == 2
    assert np.all(np.abs(batch.positions_mm[0]) < 1e4)
