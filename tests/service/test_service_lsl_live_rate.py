"""A live source's LSL outlet announces the rate the device streams at, not the model's.

LSL fixes a stream's nominal rate when its outlet is made. For a live source
(udp://, serial://, osc://, natnet://, qtm://) the LSL sink makes its outlets
once the first half second of device times measure the rate
(``rate_check.device_rate_hz``, snapped to a common mocap rate), holding the
first frames and pushing them with their own stamps once a consumer is
connected, so that none is lost. Here a v1-UDP stream at 200 Hz is served
with a 120 Hz model and read by a pylsl inlet; the local-only LSL config of
the sink (``LSLAPICFG``: ResolveScope machine, IPv6 off) keeps it on this
machine.
"""

from __future__ import annotations

import asyncio
import math
import os
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.service.lsl_metadata import INFO_CHANNELS
from facestream.service.lsl_output import LslSink
from facestream.service.rate_check import device_rate_hz, nominal_rate_hz
from facestream.service.results import BatchResult
from lsl_xdf_helpers import Recorder
from service_helpers import build_model, make_frame, running_server

PERIOD_US = 5000  # 200 Hz
N_FRAMES = 300  # 1.5 s: the outlets are made after the first 0.5 s
WAIT_S = 20.0


# ------------------------------------------------------------------ the measurement


def test_device_times_measure_the_rate_and_it_snaps_only_near_a_common_rate() -> None:
    times = np.arange(101) * PERIOD_US
    assert device_rate_hz(times) == 200.0
    # Lost frames, a late frame and a device reset do not move the median.
    rough = np.delete(times, [10, 11, 40]).copy()
    rough[20] += 3000
    rough[60:] -= rough[60] - 7
    assert device_rate_hz(rough) == 200.0
    assert math.isnan(device_rate_hz(times[:8]))  # 7 intervals: too few
    assert math.isnan(device_rate_hz([0, 0, 0, 0, 0, 0, 0, 0, 0, 0]))
    assert nominal_rate_hz(1e6 / 5010) == 200.0  # 199.6 Hz: within 1 % of 200
    assert nominal_rate_hz(1e6 / 8333) == 120.0
    assert nominal_rate_hz(173.04) == 173.04  # no common rate near it: as measured
    assert nominal_rate_hz(190.0) == 190.0  # 5 % from 200: not snapped


# ------------------------------------------------------------------ the sink alone


def _batch(first: int, n: int, period_us: int = PERIOD_US) -> BatchResult:
    batch = BatchResult(n, 2, 1)
    batch.count = n
    batch.frame_numbers[:n] = np.arange(first, first + n)
    batch.device_times_us[:n] = (np.arange(first, first + n) * period_us).astype(np.int64)
    return batch


def _sink(said: list[str], **waits_s: float) -> LslSink:
    """A live stream's sink (no rate yet) for a 120 Hz model, with real pylsl outlets."""
    pytest.importorskip("pylsl")
    labels = [f"M{m}_{a}" for m in range(2) for a in "xyz"]
    name = f"facestream-live-rate-{os.getpid()}-{len(said)}"
    return LslSink(
        labels,
        None,
        name=name,
        model_rate_hz=120.0,
        selected_markers=("M1",),
        say=said.append,
        **waits_s,  # type: ignore[arg-type]
    )


def test_the_sink_makes_its_outlets_once_the_rate_is_measured_and_loses_no_frame() -> None:
    said: list[str] = []
    sink = _sink(said, consumer_wait_s=0.0)
    now = np.zeros(1, dtype=np.int64)
    for i in range(100):  # 0.495 s of device time: not yet
        sink.offer_batch(_batch(i, 1), now)
    assert sink.outlet is None and sink.nominal_rate_hz is None and said == []
    sink.offer_batch(_batch(100, 1), now)  # 0.5 s
    assert sink.outlet.get_info().nominal_srate() == 200.0
    assert sink.nominal_rate_hz == 200.0
    assert said == [
        f"LSL {sink.stream_name}: nominal rate 200 Hz, measured from the stream's device times "
        "(200.00 Hz over 101 frames); the model's is 120 Hz"
    ]
    assert sink.info_outlet.get_info().nominal_srate() == 0.0  # the frame info: irregular
    for i in range(101, 150):
        sink.offer_batch(_batch(i, 1), now)
    asyncio.run(sink.drain())
    assert (sink.sent, sink.errors, sink.queue.dropped) == (150, 0, 0)
    sink.close()


def test_a_rate_the_source_says_comes_before_the_measurement() -> None:
    said: list[str] = []
    sink = _sink(said, consumer_wait_s=0.0)
    sink.announce_rate(100.0, "QTM's frequency")
    assert sink.outlet.get_info().nominal_srate() == 100.0
    assert said[-1].endswith("nominal rate 100 Hz, QTM's frequency; the model's is 120 Hz")
    for i in range(120):  # the device times say 200 Hz: the outlet keeps what QTM said
        sink.offer_batch(_batch(i, 1), np.zeros(1, dtype=np.int64))
    sink.announce_rate(200.0, "QTM's frequency")
    assert said[-1] == (
        f"LSL {sink.stream_name}: QTM's frequency is 200 Hz; the outlet was made at 100 Hz "
        "and keeps it"
    )
    assert sink.outlet.get_info().nominal_srate() == 100.0
    asyncio.run(sink.drain())
    assert sink.sent == 120
    sink.close()


def test_a_stream_too_short_to_measure_gets_the_models_rate_and_its_frames() -> None:
    said: list[str] = []
    sink = _sink(said, consumer_wait_s=0.0, measure_wait_s=0.1)

    async def main() -> None:
        task = asyncio.create_task(sink.run())
        for i in range(3):  # three frames, then the device pauses
            sink.offer_batch(_batch(i, 1), np.zeros(1, dtype=np.int64))
        for _ in range(500):
            if sink.sent == 3:
                break
            await asyncio.sleep(0.01)
        task.cancel()

    asyncio.run(main())
    assert sink.sent == 3
    assert sink.outlet.get_info().nominal_srate() == 120.0
    assert said[-1].endswith(
        "nominal rate 120 Hz, the model's: 3 frame(s) could not measure the stream's rate; "
        "the model's is 120 Hz"
    )
    sink.close()


# ------------------------------------------------------------------ serve, end to end


async def _serve_into_inlets(
    model: Any, sources: list[str], name: str, play: Callable[[Any], Awaitable[None]]
) -> tuple[Recorder, str]:
    """Serve ``sources`` with ``--lsl``; ``play(srv)`` makes the device stream N_FRAMES."""
    async with (
        asyncio.timeout(3 * WAIT_S),
        running_server(model, sources=sources, lsl=True, lsl_name=name) as srv,
    ):
        lsl = srv.server.lsl
        if lsl is None:
            pytest.skip("liblsl is not usable here")
        assert lsl.outlet is None  # a live source: no rate before it streams
        # This machine may be slow to resolve and connect: the recorder is
        # waited for as long as it takes here (the default is 2 s).
        lsl.consumer_wait_s = WAIT_S
        inlets = Recorder([name, f"{name}-frames"])
        inlets.start()
        await play(srv)
        await srv.wait_for_frames(N_FRAMES)
        deadline = asyncio.get_running_loop().time() + WAIT_S
        while inlets.pulled(0) < N_FRAMES and inlets.error is None:
            assert asyncio.get_running_loop().time() < deadline, inlets.pulled(0)
            await asyncio.sleep(0.05)
        summary = await srv.stop()
        inlets.stop.set()
        await asyncio.to_thread(inlets.join, WAIT_S)
    assert inlets.error is None, inlets.error
    assert summary.frames_out == N_FRAMES
    return inlets, srv.out.getvalue()


def _check_inlets(inlets: Recorder, said: str, line: str, first_number: int) -> None:
    assert inlets.rates == [200.0, 0.0]  # MoCap at the device's rate; frame info irregular
    assert line in said, said
    # Every frame reached the inlet, the first half second's too, in order.
    mocap, frames = inlets.streams
    assert len(mocap.time_stamps) == len(frames.time_stamps) == N_FRAMES
    numbers = [int(row[INFO_CHANNELS.index("frame_number")]) for row in frames.samples]
    assert numbers == list(range(first_number, first_number + N_FRAMES))
    # The held frames kept their own stamps: the device's 5 ms period throughout.
    steps_ms = np.diff(np.asarray(mocap.time_stamps)) * 1e3
    assert np.all(steps_ms > 0) and np.median(steps_ms) == pytest.approx(5.0, abs=0.01)
    # Issue 13's jitter criterion: the device's intervals, not the loop's (p99 < 1 ms).
    assert np.percentile(np.abs(steps_ms - 5.0), 99) < 1.0


@pytest.mark.asyncio
async def test_a_200_hz_udp_stream_served_with_a_120_hz_model_announces_200_hz() -> None:
    """Read at a pylsl inlet: nominal rate 200, and every frame sent (counted), in order."""
    pytest.importorskip("pylsl")
    model = build_model()
    assert model.rate_hz == 120.0

    async def play(srv: Any) -> None:
        tx = await srv.udp_sender()
        for i in range(N_FRAMES):
            frame = make_frame(model, i)
            tx.sendto(
                encode_packet(
                    MarkerFrame(i, 1_000_000 + i * PERIOD_US, frame.marker_ids, frame.positions_mm)
                )
            )
            if i % 10 == 9:
                await asyncio.sleep(10 * PERIOD_US * 1e-6)  # at the device's pace

    name = f"facestream-live-udp-{os.getpid()}"
    inlets, said = await _serve_into_inlets(model, ["udp://127.0.0.1:0"], name, play)
    line = f"LSL {name}: nominal rate 200 Hz, measured from the stream's device times (200.00 Hz"
    _check_inlets(inlets, said, line, first_number=0)


@pytest.mark.asyncio
async def test_a_200_hz_qtm_stream_served_with_a_120_hz_model_announces_200_hz() -> None:
    """The same from the QTM emulator, whose parameters say its frequency before any frame."""
    pytest.importorskip("pylsl")
    from facestream.service.emulators.qtm import QtmEmulator
    from facestream.service.emulators.session_frames import EmulatedTake

    model = build_model()
    layout = model.layout
    labels = tuple(layout.names[layout.index_of_id(i)] for i in model.selected_ids)
    positions = np.array(
        [make_frame(model, i).positions_mm for i in range(N_FRAMES)], dtype=np.float32
    )
    em = QtmEmulator(EmulatedTake(labels, positions, 200.0))
    port = await em.start()

    async def play(srv: Any) -> None:  # the emulator plays once a client asks for frames
        await srv.wait_for_line(lambda line: "matched to the layout" in line)

    try:
        name = f"facestream-live-qtm-{os.getpid()}"
        inlets, said = await _serve_into_inlets(model, [f"qtm://127.0.0.1:{port}"], name, play)
    finally:
        await em.close()
    line = f"LSL {name}: nominal rate 200 Hz, QTM's capture frequency; the model's is 120 Hz"
    _check_inlets(inlets, said, line, first_number=1)  # QTM numbers its frames from 1


def test_qtm_parameters_give_the_rate_it_streams_at() -> None:
    from facestream.service.emulators.qtm import QtmEmulator
    from facestream.service.emulators.session_frames import EmulatedTake
    from facestream.service.qtm_source import QtmSource, frequency_of_parameters

    em = QtmEmulator(EmulatedTake(("A",), np.zeros((3, 1, 3), dtype=np.float32), 200.0))
    assert frequency_of_parameters(em.parameters_xml(general=True)) == 200.0
    assert frequency_of_parameters(em.parameters_xml()) is None  # The_3D alone: no frequency
    told: list[tuple[float, str]] = []
    layout = build_model().layout
    for query, expected in [
        ("", (200.0, "QTM's capture frequency")),
        ("?frequency=60", (200.0 / 3, "QTM's 200 Hz / 3 (frequency=)")),
    ]:
        source = QtmSource(
            f"qtm://127.0.0.1:1{query}",
            None,
            layout,  # type: ignore[arg-type]
            needed={},
            on_rate=lambda hz, why: told.append((hz, why)),
        )
        source._say_rate(em.parameters_xml(general=True))
        assert told.pop() == expected
