"""``facestream emulate serial|udp`` and QTM discovery: serve reads the emulated v1 devices.

The v1 devices share the QTM and NatNet emulators' player, so the frames,
numbers and faults are the same: frame n of the take is frame number n, the
test model's known frame n - 1.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import sys

import numpy as np
import pytest
from facestream.protocol.batch import decode_datagrams
from facestream.protocol.frames import CorruptFrame
from facestream.protocol.stream import StreamDecoder
from facestream.service.emulators.player import Faults
from facestream.service.emulators.qtm import QtmEmulator
from facestream.service.emulators.v1 import SerialEmulator, UdpEmulator
from facestream.service.qtm_discovery import DiscoveryResponder, discover
from service_helpers import OscCollector, running_server, synthetic_sentence_b
from test_service_qtm import check_osc, take_of_model

TIMEOUT_S = 30


@contextlib.asynccontextmanager
async def device(emulator, *start_args):
    where = await emulator.start(*start_args)
    try:
        yield emulator, where
    finally:
        await emulator.close()


async def stop(proc) -> None:
    """Ctrl-C, as an operator's terminal sends it: to the command's whole process group.

    The command runs in its own group (``start_new_session``), so its C3D
    reader processes get the signal too. A reader left behind would keep the
    command's stdout and stderr open, and asyncio's ``wait()`` waits for them
    as well as for the process: the whole suite hung on one such reader
    (fresh clone, 05:10 UTC). If Ctrl-C does not end them in 10 s, the group
    is killed; every wait is bounded.
    """
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
    try:
        await asyncio.wait_for(proc.wait(), 10)
    except TimeoutError:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        await asyncio.wait_for(proc.wait(), 10)


async def start_emulate(
    device: str, *args: str, stderr: int = asyncio.subprocess.PIPE
) -> asyncio.subprocess.Process:
    """``facestream emulate DEVICE --session <sentence b> ARGS`` as a lab starts it.

    Its first stdout line says where it listens or writes.
    """
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "facestream.service", "emulate", device,
        "--session", str(synthetic_sentence_b()), *args,
        stdout=asyncio.subprocess.PIPE, stderr=stderr, start_new_session=True,
    )


async def run_command(*argv: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "facestream.service", *argv,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, start_new_session=True,
    )
    try:
        async with asyncio.timeout(TIMEOUT_S):
            out, err = await proc.communicate()
    finally:
        await stop(proc)
    return proc.returncode or 0, out.decode(), err.decode()


# ------------------------------------------------------------------ UDP device


@pytest.mark.asyncio
async def test_serve_udp_from_the_udp_emulator_equals_reconstruction(model):
    async with asyncio.timeout(TIMEOUT_S), running_server(model) as srv:
        sender = await srv.udp_sender()
        host, port = sender.get_extra_info("peername")[:2]
        sender.close()
        em = UdpEmulator(take_of_model(model, 60), layout=model.layout, speed=4.0)
        async with device(em, host, port):
            await asyncio.wait_for(em.finished.wait(), TIMEOUT_S)
            datagrams = await srv.wait_for_frames(60)
    assert check_osc(model, datagrams) == list(range(1, 61))


@pytest.mark.asyncio
async def test_udp_emulator_faults_drop_occlude_restart_and_pulled_cable(model):
    layout = model.layout
    occluded = layout.names[layout.index_of_id(model.selected_ids[2])]
    loop = asyncio.get_running_loop()
    rx_transport, rx = await loop.create_datagram_endpoint(
        OscCollector, local_addr=("127.0.0.1", 0))
    port = rx_transport.get_extra_info("sockname")[1]
    faults = Faults(drop_every=7, occlude=occluded, restart_after_s=0.3,
                    disconnect_after_s=0.6)
    em = UdpEmulator(take_of_model(model, 100000), layout=layout, loop=True, faults=faults,
                     down_s=0.2)
    try:
        async with asyncio.timeout(TIMEOUT_S), device(em, "127.0.0.1", port):
            await rx.wait_for(150)
    finally:
        rx_transport.close()
    frames = [f for r in decode_datagrams(rx.datagrams) if not isinstance(r, CorruptFrame)
              for f in r.to_frames()]
    numbers = [f.frame_number for f in frames]
    assert all(n % 7 for n in numbers)
    resets = [i for i in range(1, len(numbers)) if numbers[i] < numbers[i - 1]]
    assert len(resets) == 1 and numbers[resets[0]] in (1, 2)  # restarted once, at frame 1
    after = numbers[resets[0]:]
    gaps = [b - a for a, b in zip(after, after[1:], strict=False) if b - a > 2]
    assert gaps and gaps[0] >= 0.1 * 120  # the cable pulled for 0.2 s: its frames lost
    column = list(frames[0].marker_ids).index(model.selected_ids[2])
    assert all(np.isnan(f.positions_mm[column][0]) for f in frames)
    assert frames[0].device_time_us == round((frames[0].frame_number - 1) * 1e6 / 120)


# --------------------------------------------------------------- serial device


@pytest.mark.asyncio
async def test_serve_serial_from_the_pty_emulator_survives_a_disconnect(model, tmp_path):
    link = tmp_path / "ttyFACE"
    em = SerialEmulator(take_of_model(model, 100000), layout=model.layout, loop=True,
                        link=link, down_s=0.1)
    async with asyncio.timeout(TIMEOUT_S), device(em) as (_, path), running_server(
        model, sources=(f"serial://{path}",), reconnect_min_s=0.05, reconnect_max_s=0.2,
    ) as srv:
        assert path == str(link) and os.path.realpath(link).startswith("/dev/")
        await srv.wait_for_frames(20)
        await em.disconnect()
        await srv.wait_for_line(lambda line: "DEVICE LOST" in line)
        await srv.wait_for_line(lambda line: "connected" in line and "LOST" not in line,
                                count=2)
        n = len(srv.datagrams)
        datagrams = await srv.wait_for_frames(n + 20)
        summary = await srv.stop()
    numbers = check_osc(model, datagrams[-20:])
    assert numbers == sorted(numbers)
    assert summary.frames_out >= n + 20


@pytest.mark.asyncio
async def test_emulate_serial_command_prints_the_pty_and_writes_cobs_frames(tmp_path):
    proc = await start_emulate("serial", "--speed", "2")
    fd = -1
    try:
        async with asyncio.timeout(TIMEOUT_S):
            line = (await proc.stdout.readline()).decode()
            path = re.search(r"writing to (\S+)", line)[1]
            fd = os.open(path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
            decoder = StreamDecoder()
            frames = []
            while len(frames) < 30:
                await asyncio.sleep(0.005)
                with contextlib.suppress(BlockingIOError):
                    decoder.feed(os.read(fd, 65536))
                frames += [e for e in decoder.events() if not isinstance(e, CorruptFrame)]
            rc = await proc.wait()  # 327 frames at 2x, then one second
    finally:
        if fd >= 0:
            os.close(fd)
        await stop(proc)
    assert rc == 0
    assert "57 labels" in line
    numbers = [f.frame_number for f in frames]
    # Before anyone read, the full pty dropped what waited (as a serial line would);
    # once read, every frame arrives in order.
    assert numbers == sorted(set(numbers))
    assert numbers[-20:] == list(range(numbers[-20], numbers[-20] + 20))
    assert all(f.n_markers == 57 for f in frames)


def test_emulate_rejects_an_occluded_label_the_take_lacks():
    rc, _, err = asyncio.run(run_command(
        "emulate", "udp", "--session", str(synthetic_sentence_b()), "--occlude", "NOSE_TIP_X"))
    assert rc == 1 and "--occlude 'NOSE_TIP_X': no such label" in err


# ------------------------------------------------------------------ discovery


@pytest.mark.asyncio
async def test_discovery_answers_with_the_emulators_rt_port(model):
    em = QtmEmulator(take_of_model(model, 10))
    async with asyncio.timeout(TIMEOUT_S), device(em) as (_, rt_port):
        responder = DiscoveryResponder(rt_port, info="lab-pc, QTM 2024.2, 0 cameras")
        port = await responder.start("127.0.0.1", 0)
        try:
            found = await discover("127.0.0.1", timeout_s=0.3, port=port)
        finally:
            responder.close()
    assert [(a.info, a.host, a.port + 1) for a in found] == [
        (b"lab-pc, QTM 2024.2, 0 cameras", "127.0.0.1", rt_port)]
    assert responder.requests == 1


@pytest.mark.asyncio
async def test_discover_command_lists_the_emulated_qtm_and_nobody_else():
    proc = await start_emulate("qtm", "--port", "0", "--discovery-port", "0")
    try:
        async with asyncio.timeout(TIMEOUT_S):
            line = (await proc.stdout.readline()).decode()
            rt_port, discovery_port = re.search(
                r"listening on 127\.0\.0\.1:(\d+), discovery on 127\.0\.0\.1:(\d+)", line
            ).groups()
            rc, out, _ = await run_command("discover", "qtm", "--port", discovery_port,
                                           "--timeout-s", "0.5")
    finally:
        await stop(proc)
    assert rc == 0
    assert out.splitlines()[0].startswith(f"qtm://127.0.0.1:{rt_port}  ")
    assert "facestream emulate" in out.splitlines()[0]
    assert out.splitlines()[-1].startswith("1 QTM server(s) answered (this machine")
    # Nobody at that port any more: zero answers, still exit 0.
    rc, out, _ = await run_command("discover", "qtm", "--port", discovery_port,
                                   "--timeout-s", "0.2")
    assert rc == 0 and out.startswith("0 QTM server(s) answered")


@pytest.mark.asyncio
async def test_discovery_ignores_malformed_answers_and_requests():
    loop = asyncio.get_running_loop()
    # A peer that answers every datagram with junk: discover must not raise.
    class Junk(asyncio.DatagramProtocol):
        def connection_made(self, transport):
            self.transport = transport

        def datagram_received(self, data, addr):
            self.transport.sendto(b"\x05\x00", addr)
            self.transport.sendto(b"\xff" * 40, addr)

    transport, _ = await loop.create_datagram_endpoint(Junk, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    try:
        assert await discover("127.0.0.1", timeout_s=0.2, port=port) == []
    finally:
        transport.close()
    responder = DiscoveryResponder(22223)
    rport = await responder.start("127.0.0.1", 0)
    sender, _ = await loop.create_datagram_endpoint(
        asyncio.DatagramProtocol, remote_addr=("127.0.0.1", rport))
    sender.sendto(b"not a discovery packet")
    await asyncio.sleep(0.1)
    sender.close()
    responder.close()
    assert responder.requests == 0
