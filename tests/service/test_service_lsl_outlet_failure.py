"""Outlets that cannot be made mid-stream cost LSL alone, never the stream or the server.

A live source's LSL outlets are made once the stream's rate is known: from
``offer_batch`` (the rate measured), from ``run`` (the wait for a rate is
over), from ``drain`` (a stream that ended first) or from QTM's
``announce_rate``. liblsl failing there (``StreamOutlet`` patched to raise
here) turns the sink off: the error is counted and said once, the frames it
held are counted as dropped, and the OSC output, the sinks after LSL and the
server go on.
"""

from __future__ import annotations

import asyncio
import os
from typing import Any

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.service.lsl_output import LslSink
from facestream.service.results import BatchResult
from service_helpers import make_frame, running_server, status_fields

PERIOD_US = 5000  # 200 Hz: 101 frames span the 0.5 s that measure the rate
ERROR = "RuntimeError: could not create stream outlet (patched)"


@pytest.fixture
def failing_outlets(monkeypatch: pytest.MonkeyPatch) -> None:
    pylsl = pytest.importorskip("pylsl")

    def refuse(*_args: Any, **_kwargs: Any) -> None:
        raise RuntimeError("could not create stream outlet (patched)")

    monkeypatch.setattr(pylsl, "StreamOutlet", refuse)


def _batch(number: int) -> BatchResult:
    batch = BatchResult(1, 2, 1)
    batch.count = 1
    batch.frame_numbers[0] = number
    batch.device_times_us[0] = number * PERIOD_US
    return batch


def _sink(said: list[str]) -> LslSink:
    """A live stream's sink (no rate yet), as the server makes it for a udp:// source."""
    labels = [f"M{m}_{a}" for m in range(2) for a in "xyz"]
    name = f"facestream-outlet-failure-{os.getpid()}"
    return LslSink(
        labels,
        None,
        name=name,
        model_rate_hz=120.0,
        measure_wait_s=0.1,
        consumer_wait_s=0.0,
        say=said.append,
    )


def _offer(sink: LslSink, first: int, n: int) -> None:
    for i in range(first, first + n):
        sink.offer_batch(_batch(i), np.zeros(1, dtype=np.int64))


def _assert_off(sink: LslSink, said: list[str], held: int) -> None:
    assert sink.disabled and sink.outlet is None and sink.info_outlet is None
    assert [line for line in said if "unavailable" in line] == [
        f"LSL outlet {sink.stream_name} unavailable ({ERROR}); running without it"
    ]
    status = sink.status()
    assert (status.sent, status.dropped, status.errors) == (0, held, 1)
    assert status.note == f"last error: {ERROR}"


@pytest.mark.usefixtures("failing_outlets")
def test_outlets_that_fail_on_the_measured_rate_turn_the_sink_off_once() -> None:
    said: list[str] = []
    sink = _sink(said)
    _offer(sink, 0, 100)  # 0.495 s of device time: held, no outlet asked for yet
    assert not sink.disabled
    _offer(sink, 100, 100)  # the 101st frame measures 200 Hz: the outlets fail
    _assert_off(sink, said, held=101)
    sink.announce_rate(200.0, "QTM's frequency")  # a later rate asks liblsl no more
    asyncio.run(sink.drain())
    assert len(sink.queue) == 0
    _assert_off(sink, said, held=101)
    sink.close()


@pytest.mark.usefixtures("failing_outlets")
def test_outlets_that_fail_when_runs_wait_is_over_do_not_end_run() -> None:
    said: list[str] = []
    sink = _sink(said)

    async def main() -> None:
        task = asyncio.create_task(sink.run())
        _offer(sink, 0, 3)  # three frames, then the device pauses: too few to measure
        async with asyncio.timeout(10):
            while not sink.disabled:
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.05)
        assert not task.done()  # in the server's TaskGroup: an error here stops the server
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())
    _assert_off(sink, said, held=3)


@pytest.mark.usefixtures("failing_outlets")
@pytest.mark.parametrize("path", ["drain", "announce_rate"])
def test_outlets_that_fail_at_the_end_or_on_qtms_rate_raise_nothing(path: str) -> None:
    said: list[str] = []
    sink = _sink(said)
    _offer(sink, 0, 3)
    if path == "drain":  # a stream that ended before its rate was known
        asyncio.run(sink.drain())
    else:
        sink.announce_rate(200.0, "QTM's frequency")
    _assert_off(sink, said, held=3)
    _offer(sink, 3, 5)  # later frames: offered to a sink that is off
    _assert_off(sink, said, held=3)


@pytest.mark.asyncio
@pytest.mark.usefixtures("failing_outlets")
@pytest.mark.parametrize("paced", [False, True], ids=["streamed", "paused"])
async def test_the_server_and_its_osc_output_go_on_without_lsl(model: Any, paced: bool) -> None:
    """Every frame reaches OSC and the sinks after LSL; the summary names the LSL error.

    ``paused``: three frames, then a pause past ``measure_wait_s``, so that
    ``run()`` (a task of the server's TaskGroup) is where the outlets fail.
    """
    n_frames = 200
    name = f"facestream-outlet-failure-{os.getpid()}-{int(paced)}"
    async with asyncio.timeout(30), running_server(model, lsl=True, lsl_name=name) as srv:
        lsl = srv.server.lsl
        assert lsl is not None and lsl.outlet is None
        # Streamed: the rate is measured (101 frames), however slow this machine is.
        lsl.measure_wait_s = 0.2 if paced else 30.0
        tx = await srv.udp_sender()
        for i in range(n_frames):
            frame = make_frame(model, i)
            tx.sendto(
                encode_packet(
                    MarkerFrame(i, 1_000_000 + i * PERIOD_US, frame.marker_ids, frame.positions_mm)
                )
            )
            if paced and i == 2:
                await srv.wait_for_line(lambda line: "running without it" in line)
                # Two more status lines: the server outlived the failure in its TaskGroup.
                lines = len(srv.out.matching(lambda line: bool(status_fields(line))))
                await srv.wait_for_line(lambda line: bool(status_fields(line)), count=lines + 2)
            elif i % 10 == 9:
                await asyncio.sleep(10 * PERIOD_US * 1e-6)  # at the device's pace
        await srv.wait_for_frames(n_frames)
        summary = await srv.stop()
    said = srv.out.getvalue()
    assert summary.frames_out == n_frames and len(srv.datagrams) == n_frames
    assert srv.server.stats.processing_errors == 0
    assert said.count(f"LSL outlet {name} unavailable ({ERROR}); running without it") == 1
    counts = summary.sinks[lsl.name]
    assert counts["sent"] == 0 and counts["errors"] == 1
    # Streamed: the frames held until the batch that brought the 101st (the UDP
    # source reads what has queued up as one batch).
    assert (counts["dropped"] == 3) if paced else (101 <= counts["dropped"] < n_frames)
    assert (
        f"sink {lsl.name}: sent 0, dropped {counts['dropped']}, errors 1 "
        f"(last error: {ERROR})" in summary.text
    )
