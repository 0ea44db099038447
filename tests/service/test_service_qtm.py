"""QTM end to end: the real ``qtm-rt`` client and ``serve --source qtm://`` against the emulator."""

from __future__ import annotations

import asyncio
import contextlib
import re
import sys

import numpy as np
import pytest
import qtm_rt
from facestream.calibration.layout import default_layout
from facestream.protocol.batch import decode_datagrams
from facestream.protocol.stream import CorruptFrame
from facestream.service.config import ConfigError
from facestream.service.emulators.player import Faults
from facestream.service.emulators.qtm import QtmEmulator
from facestream.service.emulators.session_frames import EmulatedTake, frames_of_session
from facestream.service.labelled_sources import describe_label_change
from facestream.service.logfile import read_replay
from facestream.service.qtm_source import QtmSource, labels_of_parameters, parse_qtm_url
from facestream.service.sources import parse_source_url
from service_helpers import (
    WAIT_S,
    expected_positions,
    make_frame,
    osc_messages,
    running_server,
    synthetic_sentence_b,
)

TIMEOUT_S = 30


def take_of_model(model, n_frames: int) -> EmulatedTake:
    """The helpers' known frames (index i = QTM frame i + 1), labelled with layout names."""
    layout = model.layout
    labels = tuple(layout.names[layout.index_of_id(i)] for i in model.selected_ids)
    positions = np.array([make_frame(model, i).positions_mm for i in range(n_frames)],
                         dtype=np.float32)
    return EmulatedTake(labels, positions, 120.0)


def check_osc(model, datagrams):
    numbers = []
    for d in datagrams:
        number, _ = osc_messages(d)["/face/frame"]
        got = np.array(osc_messages(d)["/face/markers"]).reshape(-1, 3)
        np.testing.assert_allclose(got, expected_positions(model, number - 1), atol=1e-3)
        numbers.append(number)
    return numbers


@contextlib.asynccontextmanager
async def emulator(take, **kw):
    em = QtmEmulator(take, **kw)
    port = await em.start()
    try:
        yield em, port
    finally:
        await em.close()


# ----------------------------------------------------------------------- URL


def test_qtm_url_defaults_and_options():
    spec = parse_source_url("qtm://127.0.0.1")
    assert (spec.kind, spec.target, spec.port) == ("qtm", "127.0.0.1", 22223)
    opts = parse_qtm_url("qtm://127.0.0.5:22300?frequency=60&password=pw")
    assert (opts.host, opts.port, opts.frames, opts.password) == (
        "127.0.0.5", 22300, "frequency:60", "pw")
    for bad, words in [("qtm://h?udp=5000", "give udp=ADDR:PORT"),
                       ("qtm://h?frequency=0", "frequency"),
                       ("qtm://h?speed=2", "unknown option")]:
        with pytest.raises(ConfigError, match=words):
            parse_source_url(bad)


def test_label_change_is_described():
    assert describe_label_change(("A", "B"), ("A", "C", "D")) == "'B' -> 'C'; added 'D'"


# ------------------------------------------------------- real client, emulator


@pytest.mark.asyncio
async def test_real_client_gets_labels_frames_timestamps_and_nan():
    take = frames_of_session(synthetic_sentence_b())
    occluded = take.labels[5]
    async with asyncio.timeout(TIMEOUT_S), emulator(
        take, speed=4.0, faults=Faults(occlude=occluded, drop_every=10)
    ) as (_, port):
        conn = await qtm_rt.connect("127.0.0.1", port=port, version="1.25")
        assert conn is not None
        labels = labels_of_parameters(await conn.get_parameters(["3d"]))
        assert tuple(labels) == take.labels
        got: list = []
        done = asyncio.Event()

        def on_packet(packet):
            _, markers = packet.get_3d_markers()
            got.append((packet.framenumber, packet.timestamp, np.array(markers)))
            if len(got) >= 30:
                done.set()

        await conn.stream_frames(components=["3d"], on_packet=on_packet)
        await asyncio.wait_for(done.wait(), WAIT_S)
        conn.disconnect()
    numbers = [n for n, _, _ in got]
    assert numbers[:9] == list(range(1, 10)) and 10 not in numbers  # every 10th dropped
    for number, timestamp, xyz in got:
        assert timestamp == round((number - 1) * 1e6 / 120.0)
        assert xyz.shape == (len(take.labels), 3)
        assert np.all(np.isnan(xyz[5]))
        want = take.positions_mm[number - 1]
        finite = np.isfinite(want)
        finite[5] = False
        np.testing.assert_array_equal(xyz[finite], want[finite])


@pytest.mark.asyncio
async def test_emulator_password_guards_control():
    take = frames_of_session(synthetic_sentence_b())
    async with asyncio.timeout(TIMEOUT_S), emulator(take, password="secret") as (_, port):
        conn = await qtm_rt.connect("127.0.0.1", port=port)
        with pytest.raises(qtm_rt.QRTCommandException):
            await conn.take_control("wrong")
        assert await conn.take_control("secret") == b"You are now master"
        conn.disconnect()


# ---------------------------------------------------------- serve --source qtm


@pytest.mark.asyncio
async def test_serve_qtm_osc_equals_reconstruction(model, tmp_path):
    log = tmp_path / "qtm.log"
    async with asyncio.timeout(TIMEOUT_S), emulator(take_of_model(model, 60), speed=2.0) as (
        _, port
    ), running_server(model, sources=(f"qtm://127.0.0.1:{port}",), record=str(log)) as srv:
        await srv.wait_for_line(lambda line: "4 matched to the layout" in line)
        # The frames after "RT from file started" wait for the labels to be read again,
        # then go out: none is lost.
        await srv.wait_for_line(lambda line: "RT from file stopped" in line)
        datagrams = await srv.wait_for_frames(60)
        lacks = srv.out.matching(lambda line: "QTM PROJECT LACKS head" in line)
        await srv.stop()
    numbers = check_osc(model, datagrams)
    assert numbers == list(range(1, 61))
    assert lacks and "FH_R (1)" in lacks[0]
    replay = read_replay(log)
    assert replay.kind == "udp"
    runs = [r for r in decode_datagrams([p for _, p in replay.records])
            if not isinstance(r, CorruptFrame)]
    assert sum(len(r.frame_numbers) for r in runs) == len(numbers)
    assert set(runs[0].marker_ids) == set(model.selected_ids)
    # The QTM session, replayed later, gives the same output.
    async with asyncio.timeout(TIMEOUT_S), running_server(
        model, sources=(f"replay://{log}?speed=4",)
    ) as again:
        await again.wait_stopped()
    assert check_osc(model, list(again.datagrams)) == numbers


@pytest.mark.asyncio
@pytest.mark.parametrize(("password", "said"), [
    ("secret", "in control of QTM"),
    ("wrong", "could not take control"),
])
async def test_serve_asks_qtm_for_a_reduced_rate_and_control(model, password, said):
    async with asyncio.timeout(TIMEOUT_S), emulator(
        take_of_model(model, 600), loop=True, password="secret"
    ) as (_, port), running_server(
        model, sources=(f"qtm://127.0.0.1:{port}?frequency=60&password={password}",)
    ) as srv:
        await srv.wait_for_line(lambda line: said in line)
        datagrams = await srv.wait_for_frames(20)
        await srv.stop()
    numbers = [osc_messages(d)["/face/frame"][0] for d in datagrams]
    # 60 of QTM's 120 Hz: every second frame, streaming either way.
    assert all(b - a == 2 for a, b in zip(numbers, numbers[1:], strict=False))


@pytest.mark.asyncio
@pytest.mark.parametrize("query", ["", "?udp=0"])  # over TCP; over UDP (test_service_qtm_udp)
async def test_serve_survives_restart_disconnect_and_rename(model, query):
    layout = default_layout()
    async with asyncio.timeout(TIMEOUT_S), emulator(
        take_of_model(model, 1200), speed=1.0, loop=True
    ) as (em, port), running_server(
        model, sources=(f"qtm://127.0.0.1:{port}{query}",), reconnect_min_s=0.05,
        reconnect_max_s=0.2,
    ) as srv:
        await srv.wait_for_frames(10)
        source = srv.server.sources[0]
        await em.restart(down_s=0.3)
        await srv.wait_for_line(lambda line: "disconnected" in line)
        await srv.wait_for_line(lambda line: "4 matched to the layout" in line, count=2)
        n = len(srv.datagrams)
        await srv.wait_for_frames(n + 10)
        em.disconnect_clients()
        await srv.wait_for_line(lambda line: "disconnected" in line, count=2)
        n = len(srv.datagrams)
        await srv.wait_for_frames(n + 10)
        assert source.connects >= 3
        old = layout.names[layout.index_of_id(model.selected_ids[1])]
        em.rename(old, "Subject:RENAMED")
        changed = await srv.wait_for_line(lambda line: "LABELS CHANGED" in line)
        await srv.wait_for_line(lambda line: "LACKS selected" in line)
        n = len(srv.datagrams)
        await srv.wait_for_frames(n + 10)
        summary = await srv.stop()
    assert f"'{old}' -> 'Subject:RENAMED'" in changed[0]
    assert summary.frames_out > 30
    assert (em.datagrams_sent > 30) == bool(query)  # the frames came the way asked for
    assert source.relabels == 1
    assert srv.out.matching(lambda line: "QTM frame counter restarted at" in line)
    assert summary.sequence_events.get("out_of_order", 0) == 0


# ------------------------------------------------------------- the command


@pytest.mark.asyncio
async def test_emulate_command_streams_to_the_real_client():
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "facestream.service", "emulate", "qtm",
        "--session", str(synthetic_sentence_b()), "--port", "0", "--speed", "4",
        "--occlude", "LIP_UC", "--discovery-port", "-1",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )
    try:
        async with asyncio.timeout(TIMEOUT_S):
            line = (await proc.stdout.readline()).decode()
            port = int(re.search(r"127\.0\.0\.1:(\d+)", line)[1])
            conn = await qtm_rt.connect("127.0.0.1", port=port)
            labels = labels_of_parameters(await conn.get_parameters(["3d"]))
            column = labels.index("LIP_UC")
            got: list = []
            await conn.stream_frames(
                components=["3d"],
                on_packet=lambda p: got.append(
                    (p.framenumber, np.array(p.get_3d_markers()[1]), p.timestamp)),
            )
            rc = await proc.wait()  # 327 frames at 4x, then one second
            stderr = (await proc.stderr.read()).decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert rc == 0 and "end of take: 327 frames sent" in stderr
    assert [n for n, _, _ in got] == list(range(1, 328))
    assert all(np.all(np.isnan(xyz[column])) for _, xyz, _ in got)
    assert [t for _, _, t in got] == [round((n - 1) * 1e6 / 120) for n, _, _ in got]
    assert tuple(labels) == frames_of_session(synthetic_sentence_b()).labels


@pytest.mark.asyncio
async def test_serve_says_when_qtm_streams_metres(model):
    take = take_of_model(model, 1200)
    metres = EmulatedTake(take.labels, take.positions_mm / 1000, take.rate_hz)
    async with asyncio.timeout(TIMEOUT_S), emulator(metres, loop=True) as (_, port), \
            running_server(model, sources=(f"qtm://127.0.0.1:{port}",)) as srv:
        warning = await srv.wait_for_line(lambda line: "UNITS?" in line)
        await srv.wait_for_frames(5)  # and it keeps running
    assert "seems to stream metres" in warning[0]


# ------------------------------------------------- frames held for the labels


class _Parameters:
    """A connection whose GetParameters 3D answers the given labels."""

    def __init__(self, emulator: QtmEmulator) -> None:
        self.emulator = emulator

    async def get_parameters(self, _components):
        return self.emulator.parameters_xml().encode()


@pytest.mark.asyncio
async def test_frames_held_for_the_labels_are_delivered_only_if_the_labels_held(model):
    from qtm_rt.packet import QRTEvent, QRTPacket

    take = take_of_model(model, 20)
    em = QtmEmulator(take)
    delivered: list[tuple[int, int]] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            delivered.extend((int(n), receive_ns) for r in runs for n in r.frame_numbers)

        def on_source_state(self, source, state):
            pass

    source = QtmSource("qtm://127.0.0.1", Handler(), model.layout,
                       needed={"selected": model.selected_ids})
    conn = _Parameters(em)
    await source._read_labels(conn, connected=True)

    def packet(number: int) -> QRTPacket:
        return QRTPacket(em.data_packet(number, 0, take.positions_mm[number - 1])[8:])

    source._on_packet(packet(1))
    source._on_event(QRTEvent.EventCaptureStarted)  # QTM's settings may have changed
    for n in (2, 3, 4):
        source._on_packet(packet(n))
    assert [n for n, _ in delivered] == [1]  # held
    await source._read_labels(conn)  # the same labels: the held frames go out, in order
    source._on_packet(packet(5))
    assert [n for n, _ in delivered] == [1, 2, 3, 4, 5] and source.frames_held_back == 0
    times = [t for _, t in delivered]
    assert times == sorted(times)  # each with its own receive time

    source._on_event(QRTEvent.EventCameraSettingsChanged)
    for n in (6, 7):
        source._on_packet(packet(n))
    em.rename(take.labels[0], "Subject:RENAMED")
    await source._read_labels(conn)  # changed: the frames sent under the old labels are dropped
    source._on_packet(packet(8))
    assert [n for n, _ in delivered] == [1, 2, 3, 4, 5, 8] and source.frames_held_back == 2


def test_a_packet_that_claims_more_markers_than_it_holds_is_counted_not_raised(model):
    from qtm_rt.packet import QRTPacket

    take = take_of_model(model, 2)
    em = QtmEmulator(take)
    states: list[str] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            raise AssertionError("a corrupt packet went through")

        def on_source_state(self, source, state):
            states.append(state)

    source = QtmSource("qtm://127.0.0.1", Handler(), model.layout,
                       needed={"selected": model.selected_ids})
    asyncio.run(source._read_labels(_Parameters(em), connected=True))
    body = em.data_packet(1, 0, take.positions_mm[0])[8:]
    for cut in (12, 4, 1):
        source._on_packet(QRTPacket(body[:-cut]))
    assert source.corrupt == 3 and "corrupt QTM packet" in states[-1]


def test_a_bug_after_the_packet_costs_that_frame_not_the_connection(model):
    """An exception in the source's own code is said and counted, never raised into the
    transport callback (qtm-rt's connection, NatNet's endpoint would close)."""
    from facestream.protocol.natnet import (
        NAT_FRAMEOFDATA,
        MarkerSetDescription,
        ModelDef,
        encode_frame,
        encode_message,
    )
    from facestream.service.natnet_source import NatNetSource
    from qtm_rt.packet import QRTPacket

    take = take_of_model(model, 2)
    states: list[str] = []

    class Broken:
        def on_runs(self, source, runs, receive_ns):
            raise RuntimeError("a bug")

        def on_source_state(self, source, state):
            states.append(state)

    em = QtmEmulator(take)
    qtm = QtmSource("qtm://127.0.0.1", Broken(), model.layout,
                    needed={"selected": model.selected_ids})
    asyncio.run(qtm._read_labels(_Parameters(em), connected=True))
    qtm._on_packet(QRTPacket(em.data_packet(1, 0, take.positions_mm[0])[8:]))
    assert qtm.corrupt == 1 and "frame 1 not read (1 so far): RuntimeError: a bug" in states[-1]
    natnet = NatNetSource("natnet://127.0.0.1", Broken(), model.layout,
                          needed={"selected": model.selected_ids})
    natnet.version = (4, 1)
    natnet._on_model_def(ModelDef((MarkerSetDescription("Face", take.labels),)))
    frame = encode_frame(1, 0.0, [("Face", take.positions_mm[0])], [], (4, 1))
    natnet.on_datagram(encode_message(NAT_FRAMEOFDATA, frame), 0)
    assert natnet.corrupt == 1 and "RuntimeError: a bug" in states[-1]
