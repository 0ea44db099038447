"""Ingest.warm(): re-running the last frame changes no output, counter or value."""

from __future__ import annotations

import numpy as np
from facestream.protocol.marker_packet import encode_packet
from facestream.service.pipeline import FramePipeline
from facestream.service.server import Ingest
from facestream.service.status import ServerStats
from service_helpers import build_model, expected_positions, make_frame


class CountingSink:
    def __init__(self) -> None:
        self.offers = 0
        self.last_positions: np.ndarray | None = None

    def offer(self, result, receive_ns: int) -> None:
        self.offers += 1
        self.last_positions = np.array(result.positions_mm)


def test_warm_before_any_frame_is_a_no_op() -> None:
    model = build_model(head=())
    ingest = Ingest(FramePipeline(model), ServerStats(), say=lambda _m: None)
    ingest.warm()
    assert ingest.pipeline.frames == 0


def test_warm_sends_and_counts_nothing_and_keeps_the_values() -> None:
    model = build_model(head=())
    sink = CountingSink()
    stats = ServerStats()
    ingest = Ingest(FramePipeline(model), stats, sinks=[sink], say=lambda _m: None)
    for i in range(3):
        ingest.on_data("udp", encode_packet(make_frame(model, i)), 0, "test")
    before = (ingest.pipeline.frames, stats.frames_in, stats.frames_out, sink.offers)
    result = ingest.pipeline.result
    values = np.array(result.positions_mm)
    for _ in range(5):
        ingest.warm()
    after = (ingest.pipeline.frames, stats.frames_in, stats.frames_out, sink.offers)
    assert after == before
    np.testing.assert_allclose(result.positions_mm, values, rtol=0, atol=0)
    np.testing.assert_allclose(values, expected_positions(model, 2), atol=1e-3)
