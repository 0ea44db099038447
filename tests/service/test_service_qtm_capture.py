"""``serve --record-with-capture``: the log holds the frames of QTM's capture (Motive's recording).

The emulators start and stop a capture a fixed time after streaming began;
the frames flow to OSC before, during and after it, and the log must hold
exactly the ones OSC sent while it ran.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
from collections.abc import AsyncIterator

import pytest
import qtm_rt
from facestream.protocol.batch import decode_datagrams
from facestream.protocol.stream import CorruptFrame
from facestream.service.config import ConfigError, ServeConfig
from facestream.service.emulators.natnet import NatNetEmulator
from facestream.service.emulators.qtm import QtmEmulator
from facestream.service.logfile import read_replay
from facestream.service.server import StreamServer
from service_helpers import RunningServer, osc_messages, running_server
from test_service_qtm import take_of_model

TIMEOUT_S = 40


def recorded_numbers(log) -> list[int]:
    replay = read_replay(log)
    runs = [
        r
        for r in decode_datagrams([p for _, p in replay.records])
        if not isinstance(r, CorruptFrame)
    ]
    return [int(n) for r in runs for n in r.frame_numbers]


def sent_numbers(datagrams) -> list[int]:
    return [int(osc_messages(d)["/face/frame"][0]) for d in datagrams]


def check_log_is_the_capture(log, datagrams, *, at_least: int) -> list[int]:
    """The log holds every frame OSC sent from its first to its last, and nothing outside."""
    recorded = recorded_numbers(log)
    sent = sent_numbers(datagrams)
    assert recorded == sorted(recorded) and len(recorded) >= at_least
    assert sent[0] < recorded[0] and recorded[-1] < sent[-1]  # frames before and after it
    assert recorded == [n for n in sent if recorded[0] <= n <= recorded[-1]]
    return recorded


@contextlib.asynccontextmanager
async def recording_with_capture(model, url: str, log) -> AsyncIterator[RunningServer]:
    """``serve --source URL --record LOG --record-with-capture``, within TIMEOUT_S."""
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=(url,), record=str(log), record_with_capture=True) as srv,
    ):
        yield srv


async def record_one_capture(model, em, scheme: str, log, lines: tuple[str, ...]):
    """Serve from ``em`` with ``--record-with-capture`` until its capture has come and gone.

    Waits for each of ``lines`` in turn (the server's own words about the
    capture), then for 20 more frames at OSC. Returns the first line matching
    each, and every datagram OSC received.
    """
    port = await em.start()
    try:
        async with recording_with_capture(model, f"{scheme}://127.0.0.1:{port}", log) as srv:
            said = [(await srv.wait_for_line(lambda line, w=w: w in line))[0] for w in lines]
            await srv.wait_for_frames(len(srv.datagrams) + 20)
            datagrams = list(srv.datagrams)
            await srv.stop()
    finally:
        await em.close()
    return said, datagrams


@pytest.mark.asyncio
async def test_qtm_capture_started_and_stopped_bound_the_recording(model, tmp_path):
    log = tmp_path / "capture.log"
    em = QtmEmulator(take_of_model(model, 1200), loop=True, capture_s=(0.5, 1.0))
    lines = (
        "waits for the capture to start",
        "capture 1 started: recording to",
        "capture 1 stopped",
    )
    said, datagrams = await record_one_capture(model, em, "qtm", log, lines)
    # 0.5 s at 120 Hz is 60 frames; those right after the start wait for the labels to be
    # read again, and are recorded then (the labels did not change).
    recorded = check_log_is_the_capture(log, datagrams, at_least=40)
    assert len(recorded) <= 70
    assert f"{len(recorded)} records in" in said[2]


@pytest.mark.asyncio
async def test_a_server_that_connects_during_a_capture_records_at_once(model, tmp_path):
    log = tmp_path / "late.log"
    em = QtmEmulator(take_of_model(model, 1200), loop=True, capture_s=(0.1, 60.0))
    port = await em.start()
    first = await qtm_rt.connect("127.0.0.1", port=port)  # the lab's own client starts QTM
    try:
        assert first is not None
        await first.stream_frames(components=["3d"], on_packet=lambda _: None)
        await asyncio.sleep(0.4)  # the capture runs when the server connects
        async with recording_with_capture(model, f"qtm://127.0.0.1:{port}", log) as srv:
            await srv.wait_for_line(lambda line: "capture 1 started" in line)
            await srv.wait_for_frames(30)
            datagrams = list(srv.datagrams)
            await srv.stop()
    finally:
        first.disconnect()
        await em.close()
    recorded = recorded_numbers(log)
    assert recorded[: len(datagrams)] == sent_numbers(datagrams)[: len(recorded)]
    assert len(recorded) >= 30


@pytest.mark.asyncio
async def test_motive_recording_bit_bounds_the_recording(model, tmp_path):
    log = tmp_path / "motive.log"
    em = NatNetEmulator(take_of_model(model, 1200), loop=True, capture_s=(0.5, 1.0))
    lines = ("Motive started recording", "Motive stopped recording")
    said, datagrams = await record_one_capture(model, em, "natnet", log, lines)
    recorded = check_log_is_the_capture(log, datagrams, at_least=40)
    assert len(recorded) <= 70
    assert f"at frame {recorded[0]}" in said[0]


@pytest.mark.parametrize(
    ("source", "record"),
    [("udp://127.0.0.1:0", "x.log"), ("qtm://127.0.0.1", None)],
)
def test_record_with_capture_needs_a_recording_and_a_capturing_source(model, source, record):
    config = ServeConfig(
        model="in-memory", source=(source,), record=record, record_with_capture=True
    ).validate()
    with pytest.raises(ConfigError, match="--record-with-capture"):
        StreamServer(config, model, out=io.StringIO())
