"""The replay logs committed in replay_logs/ stay readable and decode cleanly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.stream import StreamDecoder
from facestream.service.logfile import read_log

LOG_DIR = Path(__file__).resolve().parents[2] / "replay_logs"
LOGS = sorted(LOG_DIR.glob("*.log"))


@pytest.mark.parametrize("path", LOGS, ids=[p.name for p in LOGS])
def test_committed_log_decodes_without_loss(path: Path) -> None:
    result = read_log(path)
    assert not result.truncated and result.corrupt_records == 0, result.errors
    assert result.header.rate_hz == 120.0
    assert result.header.framing == "serial"
    decoder = StreamDecoder()
    frames: list[MarkerFrame] = []
    for record in result.records:
        decoder.feed(record.payload)
        for event in decoder.events():
            assert isinstance(event, MarkerFrame), f"{path.name}: {event}"
            frames.append(event)
    assert len(frames) == len(result.records)
    numbers = np.array([f.frame_number for f in frames])
    assert np.all(np.diff(numbers) == 1), "frame numbers run on without gaps"
    streamed = tuple(result.header.extra["marker_ids"])
    assert all(f.marker_ids == streamed for f in frames)
    times_us = np.array([r.receive_time_us for r in result.records])
    assert np.allclose(np.diff(times_us), 1e6 / 120.0, atol=1.0), "recorded at 120 Hz"


def test_there_is_a_committed_log() -> None:
    assert LOGS, f"no replay logs in {LOG_DIR}"
