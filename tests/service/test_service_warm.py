"""Ingest.warm(): re-running the last run changes no output, counter, clock or value."""

from __future__ import annotations

import numpy as np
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
