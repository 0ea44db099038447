"""``serve --web``: the console's HTTP page and WebSocket, without a browser (aiohttp client)."""

from __future__ import annotations

import asyncio
import socket

import aiohttp
import pytest
from facestream.protocol.console_frames import (
    FILLED,
    MEASURED,
    ConsoleFrame,
    ConsoleInfo,
    ConsoleMesh,
    decode_console_message,
)
from facestream.protocol.marker_packet import encode_packet
from facestream.service.config import ConfigError, ServeConfig, parse_web_address
from facestream.service.web_console import HEALTH_NAMES
from service_helpers import WAIT_S, build_model, make_frame, running_server

TIMEOUT_S = 30.0


async def _console_port(srv) -> int:
    await srv.wait_for_line(lambda line: "operator console at" in line)
    return int(srv.server.web.port)


async def _next_frame(ws: aiohttp.ClientWebSocketResponse) -> ConsoleFrame:
    while True:
        msg = await asyncio.wait_for(ws.receive(), WAIT_S)
        assert msg.type is aiohttp.WSMsgType.BINARY, msg
        decoded = decode_console_message(msg.data)
        if isinstance(decoded, ConsoleFrame):
            return decoded


async def _frame_numbered(ws: aiohttp.ClientWebSocketResponse, number: int) -> ConsoleFrame:
    while True:
        frame = await _next_frame(ws)
        if frame.frame_number == number:
            return frame
        assert frame.frame_number < number


def test_web_address_and_token_rules() -> None:
    assert parse_web_address("8765") == ("127.0.0.1", 8765)
    assert parse_web_address("0.0.0.0:80") == ("0.0.0.0", 80)
    with pytest.raises(ConfigError, match="outside"):
        parse_web_address("70000")
    base = ServeConfig(model="m", source=("udp://127.0.0.1:0",))
    ServeConfig(**{**base.__dict__, "web": "127.0.0.1:0"}).validate()
    with pytest.raises(ConfigError, match="--web-token"):
        ServeConfig(**{**base.__dict__, "web": "0.0.0.0:8765"}).validate()
    ServeConfig(**{**base.__dict__, "web": "0.0.0.0:8765", "web_token": "s3cret"}).validate()


@pytest.mark.asyncio
async def test_page_info_and_frames_arrive_and_decode(model) -> None:
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, web="127.0.0.1:0") as srv,
        aiohttp.ClientSession() as http,
    ):
        port = await _console_port(srv)
        async with http.get(f"http://127.0.0.1:{port}/") as page:
            assert page.status == 200
            assert "frame-count" in await page.text()
        async with http.get(f"http://127.0.0.1:{port}/app.js") as js:
            assert js.status == 200 and "WebSocket" in await js.text()
        async with http.ws_connect(f"http://127.0.0.1:{port}/ws") as ws:
            info = decode_console_message(await ws.receive_bytes(timeout=WAIT_S))
            assert isinstance(info, ConsoleInfo)
            assert info.health_names[: len(HEALTH_NAMES)] == HEALTH_NAMES
            assert info.context["model_id"] == model.model_id
            assert info.context["selected_indices"] == list(model.selected_indices)
            tx = await srv.udp_sender()
            for i in range(20):
                tx.sendto(encode_packet(make_frame(model, i)))
            # The newest frame wins: the last one sent always arrives.
            frame = await _frame_numbered(ws, 19)
            assert frame.markers_mm.shape == (model.layout.n_markers, 3)
            assert frame.states.tolist() == [MEASURED] * len(model.selected_ids)
            assert frame.vertices_mm.shape == (0, 3)
            assert frame.health[0] >= 1  # frames_in


@pytest.mark.asyncio
async def test_with_a_mesh_the_triangles_follow_the_info_and_frames_carry_vertices() -> None:
    model = build_model(mesh_vertices=300)
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, web="127.0.0.1:0") as srv,
        aiohttp.ClientSession() as http,
    ):
        port = await _console_port(srv)
        async with http.ws_connect(f"http://127.0.0.1:{port}/ws") as ws:
            info = decode_console_message(await ws.receive_bytes(timeout=WAIT_S))
            assert isinstance(info, ConsoleInfo) and info.context["has_mesh"] is True
            mesh = decode_console_message(await ws.receive_bytes(timeout=WAIT_S))
            assert isinstance(mesh, ConsoleMesh)
            assert model.mesh is not None
            assert mesh.faces.tolist() == model.mesh.faces.tolist()
            tx = await srv.udp_sender()
            tx.sendto(encode_packet(make_frame(model, 0)))
            frame = await _frame_numbered(ws, 0)
            assert frame.vertices_mm.shape == (300, 3)


@pytest.mark.asyncio
async def test_an_occluded_marker_is_sent_as_filled(model) -> None:
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, web="127.0.0.1:0") as srv,
        aiohttp.ClientSession() as http,
    ):
        port = await _console_port(srv)
        async with http.ws_connect(f"http://127.0.0.1:{port}/ws") as ws:
            tx = await srv.udp_sender()
            tx.sendto(encode_packet(make_frame(model, 0, occlude=1)))
            frame = await _frame_numbered(ws, 0)
            want = [MEASURED] * len(model.selected_ids)
            want[1] = FILLED
            assert frame.states.tolist() == want
            assert (frame.flags >> 8) & 0xFF == 1


@pytest.mark.asyncio
async def test_two_clients_and_a_stalled_one_hold_up_nobody() -> None:
    # A big mesh (720 kB a message) fills a non-reading client's socket buffers in a few frames.
    model = build_model(mesh_vertices=60_000)
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, web="127.0.0.1:0") as srv,
        aiohttp.ClientSession() as http,
    ):
        port = await _console_port(srv)
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", port))
        stalled.sendall(
            b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        try:
            async with (
                http.ws_connect(f"http://127.0.0.1:{port}/ws", max_msg_size=0) as a,
                http.ws_connect(f"http://127.0.0.1:{port}/ws", max_msg_size=0) as b,
            ):
                while len(srv.server.web.clients) < 3:
                    await asyncio.sleep(0.01)
                tx = await srv.udp_sender()
                n = 240
                for i in range(n):
                    tx.sendto(encode_packet(make_frame(model, i)))
                    await asyncio.sleep(1 / 240)
                    if i % 40 == 39:  # the readers keep up; the stalled one does not
                        await _next_frame(a)
                        await _next_frame(b)
                await srv.wait_for_frames(n)
                frame_a = await _frame_numbered(a, n - 1)
                frame_b = await _frame_numbered(b, n - 1)
                assert frame_a.vertices_mm.shape == (60_000, 3)
                assert frame_b.frame_number == n - 1
                slow = max(srv.server.web.clients, key=lambda c: c.dropped)
                assert slow.dropped > 0
                assert srv.server.web.status().dropped >= slow.dropped
        finally:
            stalled.close()
        summary = await srv.stop()
    assert summary.sinks[f"osc 127.0.0.1:{srv.osc_ports[0]}"]["dropped"] == 0


@pytest.mark.asyncio
async def test_a_wrong_or_missing_token_is_refused_with_403(model) -> None:
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, web="127.0.0.1:0", web_token="s3cret") as srv,
        aiohttp.ClientSession() as http,
    ):
        port = await _console_port(srv)
        for query in ("", "?token=wrong"):
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await http.ws_connect(f"http://127.0.0.1:{port}/ws{query}")
            assert info.value.status == 403
        async with http.ws_connect(f"http://127.0.0.1:{port}/ws?token=s3cret") as ws:
            assert isinstance(decode_console_message(await ws.receive_bytes()), ConsoleInfo)
        assert srv.server.web.refused == 2
