"""LabRecorder's view of ``serve --lsl``: a replay recorded through pylsl inlets into XDF.

An inlet per stream (no post-processing, as LabRecorder records) pulls what
the server publishes while it replays a 120 Hz log at speed 1; the samples
and the streams' full XML go into an XDF file (tests/service/xdf_writer.py,
after the XDF specification), and ``pyxdf.load_xdf`` reads it back. The
checks are those of an analysis script: the stream type, the channel types
and markers, one sample per frame sent, and time stamps that carry the
device's timing (p99 jitter < 1 ms) however busy this machine's loop is.
"""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import numpy as np
import pytest
from facestream.protocol.frame_flags import FLAG_HEAD_POSE
from lsl_xdf_helpers import (
    N_FRAMES,
    WAIT_S,
    Recorder,
    check_recorded_session,
    lsl_replay_server,
    stamp_jitter_ms,
    write_replay_log,
)
from xdf_writer import write_xdf

pylsl = pytest.importorskip("pylsl")
pyxdf = pytest.importorskip("pyxdf")

pytestmark = pytest.mark.asyncio


async def test_a_replay_recorded_into_xdf_reads_back_as_mocap(model, tmp_path: Path) -> None:
    log = tmp_path / "replay.log"
    write_replay_log(log, model)
    name = f"facestream-xdf-{os.getpid()}"
    server = lsl_replay_server(model, log, name)
    recorder = Recorder([name, f"{name}-frames"])
    recorder.start()
    await asyncio.to_thread(recorder.ready.wait, WAIT_S)
    assert recorder.error is None, recorder.error
    summary = await asyncio.wait_for(server.run(install_signals=False), WAIT_S)
    recorder.stop.set()
    await asyncio.to_thread(recorder.join, WAIT_S)
    assert recorder.error is None, recorder.error
    assert summary.reason == "end of replay" and summary.frames_out == N_FRAMES

    path = tmp_path / "session.xdf"
    write_xdf(path, recorder.streams)
    session = check_recorded_session(path, model, name)
    # Stricter than any recorder must be: the intervals are the device's (here
    # exactly 8333 µs), not the loop's; push-time stamps of the same replay
    # were 0.1-0.3 ms off at p95.
    jitter_ms = stamp_jitter_ms(session.stamps)
    assert np.percentile(jitter_ms, 95) < 0.02, np.percentile(jitter_ms, 95)

    fi, labels = session.info, session.labels
    assert fi[:, labels.index("device_time_us")].tolist() == [i * 8333 for i in range(N_FRAMES)]
    np.testing.assert_array_equal(fi[:, labels.index("frame_flags")], session.data[:, -1])
    # No head markers in these frames: no pose, its flag clear, the identity kept.
    assert not np.any(fi[:, labels.index("frame_flags")].astype(int) & FLAG_HEAD_POSE)
    assert "lip_aperture" in labels and "unobserved_LIP_LCN" in labels
