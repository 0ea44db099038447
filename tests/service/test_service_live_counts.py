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


# ------------------------------------------------------- this source's counts


def test_another_sources_rejections_do_not_silence_natnets_first_line(model):
    """The server's rejected_senders is every source's; NatNet says its own first one."""
    from facestream.service.natnet_source import _Endpoint
    from facestream.service.qtm_source import QtmSource
    from facestream.service.status import ServerStats
    from test_service_natnet_reorder import _frame, _Handler, _source

    src, handler = _source(model.layout)
    stats = src.stats
    assert isinstance(stats, ServerStats)
    stats.rejected_senders += 1  # a udp:// source rejected a sender first (sources.py)
    src.server_ips = frozenset({"127.0.0.1"})
    endpoint = _Endpoint(src)
    rest = model.layout.rest_positions_mm
    for _ in range(5):
        endpoint.datagram_received(_frame(1, rest), ("127.0.0.2", 1511))
    ignored = [s for s in handler.states if "ignored, not from Motive" in s]
    assert len(ignored) == 1 and ignored[0].endswith("(1 so far)")
    assert (src.foreign_datagrams, stats.rejected_senders) == (5, 6)
    # QTM on the same server stats: its own first line, its own count.
    qtm_handler = _Handler()
    qtm = QtmSource("qtm://127.0.0.1?udp=0", qtm_handler, model.layout, needed={}, stats=stats)
    qtm.server_ips = frozenset({"127.0.0.1"})
    qtm.on_datagram(b"anything", ("127.0.0.2", 4242))
    assert [s for s in qtm_handler.states if "ignored, not from QTM" in s][0].endswith("(1 so far)")
    assert (qtm.foreign_datagrams, src.foreign_datagrams, stats.rejected_senders) == (1, 5, 7)


def test_natnets_ask_again_cadence_counts_its_own_held_frames(model):
    """Frames QTM held back (the same server stats) do not move NatNet's re-request."""
    from facestream.protocol.natnet import (
        NAT_FRAMEOFDATA,
        NAT_REQUEST_MODELDEF,
        encode_frame,
        encode_message,
    )
    from test_service_natnet_reorder import VERSION, _CommandSocket, _source

    src, handler = _source(model.layout)
    command = _CommandSocket()
    src._command = command  # type: ignore[assignment]
    src.stats.frames_held_back += 7  # QTM's, say
    rest = model.layout.rest_positions_mm
    for number in range(1, 62):  # a marker set the definition does not have
        payload = encode_frame(number, number / 120, [("Other", rest)], [], VERSION)
        src.on_datagram(encode_message(NAT_FRAMEOFDATA, payload), 0)
    differ = [s for s in handler.states if "marker sets differ" in s]
    assert [s.split("frames held back ")[1] for s in differ] == [
        "(1); asking Motive again",
        "(61); asking Motive again",
    ]
    assert command.sent.count(NAT_REQUEST_MODELDEF) == 2  # at its own 1st and 61st
    assert (src.frames_held_back, src.stats.frames_held_back) == (61, 68)


# ------------------------------------------------------- frames held at the stop


@pytest.mark.asyncio
async def test_qtm_frames_held_when_the_source_stops_are_counted(model, monkeypatch):
    """Frames waiting for labels that never come (the server stops first) are held back."""
    import io

    import qtm_rt
    from facestream.service.console import OperatorConsole
    from facestream.service.qtm_source import QtmSource
    from facestream.service.status import LatencyRecorder, ServerStats
    from facestream.service.summary import summary_lines
    from qtm_rt.packet import QRTEvent, QRTPacket
    from test_service_natnet_reorder import _Handler
    from test_service_qtm import QtmEmulator, _Parameters

    take = take_of_model(model, 5)
    em = QtmEmulator(take)
    never = asyncio.Event()

    class Connection(_Parameters):
        """QTM answers the first GetParameters; the relabel's read waits (until the stop)."""

        reads = 0

        async def get_parameters(self, components):
            self.reads += 1
            if self.reads > 1:
                await never.wait()
            return await super().get_parameters(components)

        async def stream_frames(self, frames, components, on_packet):
            self.on_packet = on_packet

        def has_transport(self):
            return False

    conn = Connection(em)

    async def connect(*_args, **_kwargs):
        return conn

    monkeypatch.setattr(qtm_rt, "connect", connect)
    stats = ServerStats()
    handler = _Handler()
    source = QtmSource("qtm://127.0.0.1", handler, model.layout, needed={}, stats=stats)
    task = asyncio.create_task(source.run())
    async with asyncio.timeout(TIMEOUT_S):
        while not any("streaming" in s for s in handler.states):
            await asyncio.sleep(0.01)

    def packet(number: int) -> QRTPacket:
        return QRTPacket(em.data_packet(number, 0, take.positions_mm[number - 1])[8:])

    conn.on_packet(packet(1))
    source._on_event(QRTEvent.EventCaptureStarted)  # the labels are read again: frames wait
    for n in (2, 3, 4):
        conn.on_packet(packet(n))
    await asyncio.sleep(0.05)
    assert conn.reads == 2 and len(handler.runs) == 1
    task.cancel()  # the server stops
    with pytest.raises(asyncio.CancelledError):
        await task
    assert source.frames_held_back == stats.frames_held_back == 3
    extra, _ = summary_lines([source], stats, LatencyRecorder(), OperatorConsole(io.StringIO()))
    assert "frames held back by the source (labels or model definition not known): 3" in extra


@pytest.mark.asyncio
async def test_natnet_frames_held_for_the_first_model_definition_are_counted_at_the_stop(model):
    from facestream.protocol.natnet import NAT_SERVERINFO, encode_message, encode_server_info
    from facestream.service.natnet_source import NatNetSource
    from facestream.service.status import ServerStats
    from test_service_natnet_reorder import _frame, _Handler

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as motive:  # hears, never answers
        motive.bind(("127.0.0.1", 0))
        stats = ServerStats()
        src = NatNetSource(
            f"natnet://127.0.0.1:{motive.getsockname()[1]}",
            _Handler(),
            model.layout,
            needed={},
            stats=stats,
        )
        info = encode_server_info("Motive", (3, 1, 0, 0), (4, 1, 0, 0))
        src.on_datagram(encode_message(NAT_SERVERINFO, info), 0)
        for number in range(1, 6):  # before any model definition: kept for it
            src.on_datagram(_frame(number, model.layout.rest_positions_mm), 0)
        assert src.frames_held_back == 0
        task = asyncio.create_task(src.run())
        await asyncio.sleep(0.05)
        task.cancel()  # the server stops before Motive sent its model definition
        with pytest.raises(asyncio.CancelledError):
            await task
    assert src.frames_held_back == stats.frames_held_back == 5
