"""The faults of ``facestream emulate`` against ``serve``: it keeps running and says what happened.

Each test starts the command as a lab would (``facestream emulate DEVICE
--session DIR --loop`` with one fault option) and an in-process server on
it: the server must go on producing frames after the fault and say what
happened on its console.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections.abc import AsyncIterator

import pytest
from service_helpers import RunningServer, running_server
from test_service_emulate import start_emulate, stop

TIMEOUT_S = 40
FAST_RECONNECT = {"reconnect_min_s": 0.05, "reconnect_max_s": 0.2}
"""The server tries again within 0.2 s of losing the device."""


@contextlib.asynccontextmanager
async def emulate(device: str, *options: str) -> AsyncIterator[int]:
    """``facestream emulate DEVICE`` on a free port, looping the synthetic sentence."""
    proc = await start_emulate(
        device,
        "--port",
        "0",
        "--loop",
        *options,
        *(("--discovery-port", "-1") if device == "qtm" else ()),
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), TIMEOUT_S)).decode()
        match = re.search(r"127\.0\.0\.1:(\d+)", line)
        assert match, line
        yield int(match[1])
    finally:
        await stop(proc)


@contextlib.asynccontextmanager
async def serve_on_emulator(model, device: str, *options: str) -> AsyncIterator[RunningServer]:
    """``serve`` on ``facestream emulate DEVICE OPTIONS`` (reconnects within 0.2 s), TIMEOUT_S."""
    async with (
        asyncio.timeout(TIMEOUT_S),
        emulate(device, *options) as port,
        running_server(model, sources=(f"{device}://127.0.0.1:{port}",), **FAST_RECONNECT) as srv,
    ):
        yield srv


async def frames_go_on(srv, more: int = 30) -> None:
    await srv.wait_for_frames(len(srv.datagrams) + more)


@pytest.mark.asyncio
async def test_qtm_restart_mid_stream(model):
    async with serve_on_emulator(model, "qtm", "--restart-after", "0.5") as srv:
        await srv.wait_for_line(lambda line: "QTM event: QTM shutting down" in line)
        await srv.wait_for_line(lambda line: "disconnected" in line)
        restarted = await srv.wait_for_line(lambda line: "QTM frame counter restarted" in line)
        await frames_go_on(srv)
        summary = await srv.stop()
    assert re.search(r"restarted at [12] \(was \d+\)", restarted[0])
    assert summary.sequence_events.get("out_of_order", 0) == 0


@pytest.mark.asyncio
async def test_qtm_disconnect(model):
    async with serve_on_emulator(model, "qtm", "--disconnect-after", "0.5") as srv:
        await srv.wait_for_line(lambda line: "disconnected" in line)
        await srv.wait_for_line(lambda line: "matched to the layout" in line, count=2)
        await frames_go_on(srv)
        source = srv.server.sources[0]
        await srv.stop()
    assert source.connects >= 2
    assert not srv.out.matching(lambda line: "counter restarted" in line)  # the counter ran on


@pytest.mark.asyncio
async def test_natnet_restart_mid_stream(model):
    async with serve_on_emulator(model, "natnet", "--restart-after", "0.5") as srv:
        await srv.wait_for_line(lambda line: "no answer from Motive" in line)
        await srv.wait_for_line(lambda line: "Motive's frame counter restarted" in line)
        await frames_go_on(srv)
        summary = await srv.stop()
    assert summary.sequence_events.get("out_of_order", 0) == 0


@pytest.mark.asyncio
async def test_natnet_disconnect(model):
    async with serve_on_emulator(model, "natnet", "--disconnect-after", "0.5") as srv:
        await srv.wait_for_frames(10)
        await srv.wait_for_line(lambda line: "no answer from Motive" in line)
        await srv.wait_for_line(lambda line: "connected to Motive" in line, count=2)
        await frames_go_on(srv)
        await srv.stop()
    assert not srv.out.matching(lambda line: "counter restarted" in line)


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("device", "words"),
    [
        ("qtm", "seems to stream metres, not mm"),
        ("natnet", "seems to stream mm where metres are expected"),
    ],
)
async def test_wrong_units_are_said_and_the_stream_goes_on(model, device, words):
    async with serve_on_emulator(model, device, "--wrong-units") as srv:
        warning = await srv.wait_for_line(lambda line: "UNITS?" in line)
        await frames_go_on(srv)
        await srv.stop()
    assert words in warning[0]
