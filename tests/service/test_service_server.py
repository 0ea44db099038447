"""The server end to end: sources in, OSC out with values checked against the model, faults.

Every test runs the real :class:`facestream.service.server.StreamServer` on the test's
loop through :func:`service_helpers.running_server`, with real sockets on 127.0.0.1
(port 0), real pyserial ports (``loop://``, a pty pair, ``socket://``), and checks what
a local OSC receiver got. Tests wait for events (a datagram, a status line), never
for time to pass; each body runs under ``asyncio.timeout`` so nothing can hang.
"""

from __future__ import annotations

import asyncio
import os
import socket

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet, encode_serial
from facestream.service.config import ConfigError, ServeConfig
from facestream.service.logfile import read_log
from facestream.service.server import StreamServer
from service_helpers import (
    WAIT_S,
    build_model,
    expected_positions,
    make_frame,
    osc_messages,
    running_server,
    start_collector,
    write_log,
)

pytestmark = pytest.mark.asyncio
TIMEOUT_S = 15


def markers_of(datagram: bytes) -> np.ndarray:
    return np.array(osc_messages(datagram)["/face/markers"]).reshape(-1, 3)


def frame_of(datagram: bytes) -> tuple[int, int]:
    number, flags = osc_messages(datagram)["/face/frame"]
    return number, flags


def check_values(model, datagrams, first_index=0):
    for d in datagrams:
        number, _ = frame_of(d)
        np.testing.assert_allclose(markers_of(d), expected_positions(model, number), atol=1e-3)
    return [frame_of(d)[0] for d in datagrams]


async def wait_until(predicate, timeout=WAIT_S):
    async def _poll():
        while not predicate():
            await asyncio.sleep(0.005)

    await asyncio.wait_for(_poll(), timeout)


# ----------------------------------------------------------------------------- UDP


def _has_field(text: str):
    """A status-line predicate: some field contains ``text``."""
    return lambda fields: any(text in f for f in fields)


async def test_udp_input_to_osc_values(model):
    async with asyncio.timeout(TIMEOUT_S), running_server(model) as srv:
        port = srv.osc_ports[0]
        tx = await srv.udp_sender()
        for i in range(20):
            tx.sendto(encode_packet(make_frame(model, i)))
            await asyncio.sleep(0.002)
        await srv.wait_for_frames(20)
        assert check_values(model, srv.datagrams) == list(range(20))
        await srv.wait_for_status(lambda fields: " in 20 (" in fields[0])  # a status line
        summary = await srv.stop()
    assert summary.frames_in == 20 and summary.frames_out == 20
    text = srv.out.getvalue()
    assert "[serve " in text and "in 20" in text
    assert f"osc 127.0.0.1:{port}: sent 20 dropped 0 errors 0" in text
    assert "facestream serve stopped: test done" in text
    assert summary.latency_p50_ms > 0


async def test_udp_allow_list_and_remote_bind(model):
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, allow_sender=("127.0.0.2",)) as srv,
    ):
        tx = await srv.udp_sender()
        for i in range(5):
            tx.sendto(encode_packet(make_frame(model, i)))
        await srv.wait_for_status(lambda fields: "rejected senders 5" in fields)
        summary = await srv.stop()
    assert summary.frames_in == 0 and srv.datagrams == []
    assert "datagrams from senders not allowed: 5" in summary.text
    with pytest.raises(ConfigError, match="pass --allow-remote"):
        StreamServer(ServeConfig(model="m", source=("udp://0.0.0.0:0",)).validate(), model)


async def test_busy_udp_port_is_a_clear_error(model):
    from facestream.service.config import SourceError

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    try:
        async with (
            asyncio.timeout(TIMEOUT_S),
            running_server(model, sources=[f"udp://127.0.0.1:{port}"], receivers=0,
                           status_interval=0) as srv,
        ):
            with pytest.raises(SourceError, match=f"udp 127.0.0.1:{port}: cannot bind"):
                await srv.wait_stopped()
    finally:
        busy.close()


# -------------------------------------------------------------------------- serial


async def test_serial_loop_url_to_osc(model):
    async with asyncio.timeout(TIMEOUT_S), running_server(model, sources=["loop://"]) as srv:
        source = srv.server.sources[0]
        await source.connected.wait()
        source.port.write_timeout = None  # loop:// simulates baud-rate timing otherwise
        stream = b"".join(encode_serial(make_frame(model, i)) for i in range(12))
        # Arbitrary chunking: the decoder must not care.
        for start in range(0, len(stream), 37):
            source.port.write(stream[start : start + 37])
            await asyncio.sleep(0.001)
        await srv.wait_for_frames(12)
        assert check_values(model, srv.datagrams) == list(range(12))


async def test_serial_pty_pair_to_osc(model):
    master, slave = os.openpty()
    name = os.ttyname(slave)
    try:
        async with (
            asyncio.timeout(TIMEOUT_S),
            running_server(model, sources=[f"serial://{name}?baud=921600"]) as srv,
        ):
            await srv.server.sources[0].connected.wait()
            for i in range(10):
                os.write(master, encode_serial(make_frame(model, i)))
                await asyncio.sleep(0.002)
            await srv.wait_for_frames(10)
            assert check_values(model, srv.datagrams) == list(range(10))
    finally:
        os.close(master)
        os.close(slave)


async def test_garbage_and_half_packets_on_the_line(model):
    async with asyncio.timeout(TIMEOUT_S), running_server(model, sources=["loop://"]) as srv:
        server = srv.server
        source = server.sources[0]
        await source.connected.wait()
        source.port.write_timeout = None
        good = [encode_serial(make_frame(model, i)) for i in range(6)]
        source.port.write(b"\x13\x37garbage\xff\x00")  # noise then a delimiter
        source.port.write(good[0])
        source.port.write(good[1][: len(good[1]) // 2])  # half a packet, then a new one
        source.port.write(good[2])
        flipped = bytearray(good[3])
        flipped[10] ^= 0x40  # CRC failure
        source.port.write(bytes(flipped))
        source.port.write(good[4] + good[5])
        await srv.wait_for_frames(3)
        # A status line once the whole stream is through: three frames out, the gaps counted.
        await srv.wait_for_status(
            lambda fields: fields[0].endswith(" out 3") and _has_field("gap")(fields)
        )
        # The half packet has no delimiter, so it swallows the packet after it.
        assert check_values(model, srv.datagrams) == [0, 4, 5]
        assert server.stats.corrupt >= 3
        summary = await srv.stop()
    assert "corrupt packets" in summary.text and summary.corrupt == server.stats.corrupt
    assert "seq gap" in srv.out.getvalue()  # frames 1 and 3 lost: reported as gaps


class _Device:
    """A socket:// serial device: a TCP server that can vanish and come back on its port."""

    def __init__(self) -> None:
        self.writers: list[asyncio.StreamWriter] = []
        self.server: asyncio.base_events.Server | None = None
        self.port = 0

    async def start(self) -> None:
        async def on_client(reader, writer):
            self.writers.append(writer)

        self.server = await asyncio.start_server(on_client, "127.0.0.1", self.port,
                                                 reuse_address=True)
        self.port = self.server.sockets[0].getsockname()[1]

    async def send(self, data: bytes) -> None:
        for w in self.writers:
            w.write(data)
            await w.drain()

    async def vanish(self) -> None:
        assert self.server is not None
        self.server.close()
        for w in self.writers:
            w.close()
        self.writers.clear()
        await self.server.wait_closed()


async def test_device_disappears_and_reappears(model):
    device = _Device()
    await device.start()
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=[f"socket://127.0.0.1:{device.port}"],
                       reconnect_max_s=0.2) as srv,
    ):
        server = srv.server
        source = server.sources[0]
        await source.connected.wait()
        await wait_until(lambda: device.writers)
        await device.send(b"".join(encode_serial(make_frame(model, i)) for i in range(5)))
        await srv.wait_for_frames(5)
        await device.vanish()
        await srv.wait_for_line(lambda line: "DEVICE LOST" in line)
        assert "DEVICE LOST" in srv.out.getvalue()
        # A few failed reconnects while the device is away.
        await srv.wait_for_line(lambda line: ": cannot open (" in line, count=2)
        assert server.stats.outages == 1
        await device.start()
        await srv.wait_for_line(lambda line: line.endswith(": connected"), count=2)
        await wait_until(lambda: device.writers)
        await device.send(b"".join(encode_serial(make_frame(model, i)) for i in range(5, 10)))
        await srv.wait_for_frames(10)
        assert check_values(model, srv.datagrams) == list(range(10))
        summary = await srv.stop()
        await device.vanish()
    assert "source outages 1" in summary.text
    assert "2 connection(s), 1 outage(s)" in summary.text


# --------------------------------------------------------------------------- faults


async def test_receiver_down_then_back(model):
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens: ICMP port unreachable
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, receivers=0, osc=(f"127.0.0.1:{port}",)) as srv,
    ):
        tx = await srv.udp_sender()
        for i in range(10):
            tx.sendto(encode_packet(make_frame(model, i)))
            await asyncio.sleep(0.003)
        # The status line names the error once the sink has counted one.
        await srv.wait_for_status(_has_field("ConnectionRefusedError"))
        rx, coll, _ = await start_collector(port)  # the receiver comes back
        for i in range(10, 20):
            tx.sendto(encode_packet(make_frame(model, i)))
            await asyncio.sleep(0.003)
        await coll.wait_for(10)
        numbers = check_values(model, coll.datagrams)
        assert numbers[-1] == 19
        summary = await srv.stop()
        rx.close()
    assert summary.frames_out == 20
    assert "ConnectionRefusedError" in srv.out.getvalue()  # the status line names the error
    assert summary.sinks[f"osc 127.0.0.1:{port}"]["errors"] >= 1


async def test_occluded_selected_marker_flagged_and_reconstructed(model):
    async with asyncio.timeout(TIMEOUT_S), running_server(model) as srv:
        tx = await srv.udp_sender()
        tx.sendto(encode_packet(make_frame(model, 1)))
        tx.sendto(encode_packet(make_frame(model, 2, occlude=1)))
        datagrams = await srv.wait_for_frames(2)
        summary = await srv.stop()
    assert frame_of(datagrams[0]) == (1, 0)
    # bit 0: selected markers were filled; bits 8-15: how many were not observed
    assert frame_of(datagrams[1]) == (2, 1 | (1 << 8))
    got = markers_of(datagrams[1])
    assert np.all(np.isfinite(got))
    want = expected_positions(model, 2)
    occluded_col = model.layout.index_of_id(model.selected_ids[1])
    assert np.linalg.norm(got[occluded_col] - want[occluded_col]) < 5.0  # filled, near truth
    assert summary.filled == 1


async def test_wrong_model_names_missing_markers(model):
    async with asyncio.timeout(TIMEOUT_S), running_server(model) as srv:
        tx = await srv.udp_sender()
        other = MarkerFrame(0, 0, (11, 13, 21), ((1.0, 2.0, 3.0),) * 3)  # eyelids and nose
        tx.sendto(encode_packet(other))
        await srv.wait_for_frames(1)
        await srv.wait_for_status(_has_field("missing LIP_LCN (40)"))
        summary = await srv.stop()
    text = srv.out.getvalue()
    assert "WRONG MODEL OR MISSING MARKERS?" in text
    for name in ("LIP_LCN (40)", "LIP_UC (36)", "LIP_LC (34)", "LIP_RC (38)"):
        assert name in text
    assert summary.held == 1  # server kept running and reported
    assert "missing LIP_LCN (40)" in text  # also on the status line


async def test_head_pose_is_forwarded(model):
    async with asyncio.timeout(TIMEOUT_S), running_server(model) as srv:
        tx = await srv.udp_sender()
        frame = make_frame(model, 4, extra_ids=(1, 2, 3))
        shifted = MarkerFrame(4, 0, frame.marker_ids,
                              tuple((x + 10.0, y, z) for x, y, z in frame.positions_mm))
        tx.sendto(encode_packet(shifted))
        await srv.wait_for_frames(1)
    msgs = osc_messages(srv.datagrams[0])
    np.testing.assert_allclose(msgs["/face/head"], [10, 0, 0, 1, 0, 0, 0], atol=1e-3)
    np.testing.assert_allclose(markers_of(srv.datagrams[0]), expected_positions(model, 4),
                               atol=1e-3)


# -------------------------------------------------------------------------- replay


async def test_golden_replay_to_osc(model, tmp_path):
    log = tmp_path / "golden.log"
    write_log(log, model, [make_frame(model, i) for i in range(30)])
    from facestream.service.logfile import read_replay

    replay = read_replay(log)
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=[f"replay://{log}?speed=4"], status_interval=0) as srv,
    ):
        summary = await srv.wait_stopped()  # ends by itself
        await srv.wait_for_frames(30)
    assert len(replay.records) == 30
    assert summary.reason == "end of replay"
    assert check_values(model, srv.datagrams) == list(range(30))
    # Recorded and reported; its size is the machine's business (benchmarks/serve_bench.py).
    timing = summary.replay_timing_error_ms
    assert set(timing) >= {"p50", "p99", "max"} and all(v >= 0 for v in timing.values())
    assert "replay timing error" in summary.text


async def test_replay_of_a_serial_log_as_fast_as_possible(model, tmp_path):
    log = tmp_path / "serial.log"
    write_log(log, model, [make_frame(model, i) for i in range(300)], framing="serial")
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=[f"replay://{log}?speed=0"], status_interval=0,
                       loop_replay=2) as srv,
    ):
        summary = await srv.wait_stopped()
        await srv.wait_for_frames(300)
    port = srv.osc_ports[0]
    assert summary.frames_in == 600
    assert summary.sinks[f"osc 127.0.0.1:{port}"]["sent"] == 600
    assert summary.sequence_events.get("reset") == 1  # the second lap restarts at 0
    check_values(model, srv.datagrams[:300])


async def test_recorder_keeps_every_received_packet(model, tmp_path):
    log = tmp_path / "rec.log"
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, receivers=0, record=str(log)) as srv,
    ):
        server = srv.server
        tx = await srv.udp_sender()
        sent = [encode_packet(make_frame(model, i)) for i in range(8)] + [b"not a packet"]
        for d in sent:
            tx.sendto(d)
        await wait_until(lambda: server.stats.packets_in == len(sent))
        summary = await srv.stop()
    result = read_log(log)
    assert [r.payload for r in result.records] == sent  # garbage too: recorded before decoding
    assert result.header.framing == "udp" and not result.truncated
    assert summary.corrupt == 1
    times = [r.receive_time_us for r in result.records]
    assert times == sorted(times)


async def test_multiple_osc_targets_get_the_same_frames(model):
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, receivers=2, osc_layout="per-marker") as srv,
    ):
        c1, c2 = srv.receivers
        p2 = srv.osc_ports[1]
        tx = await srv.udp_sender()
        for i in range(3):
            tx.sendto(encode_packet(make_frame(model, i)))
        await srv.wait_for_status(
            lambda fields: any(f.startswith(f"osc 127.0.0.1:{p2}: sent 3 ") for f in fields)
        )
        # Both sinks handed every datagram to the kernel: read what the sockets hold.
        await c1.flush()
        await c2.flush()
        await srv.stop()
    assert c1.datagrams == c2.datagrams
    msgs: dict = {}
    for d in c1.datagrams:  # 57 per-marker messages span several datagrams; the last win
        msgs.update(osc_messages(d))
    assert msgs["/face/frame"][0] == 2
    col = model.layout.index_of_name("LIP_LCN")
    np.testing.assert_allclose(msgs["/face/marker/LIP_LCN"], expected_positions(model, 2)[col],
                               atol=1e-3)


async def test_slow_sink_drops_oldest_and_never_blocks(model):
    from facestream.service.queues import DropOldestQueue

    q = DropOldestQueue(3)
    for i in range(10):
        q.put(i)
    assert q.dropped == 7 and [q.popleft() for _ in range(3)] == [7, 8, 9]
    async with asyncio.timeout(TIMEOUT_S), running_server(model, queue_size=4) as srv:
        server = srv.server
        port = srv.osc_ports[0]
        await server.sources[0].bound.wait()
        target = server.osc_targets[0]
        target.paused = True  # as if the kernel buffer were full
        for i in range(10):
            server.ingest.on_data("udp", encode_packet(make_frame(model, i)), 0, "test")
        assert target.queue.dropped == 6 and server.stats.frames_out == 10
        target.paused = False
        target.queue.wake()
        await srv.wait_for_frames(4)
        summary = await srv.stop()
    assert [frame_of(d)[0] for d in srv.datagrams] == [6, 7, 8, 9]  # the newest survive
    assert summary.sinks[f"osc 127.0.0.1:{port}"]["dropped"] == 6


async def test_mesh_model_runs(tmp_path):
    model = build_model(mesh_vertices=300)
    async with asyncio.timeout(TIMEOUT_S), running_server(model) as srv:
        server = srv.server
        tx = await srv.udp_sender()
        tx.sendto(encode_packet(make_frame(model, 3)))
        await srv.wait_for_frames(1)
    last = server.pipeline.last_batch
    mesh = last.mesh_vertices_mm(last.count - 1)
    disp = last.disp_selected_mm[last.count - 1]
    np.testing.assert_allclose(mesh, model.mesh.vertices_mm + model.mesh.weights @ disp)


async def test_osc_input_source(model):
    from facestream.protocol.osc import encode_osc_input

    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=["osc://127.0.0.1:0"]) as srv,
    ):
        tx = await srv.udp_sender()
        for i in range(4):
            tx.sendto(encode_osc_input(make_frame(model, i)))
        tx.sendto(b"/face/in/markers\x00\x00\x00\x00,s\x00\x00x\x00\x00\x00")  # wrong tags
        await srv.wait_for_frames(4)
        await srv.wait_for_status(lambda fields: "corrupt 1" in fields)
    assert check_values(model, srv.datagrams) == [0, 1, 2, 3]


async def test_render_without_mesh_says_so_and_keeps_running(model, tmp_path):
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, render=str(tmp_path / "x.mp4")) as srv,
    ):
        tx = await srv.udp_sender()
        tx.sendto(encode_packet(make_frame(model, 0)))
        await srv.wait_for_frames(1)
    assert "renderer off: model has no dense mesh" in srv.out.getvalue()
    assert not (tmp_path / "x.mp4").exists()


async def test_lsl_outlet_channels(model):
    pylsl = pytest.importorskip("pylsl")
    from facestream.service.lsl_output import LslSink

    try:
        sink = LslSink([f"{n}_{a}" for n in model.layout.names for a in "xyz"], 120.0,
                       name="facestream-test", model_id=model.model_id)
    except Exception as exc:  # liblsl missing from the wheel's platform
        pytest.skip(f"liblsl not usable here: {exc}")
    from facestream.service.pipeline import FramePipeline

    batch = FramePipeline(model).process_frame(make_frame(model, 1))
    sink.offer_batch(batch, np.zeros(1, dtype=np.int64))
    info = sink.outlet.get_info()
    assert info.channel_count() == 3 * model.layout.n_markers + 1  # + the frame state
    assert info.channel_format() == pylsl.cf_float32
    assert info.nominal_srate() == 120.0
    ch = info.desc().child("channels").child("channel")
    assert ch.child_value("label") == "FH_R_x"
    for _ in range(3 * model.layout.n_markers):
        ch = ch.next_sibling()
    assert ch.child_value("label") == "frame_flags" and ch.child_value("type") == "Flags"
    task = asyncio.create_task(sink.run())
    await wait_until(lambda: sink.sent == 1)
    task.cancel()
    sink.close()
