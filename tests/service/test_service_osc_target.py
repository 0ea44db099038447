"""OscTargetSink: a receiver whose socket asyncio closed is reopened, not silenced."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest
from facestream.service.osc_output import OscTargetSink
from test_service_server import wait_until


def _receiver() -> socket.socket:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    return rx


async def _read_all(rx: socket.socket, want: int, timeout_s: float = 3.0) -> list[bytes]:
    got: list[bytes] = []
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while len(got) < want and loop.time() < deadline:
        try:
            got.append(rx.recv(65536))
        except BlockingIOError:
            await asyncio.sleep(0.01)
    return got


@pytest.mark.asyncio
async def test_lost_transport_is_reopened_and_frames_flow_again() -> None:
    rx = _receiver()
    sink = OscTargetSink("127.0.0.1", rx.getsockname()[1], queue_size=16)
    await sink.start()
    runner = asyncio.create_task(sink.run())
    try:
        now = np.array([0], dtype=np.int64)
        sink.offer_batch([[b"before"]], now)
        assert await _read_all(rx, 1) == [b"before"]
        lost = sink.transport
        assert lost is not None
        lost.abort()  # what asyncio does on a fatal socket error: connection_lost
        await wait_until(lambda: sink.transport is None, timeout=3.0)
        sink.offer_batch([[b"after-1"]], now)  # queued: no transport
        sink.offer_batch([[b"after-2"]], now)
        assert await _read_all(rx, 2) == [b"after-1", b"after-2"]
        assert sink.transport is not None and sink.transport is not lost
        assert sink.reopened == 1
        assert "reopened 1x" in sink.status().note
        assert sink.sent == 3
    finally:
        runner.cancel()
        sink.close()
        rx.close()


@pytest.mark.asyncio
async def test_closed_sink_is_not_reopened() -> None:
    rx = _receiver()
    sink = OscTargetSink("127.0.0.1", rx.getsockname()[1])
    await sink.start()
    runner = asyncio.create_task(sink.run())
    try:
        sink.close()
        sink.offer_batch([[b"late"]], np.array([0], dtype=np.int64))
        await asyncio.sleep(0.1)
        assert sink.transport is None and sink.reopened == 0
        assert await _read_all(rx, 1, timeout_s=0.2) == []
    finally:
        runner.cancel()
        rx.close()
