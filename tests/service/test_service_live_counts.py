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


def test_frames_held_back_are_the_servers_and_the_summarys(model):
    """A NatNet frame that cannot fit the model definition to come is held back, then
    dropped: counted in the server's stats, which the summary says."""
    import io

    from facestream.protocol.natnet import (
        NAT_FRAMEOFDATA,
        NAT_MODELDEF,
        MarkerSetDescription,
        encode_frame,
        encode_message,
        encode_model_def,
    )
    from facestream.service.console import OperatorConsole
    from facestream.service.natnet_source import NatNetSource
    from facestream.service.status import LatencyRecorder, ServerStats
    from facestream.service.summary import summary_lines

    take = take_of_model(model, 3)
    numbers: list[int] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            numbers.extend(int(n) for r in runs for n in r.frame_numbers)

        def on_source_state(self, source, state):
            pass

    stats = ServerStats()
    source = NatNetSource(
        "natnet://127.0.0.1",
        Handler(),
        model.layout,
        needed={"selected": model.selected_ids},
        stats=stats,
    )
    source.version = (4, 1)

    def frame(n: int, sets=("Face",)) -> bytes:
        payload = encode_frame(n, 0.0, [(s, take.positions_mm[n - 1]) for s in sets], [], (4, 1))
        return encode_message(NAT_FRAMEOFDATA, payload)

    source.on_datagram(frame(1), 0)
    source.on_datagram(frame(2, sets=("Other",)), 0)  # does not fit the definition to come
    model_def = encode_model_def([MarkerSetDescription("Face", take.labels)], (4, 1))
    source.on_datagram(encode_message(NAT_MODELDEF, model_def), 0)
    source.on_datagram(frame(3), 0)
    assert numbers == [1, 3] and stats.frames_held_back == source.frames_held_back == 1
    extra, _ = summary_lines([source], stats, LatencyRecorder(), OperatorConsole(io.StringIO()))
    assert "frames held back by the source (labels or model definition not known): 1" in extra
