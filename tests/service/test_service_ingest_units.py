"""A v1 or OSC bridge that sends metres is told on its first frame (as QTM and NatNet are)."""

from __future__ import annotations

from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.service.ingest import Ingest
from facestream.service.pipeline import FramePipeline
from facestream.service.status import ServerStats
from service_helpers import build_model, make_frame


def _ingest(model) -> tuple[Ingest, list[str]]:
    said: list[str] = []
    stats = ServerStats()
    return Ingest(FramePipeline(model, stats=stats), stats, sinks=[], say=said.append), said


def _in_metres(frame: MarkerFrame) -> MarkerFrame:
    positions = tuple(tuple(v / 1000.0 for v in p) for p in frame.positions_mm)
    return MarkerFrame(frame.frame_number, frame.device_time_us, frame.marker_ids, positions)


def test_metres_on_a_udp_source_are_said_once_per_source() -> None:
    model = build_model()
    ingest, said = _ingest(model)
    for i in range(3):
        ingest.on_data("udp", encode_packet(_in_metres(make_frame(model, i))), 0, "udp a")
    ingest.on_data("udp", encode_packet(_in_metres(make_frame(model, 0))), 0, "udp b")
    units = [line for line in said if "UNITS?" in line]
    assert len(units) == 2 and "metres" in units[0]
    assert units[0].startswith("udp a:") and units[1].startswith("udp b:")


def test_mm_says_nothing() -> None:
    model = build_model()
    ingest, said = _ingest(model)
    ingest.on_data("udp", encode_packet(make_frame(model, 0)), 0, "udp a")
    assert not [line for line in said if "UNITS?" in line]
