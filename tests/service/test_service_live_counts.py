"""A live source's corrupt packets are the server's: QTM and NatNet count them in the
one ServerStats, so the status line and the stop summary say them (by source)."""

from __future__ import annotations

import asyncio
import socket
import struct

import pytest
from service_helpers import running_server
from test_service_natnet import motive
from test_service_qtm import TIMEOUT_S, emulator, take_of_model

JUNK = (b"junk", struct.pack("<II", 99, 3) + bytes(16), struct.pack("<II", 24, 1) + bytes(16))


def _send(datagrams: tuple[bytes, ...], to: tuple[str, int]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))  # the source's own host: read, not rejected
        for data in datagrams:
            sock.sendto(data, to)


@pytest.mark.asyncio
async def test_corrupt_qtm_datagrams_reach_the_status_and_summary(model):
    async with (
        asyncio.timeout(TIMEOUT_S),
        emulator(take_of_model(model, 1200), loop=True) as (_, port),
        running_server(model, sources=(f"qtm://127.0.0.1:{port}?udp=0",)) as srv,
    ):
        await srv.wait_for_frames(10)
        source = srv.server.sources[0]
        _send(JUNK, source.udp_address)
        await srv.wait_for_status(lambda fields: f"corrupt {len(JUNK)}" in fields)
        summary = await srv.stop()
    assert summary.corrupt == len(JUNK) == source.corrupt
    assert f"corrupt packets from {source.name}: format {len(JUNK)}" in summary.text


@pytest.mark.asyncio
async def test_corrupt_natnet_datagrams_reach_the_status_and_summary(model):
    async with (
        asyncio.timeout(TIMEOUT_S),
        motive(take_of_model(model, 1200), loop=True) as (em, port),
        running_server(model, sources=(f"natnet://127.0.0.1:{port}",)) as srv,
    ):
        await srv.wait_for_frames(10)
        source = srv.server.sources[0]
        (client,) = em.clients  # where Motive sends the frames: the source's socket
        _send((b"x", b"\x07\x00\xff\xff"), client)  # too short; a length past the end
        await srv.wait_for_status(lambda fields: "corrupt 2" in fields)
        summary = await srv.stop()
    assert summary.corrupt == 2 == source.corrupt
    assert f"corrupt packets from {source.name}: length 2" in summary.text
