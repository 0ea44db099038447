"""QTM over UDP: ``serve --source qtm://...?udp=`` against the emulator, garbage datagrams."""

from __future__ import annotations

import asyncio
import socket
import struct

import pytest
from facestream.service.config import ConfigError
from facestream.service.emulators.player import Faults
from facestream.service.qtm_source import QtmSource, packet_of_datagram, parse_qtm_url
from service_helpers import osc_messages, running_server
from test_service_qtm import TIMEOUT_S, check_osc, emulator, take_of_model


def test_udp_url_options():
    opts = parse_qtm_url("qtm://127.0.0.1?udp=0")
    assert (opts.udp_port, opts.udp_address, opts.udp_frames(40123)) == (
        0, "", "allframes udp:40123")
    opts = parse_qtm_url("qtm://192.0.2.9:22223?frequency=60&udp=192.0.2.2:5000")
    assert (opts.udp_port, opts.udp_address, opts.udp_frames(5000)) == (
        5000, "192.0.2.2", "frequency:60 udp:192.0.2.2:5000")
    assert parse_qtm_url("qtm://127.0.0.1").udp_port is None  # TCP unless asked
    for bad, words in [
        ("qtm://127.0.0.1?udp=70000", "port must be 0..65535"),
        ("qtm://127.0.0.1?udp=", "port must be 0..65535"),
        ("qtm://127.0.0.1?udp=here:5000", "'here' is not an IP address"),
        # A QTM elsewhere sends to this machine's address, never to its 127.0.0.1.
        ("qtm://192.0.2.9?udp=5000", "give udp=ADDR:PORT"),
    ]:
        with pytest.raises(ConfigError, match=words):
            parse_qtm_url(bad)


def test_a_non_loopback_udp_address_needs_allow_remote(model):
    args = ("qtm://192.0.2.9?udp=192.0.2.2:5000", None, model.layout)
    with pytest.raises(ConfigError, match="--allow-remote"):
        QtmSource(*args, needed={})
    assert QtmSource(*args, needed={}, allow_remote=True).options.udp_port == 5000


@pytest.mark.asyncio
@pytest.mark.parametrize("query", ["?udp=0", "?udp=127.0.0.1:0"])
async def test_serve_qtm_over_udp_equals_reconstruction(model, query):
    """The same OSC output as over TCP (test_serve_qtm_osc_equals_reconstruction)."""
    async with asyncio.timeout(TIMEOUT_S), emulator(take_of_model(model, 60), speed=2.0) as (
        em, port
    ), running_server(model, sources=(f"qtm://127.0.0.1:{port}{query}",)) as srv:
        streaming = await srv.wait_for_line(lambda line: "over UDP to 127.0.0.1:" in line)
        await srv.wait_for_line(lambda line: "RT from file stopped" in line)
        datagrams = await srv.wait_for_frames(60)
        source = srv.server.sources[0]
        await srv.stop()
    assert check_osc(model, datagrams) == list(range(1, 61))
    # Every frame came as a datagram (and the "no more data" one), none on TCP.
    assert em.datagrams_sent == 61 and source.corrupt == 0
    assert f"127.0.0.1:{source.udp_address[1]}" in streaming[0]


@pytest.mark.asyncio
async def test_lost_datagrams_are_missing_frames_not_a_stall(model):
    """A datagram lost on the way (every 10th, dropped by the emulator) is a gap in the
    frame numbers that the status and summary count; the frames after it go out."""
    async with asyncio.timeout(TIMEOUT_S), emulator(
        take_of_model(model, 60), speed=2.0, faults=Faults(drop_every=10)
    ) as (_, port), running_server(model, sources=(f"qtm://127.0.0.1:{port}?udp=0",)) as srv:
        await srv.wait_for_line(lambda line: "RT from file stopped" in line)
        datagrams = await srv.wait_for_frames(54)
        summary = await srv.stop()
    numbers = check_osc(model, datagrams)
    assert numbers == [n for n in range(1, 61) if n % 10]
    # Frames 10..50; the take's last frame, 60, leaves no later frame to show its loss.
    assert "frames missing (from the frame numbers) 5" in summary.text
    assert sum(summary.sequence_events.values()) == 5 and summary.corrupt == 0, \
        summary.sequence_events


@pytest.mark.asyncio
async def test_udp_keeps_the_commands_paired_and_survives_garbage(model):
    """After the unanswered UDP StreamFrames, a re-labelling still reads the right labels
    (GetParameters answered in order); garbage on the UDP port is counted and named."""
    async with asyncio.timeout(TIMEOUT_S), emulator(
        take_of_model(model, 1200), loop=True
    ) as (em, port), running_server(
        model, sources=(f"qtm://127.0.0.1:{port}?udp=0&frequency=60",)
    ) as srv:
        await srv.wait_for_frames(10)
        source = srv.server.sources[0]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            for junk in (b"junk", struct.pack("<II", 99, 3) + bytes(16),
                         struct.pack("<II", 24, 1) + bytes(16)):
                sock.sendto(junk, source.udp_address)
            named = await srv.wait_for_line(lambda line: "UDP datagram from 127.0.0.1" in line)
            for _ in range(5):
                await asyncio.sleep(0.05)
                if source.corrupt == 3:
                    break
        n = len(srv.datagrams)
        await srv.wait_for_frames(n + 10)  # still streaming
        layout = model.layout
        old = layout.names[layout.index_of_id(model.selected_ids[1])]
        em.rename(old, "Subject:RENAMED")
        changed = await srv.wait_for_line(lambda line: "LABELS CHANGED" in line)
        await srv.wait_for_line(lambda line: "LACKS selected" in line)
        n = len(srv.datagrams)
        await srv.wait_for_frames(n + 10)
        await srv.stop()
    assert source.corrupt == 3 and source.connects == 1
    assert "not read (1 so far): 4 bytes, fewer than a QTM packet header" in named[0]
    assert f"'{old}' -> 'Subject:RENAMED'" in changed[0]
    numbers = [osc_messages(d)["/face/frame"][0] for d in srv.datagrams]
    assert all(b - a == 2 for a, b in zip(numbers, numbers[1:], strict=False))  # 60 of 120 Hz


def test_garbage_datagrams_are_named_never_raised(model):
    from facestream.service.emulators.qtm import QtmEmulator

    take = take_of_model(model, 1)
    good = QtmEmulator(take).data_packet(1, 0, take.positions_mm[0])
    assert packet_of_datagram(good).framenumber == 1
    assert packet_of_datagram(struct.pack("<II", 8, 4)) is None  # no more data
    cases = {
        b"": "fewer than a QTM packet header",
        good[:-4]: "the header says",
        struct.pack("<II", 24, 77) + bytes(16): "unknown QTM packet type 77",
        struct.pack("<II", 24, 2) + bytes(16): "PacketXML packet, not frame data",
        # 2**32 - 1 components: refused before qtm-rt would walk them all.
        struct.pack("<II", 24, 3) + struct.pack("<qII", 0, 1, 0xFFFFFFFF): "components",
        struct.pack("<II", 32, 3) + struct.pack("<qII", 0, 1, 1) + struct.pack("<II", 8, 99):
            "99",
        struct.pack("<II", 24, 3) + struct.pack("<qII", 0, 1, 1): "past the end",
    }
    for data, words in cases.items():
        with pytest.raises(ValueError, match=words):
            packet_of_datagram(data)
    states: list[str] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            raise AssertionError("garbage went through")

        def on_source_state(self, source, state):
            states.append(state)

    source = QtmSource("qtm://127.0.0.1?udp=0", Handler(), model.layout, needed={})
    for data in cases:
        source.on_datagram(data, ("127.0.0.1", 4242))
    assert source.corrupt == len(cases)
    assert states == ["qtm 127.0.0.1:22223: UDP datagram from 127.0.0.1:4242 not read "
                      "(1 so far): 0 bytes, fewer than a QTM packet header"]


@pytest.mark.asyncio
async def test_why_the_udp_stream_has_a_connection_of_its_own():
    """On one qtm-rt connection, the UDP StreamFrames that QTM never answers on TCP takes
    the next command's answer: GetParameters after it times out. (If qtm-rt learns to
    stream over UDP, this fails and the second connection can go.)"""
    import qtm_rt
    from facestream.service.emulators.session_frames import frames_of_session
    from service_helpers import synthetic_sentence_b

    take = frames_of_session(synthetic_sentence_b())
    async with asyncio.timeout(TIMEOUT_S), emulator(take) as (_, port):
        conn = await qtm_rt.connect("127.0.0.1", port=port, timeout=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            with pytest.raises(TimeoutError):
                await conn.stream_frames(frames=f"allframes udp:{sock.getsockname()[1]}",
                                         components=["3d"])
            sock.setblocking(False)  # a second of frames is waiting: never block the loop
            assert packet_of_datagram(sock.recv(65536)) is not None  # the frames do come
        with pytest.raises(TimeoutError):
            await conn.get_parameters(["3d"])  # its XML answer went to the dead future
        conn.disconnect()


@pytest.mark.asyncio
async def test_a_refused_udp_stream_is_said_and_retried(model, monkeypatch):
    """QTM's error answer to the UDP StreamFrames ends the session with its words; the
    source connects again (and the UDP port is free again for it)."""
    from facestream.service.qtm_options import QtmOptions

    monkeypatch.setattr(QtmOptions, "udp_frames", lambda self, port: "allframes udp:nonsense")
    states: list[str] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            raise AssertionError("QTM refused; nothing can stream")

        def on_source_state(self, source, state):
            states.append(state)

    async with asyncio.timeout(TIMEOUT_S), emulator(take_of_model(model, 60)) as (_, port):
        source = QtmSource(f"qtm://127.0.0.1:{port}?udp=0", Handler(), model.layout,
                           needed={}, reconnect_min_s=0.05, reconnect_max_s=0.05)
        task = asyncio.get_running_loop().create_task(source.run())
        while source.connects < 2:
            await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    ended = [s for s in states if "session ended" in s]
    assert ended and "QRTCommandException: b'Parse error'" in ended[0]
    assert not any("streaming" in s for s in states)


def test_datagrams_from_another_host_are_not_read(model):
    states: list[str] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            raise AssertionError("another host's datagram went through")

        def on_source_state(self, source, state):
            states.append(state)

    source = QtmSource("qtm://127.0.0.1?udp=0", Handler(), model.layout, needed={})
    source.server_ips = frozenset({"127.0.0.1"})  # what run() resolves the host to
    source.on_datagram(b"anything", ("127.0.0.2", 4242))
    assert source.foreign_datagrams == 1 and source.corrupt == 0
    assert "ignored, not from QTM at 127.0.0.1" in states[0]
