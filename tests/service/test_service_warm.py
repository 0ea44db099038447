"""Ingest.warm(): re-running the last run changes no output, counter, clock or value."""

from __future__ import annotations

import numpy as np
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.service.ingest import Ingest
from facestream.service.osc_output import ModelOscEncoder, OscFanout
from facestream.service.pipeline import FramePipeline
from facestream.service.status import ServerStats
from service_helpers import build_model, expected_positions, make_frame


class CountingSink:
    def __init__(self) -> None:
        self.offers = 0
        self.last_positions: np.ndarray | None = None

    def offer_batch(self, batch, receive_ns) -> None:
        self.offers += batch.count
        self.last_positions = np.array(batch.positions_mm[batch.count - 1])


def test_warm_before_any_frame_is_a_no_op() -> None:
    model = build_model(head=())
    stats = ServerStats()
    ingest = Ingest(FramePipeline(model, stats=stats), stats, say=lambda _m: None)
    ingest.warm()
    assert stats == ServerStats()


def test_warm_sends_and_counts_nothing_and_keeps_the_values() -> None:
    model = build_model(head=())
    sink = CountingSink()
    stats = ServerStats()
    fanout = OscFanout(ModelOscEncoder(model), [])
    ingest = Ingest(
        FramePipeline(model, stats=stats), stats, fanout=fanout, sinks=[sink], say=lambda _m: None
    )
    for i in range(3):
        ingest.on_data("udp", encode_packet(make_frame(model, i)), 0, "test")
    before = (stats.frames_in, stats.frames_out, stats.filled, stats.held, sink.offers)
    clock_before = fanout.encoder.clock.snapshot()
    values = np.array(sink.last_positions)
    for _ in range(5):
        ingest.warm()
    after = (stats.frames_in, stats.frames_out, stats.filled, stats.held, sink.offers)
    assert after == before
    assert fanout.encoder.clock.snapshot() == clock_before
    np.testing.assert_allclose(values, expected_positions(model, 2), atol=1e-3)
    # The next real frame is reconstructed as if warm() had never run.
    ingest.on_data("udp", encode_packet(make_frame(model, 3)), 0, "test")
    np.testing.assert_allclose(sink.last_positions, expected_positions(model, 3), atol=1e-3)
    assert stats.frames_out == before[1] + 1


def test_warm_leaves_the_head_pose_filter_as_it_was() -> None:
    from facestream.calibration.pose_filter import OneEuroPoseFilter

    model = build_model()  # with head markers, noisy: the filter has work to do

    def outputs(warm: bool) -> np.ndarray:
        stats = ServerStats()
        sink = CountingSink()
        pipeline = FramePipeline(model, stats=stats, head_filter=OneEuroPoseFilter(120.0))
        ingest = Ingest(pipeline, stats, sinks=[sink], say=lambda _m: None)
        out = []
        rng = np.random.default_rng(0)
        for i in range(20):
            frame = make_frame(model, i, extra_ids=tuple(model.head_marker_ids))
            pos = np.array(frame.positions_mm)
            n_head = len(model.head_marker_ids)
            pos[-n_head:] += rng.normal(0.0, 0.3, (n_head, 3))
            frame = MarkerFrame(i, i * 8333, frame.marker_ids, tuple(map(tuple, pos)))
            ingest.on_data("udp", encode_packet(frame), 0, "test")
            out.append(np.array(sink.last_positions))
            if warm:
                ingest.warm()  # the replay warms before every deadline
        return np.array(out)

    np.testing.assert_array_equal(outputs(warm=True), outputs(warm=False))


class RaisesOnFrame:
    """A sink with a bug that shows on one frame."""

    def __init__(self, frame_number: int) -> None:
        self.frame_number = frame_number

    def offer_batch(self, batch, receive_ns) -> None:
        if int(batch.frame_numbers[batch.count - 1]) == self.frame_number:
            raise RuntimeError("sink bug")


def test_warm_after_a_sink_error_reruns_the_run_that_failed() -> None:
    # The run and its batch are kept together: a sink that raised must not
    # leave warm() re-running the previous run, which would take the
    # pipeline's last good frame back one frame (what a held frame repeats).
    model = build_model(head=())

    def held_output(warm: bool) -> np.ndarray:
        stats = ServerStats()
        sink = CountingSink()
        ingest = Ingest(
            FramePipeline(model, stats=stats),
            stats,
            sinks=[RaisesOnFrame(2), sink],
            say=lambda _m: None,
        )
        for i in range(3):
            ingest.on_data("udp", encode_packet(make_frame(model, i)), 0, "test")
        assert stats.processing_errors == 1
        if warm:
            ingest.warm()
        ids = tuple(model.selected_ids)
        hidden = MarkerFrame(3, 3 * 8333, ids, tuple((np.nan, np.nan, np.nan) for _ in ids))
        ingest.on_data("udp", encode_packet(hidden), 0, "test")
        assert stats.held == 1
        return np.array(sink.last_positions)

    np.testing.assert_allclose(held_output(warm=False), expected_positions(model, 2), atol=1e-3)
    np.testing.assert_array_equal(held_output(warm=True), held_output(warm=False))
