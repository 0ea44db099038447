"""NatNet end to end: ``serve --source natnet://`` against the loopback Motive emulator."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.service.config import ConfigError
from facestream.service.emulators.natnet import NatNetEmulator
from facestream.service.emulators.player import Faults
from facestream.service.natnet_source import parse_natnet_url
from facestream.service.sources import parse_source_url
from service_helpers import osc_messages, running_server
from test_service_qtm import check_osc, take_of_model

TIMEOUT_S = 30


@contextlib.asynccontextmanager
async def motive(take, **kw):
    em = NatNetEmulator(take, **kw)
    port = await em.start()
    try:
        yield em, port
    finally:
        await em.close()


def test_natnet_url():
    spec = parse_source_url("natnet://127.0.0.2")
    assert (spec.kind, spec.target, spec.port) == ("natnet", "127.0.0.2", 1510)
    opts = parse_natnet_url("natnet://127.0.0.2?local=127.0.0.5&mode=multicast&up=y")
    assert (opts.local, opts.mode, opts.up, opts.group) == (
        "127.0.0.5",
        "multicast",
        "y",
        "239.255.42.99",
    )
    for bad in ("natnet://h?mode=broadcast", "natnet://h?up=x", "natnet://h?speed=1"):
        with pytest.raises(ConfigError):
            parse_source_url(bad)


def test_y_up_is_turned_into_z_up(model):
    """Motive's default Y-up: (x, y, z) -> (x, -z, y), the Z-up frame of the layouts."""
    from facestream.protocol.natnet import (
        NAT_FRAMEOFDATA,
        MarkerSetDescription,
        ModelDef,
        encode_frame,
        encode_message,
    )
    from facestream.service.natnet_source import NatNetSource

    layout = model.layout
    labels = tuple(layout.names[layout.index_of_id(i)] for i in model.selected_ids)
    runs: list = []

    class Handler:
        def on_runs(self, source, got, receive_ns):
            runs.extend(got)

        def on_source_state(self, source, state):
            pass

    xyz = np.array(
        [[10.0, 20.0, 30.0], [-40.0, 50.0, 60.0], [70.0, -80.0, 90.0], [1.0, 2.0, 300.0]]
    )
    for up, want in (("z", xyz), ("y", xyz[:, [0, 2, 1]] * [1, -1, 1])):
        runs.clear()
        source = NatNetSource(
            f"natnet://127.0.0.1?up={up}",
            Handler(),
            layout,
            needed={"selected": model.selected_ids},
        )
        source.version = (4, 1)
        source._on_model_def(ModelDef((MarkerSetDescription("Face", labels),)))
        frame = encode_frame(1, 0.0, [("Face", xyz)], [], (4, 1))
        source.on_datagram(encode_message(NAT_FRAMEOFDATA, frame), 0)
        (run,) = runs
        by_id = dict(zip(run.marker_ids, run.positions_mm[0], strict=True))
        got = np.array([by_id[i] for i in model.selected_ids])
        np.testing.assert_allclose(got, want, rtol=1e-6)


@pytest.mark.asyncio
@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
async def test_serve_natnet_osc_equals_reconstruction(model, version):
    async with (
        asyncio.timeout(TIMEOUT_S),
        motive(take_of_model(model, 60), version=version, speed=2.0) as (em, port),
        running_server(model, sources=(f"natnet://127.0.0.1:{port}",)) as srv,
    ):
        await srv.wait_for_line(lambda line: f"NatNet {version[0]}.{version[1]}" in line)
        await srv.wait_for_line(lambda line: "4 matched to the layout" in line)
        first = (await srv.wait_for_frames(1))[0]
        # Every frame from the first one out to the take's last, 60.
        datagrams = list(await srv.wait_for_frames(61 - osc_messages(first)["/face/frame"][0]))
        await asyncio.wait_for(em.finished.wait(), TIMEOUT_S)
        await srv.stop()
    numbers = check_osc(model, datagrams)
    # Frames sent before the model definition arrived are held back, never guessed.
    assert numbers and numbers == list(range(numbers[0], 61)) and numbers[0] <= 10


@pytest.mark.asyncio
async def test_serve_natnet_survives_restart_rename_and_occlusion(model):
    layout = default_layout()
    occluded = layout.names[layout.index_of_id(model.selected_ids[0])]
    async with (
        asyncio.timeout(TIMEOUT_S),
        motive(take_of_model(model, 1200), loop=True, faults=Faults(occlude=occluded)) as (
            em,
            port,
        ),
        running_server(
            model,
            sources=(f"natnet://127.0.0.1:{port}",),
            reconnect_min_s=0.05,
            reconnect_max_s=0.2,
        ) as srv,
    ):
        await srv.wait_for_frames(10)
        source = srv.server.sources[0]
        await em.restart(down_s=2.5)
        await srv.wait_for_line(lambda line: "no answer from Motive" in line)
        await srv.wait_for_line(lambda line: "counter restarted" in line)
        n = len(srv.datagrams)
        await srv.wait_for_frames(n + 10)
        old = layout.names[layout.index_of_id(model.selected_ids[1])]
        em.rename(old, "RENAMED")
        await srv.wait_for_line(lambda line: "models changed" in line)
        changed = await srv.wait_for_line(lambda line: "LABELS CHANGED" in line)
        n = len(srv.datagrams)
        await srv.wait_for_frames(n + 10)
        summary = await srv.stop()
    assert f"'Face:{old}' -> 'Face:RENAMED'" in changed[0]
    assert source.relabels == 1 and summary.filled > 0
    assert np.isfinite(summary.frames_out)


@pytest.mark.asyncio
async def test_emulate_natnet_command_answers_a_natnet_client():
    import re

    from facestream.protocol.natnet import (
        NAT_CONNECT,
        NAT_FRAMEOFDATA,
        NAT_MODELDEF,
        NAT_REQUEST_MODELDEF,
        NAT_SERVERINFO,
        decode_frame,
        decode_message,
        decode_model_def,
        decode_server_info,
        encode_message,
    )
    from service_helpers import OscCollector
    from test_service_emulate import start_emulate, stop

    proc = await start_emulate("natnet", "--port", "0", "--speed", "4", "--natnet-version", "3.1")
    try:
        async with asyncio.timeout(TIMEOUT_S):
            line = (await proc.stdout.readline()).decode()
            port = int(re.search(r"127\.0\.0\.1:(\d+)", line)[1])
            loop = asyncio.get_running_loop()
            transport, rx = await loop.create_datagram_endpoint(
                OscCollector, remote_addr=("127.0.0.1", port)
            )
            transport.sendto(encode_message(NAT_CONNECT, b""))
            await rx.wait_for(1)
            message_id, payload = decode_message(rx.datagrams[0])
            assert message_id == NAT_SERVERINFO
            assert decode_server_info(payload).natnet_version[:2] == (3, 1)
            transport.sendto(encode_message(NAT_REQUEST_MODELDEF, b""))
            rc = await proc.wait()
            transport.close()
    finally:
        await stop(proc)  # bounded, and the whole process group (see stop)
    assert rc == 0
    messages = [decode_message(d) for d in rx.datagrams[1:]]
    model = [decode_model_def(p, (3, 1)) for m, p in messages if m == NAT_MODELDEF]
    assert model and len(model[0].marker_sets[0].labels) == 57
    frames = [decode_frame(p, (3, 1)) for m, p in messages if m == NAT_FRAMEOFDATA]
    numbers = [f.frame_number for f in frames]
    # UDP: on a loaded machine the kernel may drop a datagram; none may be invented or reordered.
    assert numbers[0] <= 5 and numbers == sorted(set(numbers)) and numbers[-1] <= 327
    assert len(numbers) > 300
    assert frames[1].timestamp_s == pytest.approx(1 / 120)


def test_frames_before_the_first_model_definition_go_out_when_it_comes(model):
    from facestream.protocol.natnet import (
        NAT_FRAMEOFDATA,
        NAT_MODELDEF,
        MarkerSetDescription,
        encode_frame,
        encode_message,
        encode_model_def,
    )
    from facestream.service.natnet_source import NatNetSource

    take = take_of_model(model, 5)
    numbers: list[int] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            numbers.extend(int(n) for r in runs for n in r.frame_numbers)

        def on_source_state(self, source, state):
            pass

    source = NatNetSource(
        "natnet://127.0.0.1", Handler(), model.layout, needed={"selected": model.selected_ids}
    )
    source.version = (4, 1)

    def frame(n: int, sets=("Face",)) -> bytes:
        payload = encode_frame(n, 0.0, [(s, take.positions_mm[n - 1]) for s in sets], [], (4, 1))
        return encode_message(NAT_FRAMEOFDATA, payload)

    source.on_datagram(frame(1), 0)
    source.on_datagram(frame(2, sets=("Other",)), 0)  # does not fit the definition to come
    source.on_datagram(frame(3), 0)
    assert numbers == []
    model_def = encode_model_def([MarkerSetDescription("Face", take.labels)], (4, 1))
    source.on_datagram(encode_message(NAT_MODELDEF, model_def), 0)
    source.on_datagram(frame(4), 0)
    assert numbers == [1, 3, 4] and source.frames_held_back == 1
