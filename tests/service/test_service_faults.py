"""Faults that must never cost a trial, each reproduced as an operator meets it.

One test (or a few) per fault of the issue "Never the reason a trial is lost":
a stalled stdout, kernel UDP drops, gaps in the frame numbers, IPv4-mapped
senders on a dual-stack socket, racing log creators, a full disk while
recording, and LSL's sockets. the fault matrix in ``docs/service.md`` lists every fault with
what the operator sees, what is lost, and the test here that shows it.

The subprocess harness (``fault_harness.py``) is also run, for longer and
faster, by ``benchmarks/fault_figures.py``; the figures are
measured there, never asserted here (two noisy cores). The one bound here, a
frame delayed over 50 ms by a stalled pipe, is about 6 frame periods: a
blocked write would delay frames by seconds, not milliseconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from facestream.calibration.model_file import RegionModelFile, save_model
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.console import OperatorConsole
from facestream.service.logfile import LogFileError, LogWriter, open_recording, read_log
from facestream.service.sinks import RecorderSink
from facestream.service.sources import UdpSource, parse_source_url
from facestream.service.status import ServerStats
from fault_harness import (
    FACESTREAM,
    BatchRecorder,
    DiskFullFor,
    ServeProcess,
    alternating_packets,
    full_pipe,
    process_sockets,
    send_paced,
)
from service_helpers import WAIT_S, build_model, make_frame, running_server

LINUX = sys.platform.startswith("linux")


@pytest.fixture
def model_file(tmp_path: Path) -> Path:
    path = tmp_path / "model.npz"
    save_model(path, build_model())
    return path


# ------------------------------------------------------------ stalled stdout


@pytest.mark.slow
@pytest.mark.skipif(not LINUX, reason="finds the server's port in /proc (Linux)")
def test_a_stalled_output_pipe_delays_no_frame_and_sigint_still_stops_serve(
        model_file: Path, tmp_path: Path) -> None:
    model = build_model()
    serve = ServeProcess(model_file, stalled=True)
    try:
        serve.start_stream(alternating_packets(model, 0, 50))
        first = 100
        packets = alternating_packets(model, first, 600)  # 5 s at 120 Hz
        sent_ns = send_paced(packets, serve.port, 120.0, tmp_path)
        last = first + len(packets) - 1
        assert serve.receiver.wait_until(lambda r: last in r.frames), "last frame never arrived"
        arrivals = serve.receiver.arrivals()
        missing = [first + i for i in range(len(packets)) if first + i not in arrivals]
        assert missing == []
        delays_ms = [(arrivals[first + i] - t) / 1e6 for i, t in enumerate(sent_ns)]
        assert max(delays_ms) < 50.0, f"worst frame {max(delays_ms):.1f} ms late"
        rc, _ = serve.interrupt(timeout_s=5.0)  # the pipe is still full
        assert rc == 0
    finally:
        serve.close()


@pytest.mark.skipif(not LINUX, reason="finds the server's port in /proc (Linux)")
def test_once_the_output_moves_again_the_operator_reads_the_folded_repeats(
        model_file: Path, tmp_path: Path) -> None:
    model = build_model()
    serve = ServeProcess(model_file, stalled=True)
    try:
        serve.start_stream(alternating_packets(model, 0, 50))
        # 1.5 s of a changing marker set: more than one rate-limit interval (1 s).
        send_paced(alternating_packets(model, 100, 180), serve.port, 120.0, tmp_path)
        serve.drain()
        deadline = time.monotonic() + WAIT_S
        while "more like it" not in serve.text() and time.monotonic() < deadline:
            time.sleep(0.02)
        rc, _ = serve.interrupt()
        assert rc == 0
    finally:
        serve.close()
    text = serve.text()
    wrong = [line for line in text.splitlines() if "WRONG MODEL OR MISSING MARKERS?" in line]
    assert 1 <= len(wrong) <= 4, wrong  # ~230 frames changed the marker set
    assert any("more like it in the last" in line for line in wrong)
    assert "repeats folded" in text.split("facestream serve stopped:")[-1]


@pytest.mark.slow
def test_a_server_error_with_a_stalled_output_still_exits(model_file: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))  # the source's port is taken: serve fails, exit code 1
        serve = ServeProcess(model_file, stalled=True,
                             source=f"udp://127.0.0.1:{busy.getsockname()[1]}")
        try:
            try:
                rc = serve.proc.wait(20.0)  # start-up alone took > 5 s on a loaded machine
            except subprocess.TimeoutExpired:
                rc = None
            assert rc == 1
        finally:
            serve.close()


def test_operator_console_never_blocks_on_a_pipe_nobody_reads() -> None:
    read_fd, write_fd = full_pipe()
    stream = os.fdopen(write_fd, "w")
    console = OperatorConsole(stream, max_lines=100)
    try:
        def say_all() -> None:
            for i in range(10_000):
                console.say(f"line {i}")

        # A blocked say() would hang the loop forever; 5 s is only a liveness bound.
        sayer = threading.Thread(target=say_all, daemon=True)
        sayer.start()
        sayer.join(5.0)
        assert not sayer.is_alive(), "say() blocked on the stalled pipe"
        # 100 lines wait in the queue, and at most one is stuck in the writer's write().
        assert console.dropped in (10_000 - 101, 10_000 - 100)
        t0 = time.monotonic()
        assert console.close(timeout_s=0.2) is False  # the queued lines could not go out
        assert time.monotonic() - t0 < 5.0
        console.say("after close")  # dropped quietly, never raises
    finally:
        os.close(read_fd)  # the writer's writes now fail at once (EPIPE) and it ends
        deadline = time.monotonic() + WAIT_S
        while console.pending and time.monotonic() < deadline:
            time.sleep(0.01)
        with contextlib.suppress(BrokenPipeError):
            stream.close()


@pytest.mark.asyncio
async def test_a_changing_marker_set_prints_one_line_per_second_and_counts_the_rest() -> None:
    model = build_model()
    async with running_server(model) as srv:
        tx = await srv.udp_sender()
        for p in alternating_packets(model, 0, 240):
            tx.sendto(p)
        await srv.wait_for_frames(240)
        summary = await srv.stop()
    lines = srv.out.matching(lambda line: "WRONG MODEL OR MISSING MARKERS?" in line)
    folded = srv.server.console.suppressed
    assert len(lines) + folded == 240  # every frame changed the set: each is a line or counted
    assert len(lines) <= 1 + summary.elapsed_s + 1
    assert f"repeats folded {folded}" in summary.text


# ----------------------------------------------------------------- UDP loss


async def _burst_into_a_small_buffer(burst: int, *, fence: bool) -> tuple[UdpSource, int]:
    """``burst`` datagrams into a UdpSource with a 4 KiB buffer while its loop cannot read.

    Waits until the source has read what the buffer held (a batch shorter
    than ``max_batch``: the socket was empty); with ``fence``, then sends one
    more datagram and waits for it. Returns the source and the datagrams it
    handed on.
    """
    handler = BatchRecorder()
    source = UdpSource(parse_source_url("udp://127.0.0.1:0"), handler, ServerStats(),
                       receive_buffer_bytes=4096, max_batch=64)
    task = asyncio.create_task(source.run())
    try:
        async with asyncio.timeout(WAIT_S):
            await source.bound.wait()
        assert source.address is not None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(burst):  # the loop does not run meanwhile: the buffer overflows
                tx.sendto(b"burst %d" % i, source.address)
            await handler.until(lambda: any(n < source.max_batch for n in handler.batch_sizes))
            if fence:
                tx.sendto(b"fence", source.address)
                await handler.until(lambda: b"fence" in handler.payloads)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    return source, len(handler.payloads)


@pytest.mark.asyncio
@pytest.mark.skipif(not LINUX, reason="the kernel drop counter (SO_RXQ_OVFL) is Linux only")
async def test_datagrams_the_kernel_drops_are_counted_by_the_udp_source() -> None:
    # The kernel stamps its drop count on each datagram it queues, so the
    # drops at the end of a burst are known with the next datagram (the fence).
    source, received = await _burst_into_a_small_buffer(5000, fence=True)
    assert 1 < received < 5000
    assert source.kernel_drops == source.stats.kernel_drops == 5001 - received


@pytest.mark.asyncio
@pytest.mark.skipif(not LINUX, reason="the kernel drop counter (SO_RXQ_OVFL) is Linux only")
async def test_drops_at_the_end_of_a_stream_are_counted_when_the_source_stops() -> None:
    source, received = await _burst_into_a_small_buffer(5000, fence=False)
    assert source.stats.kernel_drops == 5000 - received


@pytest.mark.asyncio
async def test_missing_frames_are_counted_from_the_frame_numbers_not_the_gaps() -> None:
    model = build_model()
    lost = {*range(10, 22), *range(40, 52), *range(70, 82)}  # 36 frames in 3 gaps
    kept = [i for i in range(100) if i not in lost]
    async with running_server(model) as srv:
        tx = await srv.udp_sender()
        for i in kept:
            tx.sendto(encode_packet(make_frame(model, i)))
        await srv.wait_for_frames(len(kept))
        await srv.wait_for_status(lambda f: f"in {len(kept)} " in f[0])
        summary = await srv.stop()
    assert summary.sequence_events == {"gap": 3}
    assert "  sequence events gap 3" in summary.text.splitlines()
    assert "frames missing (from the frame numbers) 36" in summary.text
    assert srv.server.stats.frames_missing == 36


async def _held_burst_device_latency_ms() -> tuple[float, float]:
    """Frame 0 on time, then frames 1..24 (200 ms of device time) held 250 ms by a bridge.

    Returns the summary's p50 and p99 of the latency against device time:
    frame i reached the server about 250 - 8.3 i ms late (median ~150 ms),
    which the receive -> send latency cannot see.
    """
    model = build_model()
    async with running_server(model) as srv:
        tx = await srv.udp_sender()
        tx.sendto(encode_packet(make_frame(model, 0)))  # on time: the device clock's offset
        await srv.wait_for_frames(1)
        await asyncio.sleep(0.25)  # the bridge holding frames, not a wait for an event
        for i in range(1, 25):
            tx.sendto(encode_packet(make_frame(model, i)))
        await srv.wait_for_frames(25)
        summary = await srv.stop()
    match = re.search(r"latency against device time .*: p50 ([\d.]+) ms, p99 ([\d.]+) ms",
                      summary.text)
    assert match, summary.text
    return float(match[1]), float(match[2])


@pytest.mark.asyncio
async def test_a_queue_in_front_of_the_server_shows_in_the_latency_against_device_time() -> None:
    _, p99_ms = await _held_burst_device_latency_ms()
    assert p99_ms >= 150.0  # frame 1 was held ~240 ms


@pytest.mark.asyncio
async def test_the_median_queueing_delay_is_not_reported_as_the_worst() -> None:
    p50_ms, p99_ms = await _held_burst_device_latency_ms()
    assert p50_ms < 200.0 and p50_ms < p99_ms


# ------------------------------------------------------------- allow-lists


def _ipv6_loopback() -> bool:
    if not socket.has_ipv6:
        return False
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
            s.bind(("::1", 0))
    except OSError:
        return False
    return True


@pytest.mark.asyncio
@pytest.mark.skipif(not _ipv6_loopback(), reason="this machine has no IPv6 loopback (::1)")
async def test_an_allowed_ipv4_sender_is_accepted_on_a_dual_stack_socket() -> None:
    model = build_model()
    async with running_server(model, sources=("udp://[::]:0",), allow_remote=True,
                              allow_sender=("127.0.0.1",)) as srv:
        source = srv.server.sources[0]
        assert isinstance(source, UdpSource)
        async with asyncio.timeout(WAIT_S):
            await source.bound.wait()
        assert source.address is not None
        port = source.address[1]
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as v6:
            v6.sendto(encode_packet(make_frame(model, 0)), ("::1", port))  # not allowed
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as v4:
            # Arrives as ::ffff:127.0.0.1 on the IPv6 socket.
            v4.sendto(encode_packet(make_frame(model, 1)), ("127.0.0.1", port))
        await srv.wait_for_frames(1)
        await srv.wait_for_status(lambda f: "rejected senders 1" in f)
        summary = await srv.stop()
    assert summary.frames_in == 1
    assert srv.server.stats.rejected_senders == 1


# ------------------------------------------------------- exclusive log files


def _header() -> LogHeader:
    return LogHeader(layout_name="test", rate_hz=120.0, source="test", framing="udp",
                     start_unix_ns=time.time_ns())


def _create_and_fill(path: Path, barrier: threading.Barrier | None, tag: bytes) -> str:
    """One racing creator: ``"won"`` (and 50 records written), or the error text."""
    if barrier is not None:
        barrier.wait()
    try:
        writer = LogWriter(path, _header())
    except LogFileError as exc:
        return str(exc)
    with writer:
        for i in range(50):
            writer.append(i, tag + b" %d" % i)
    return "won"


def test_of_200_threads_creating_one_log_exactly_one_wins(tmp_path: Path) -> None:
    path = tmp_path / "session.log"
    barrier = threading.Barrier(200)
    results: list[str] = [""] * 200

    def race(i: int) -> None:
        results[i] = _create_and_fill(path, barrier, b"thread %d" % i)

    threads = [threading.Thread(target=race, args=(i,)) for i in range(200)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    winners = [i for i, r in enumerate(results) if r == "won"]
    assert len(winners) == 1
    assert all("already exists" in r for r in results if r != "won"), set(results)
    log = read_log(path)
    assert [r.payload for r in log.records] == [b"thread %d %d" % (winners[0], i)
                                                for i in range(50)]
    assert not log.truncated and log.corrupt_records == 0
    assert os.listdir(tmp_path) == ["session.log"]  # no temporary file left behind


def _creator_process(path: str, barrier: threading.Barrier) -> None:
    result = _create_and_fill(Path(path), barrier, b"pid %d" % os.getpid())
    os._exit(0 if result == "won" else 3 if "already exists" in result else 4)


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(),
                    reason="needs fork to start 20 creators at once")
def test_of_20_processes_creating_one_log_exactly_one_wins(tmp_path: Path) -> None:
    path = tmp_path / "session.log"
    ctx = multiprocessing.get_context("fork")
    barrier = ctx.Barrier(20)
    procs = [ctx.Process(target=_creator_process, args=(str(path), barrier)) for _ in range(20)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(WAIT_S)
    codes = sorted(p.exitcode for p in procs)
    assert codes == [0] + [3] * 19  # one winner; every other: "already exists"
    winner = next(p.pid for p in procs if p.exitcode == 0)
    log = read_log(path)
    assert [r.payload for r in log.records] == [b"pid %d %d" % (winner, i) for i in range(50)]


# --------------------------------------------------------- disk full


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 128 KiB tmpfs: a disk that really fills (ENOSPC). Skips where mounting is refused."""
    folder = tmp_path / "small_disk"
    folder.mkdir()
    if not LINUX or shutil.which("mount") is None:
        pytest.skip("needs Linux mount(8) for a small tmpfs")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(folder)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def _replay_log(model: RegionModelFile, path: Path, frames: int) -> None:
    with LogWriter(path, _header()) as log:
        for i in range(frames):
            log.append(i * 8333, encode_packet(make_frame(model, i)))


@pytest.mark.asyncio
async def test_a_full_disk_stops_the_recording_never_the_stream(
        tmp_path: Path, small_tmpfs: Path) -> None:
    model = build_model()
    replay = tmp_path / "session.log"
    frames = 3000  # ~300 KB of records for a 128 KiB disk
    _replay_log(model, replay, frames)
    record = small_tmpfs / "recording.log"
    async with running_server(model, sources=(f"replay://{replay}?speed=0",),
                              record=str(record)) as srv:
        summary = await srv.wait_stopped()
        await srv.receivers[0].flush()
    assert len(srv.datagrams) == frames  # OSC kept flowing: every frame went out
    failed = srv.out.matching(lambda line: "RECORDING FAILED" in line)
    assert len(failed) == 1 and "No space left on device" in failed[0], failed
    assert srv.out.matching(lambda line: "recording resumed" in line) == []  # still full
    recorder = srv.server.recorder
    assert recorder is not None
    assert recorder.lost > 0 and recorder.records + recorder.lost == frames
    assert f"dropped {recorder.lost}" in summary.text
    assert f"{recorder.lost} payload(s) NOT recorded" in summary.text
    assert summary.recording_failed is True
    log = read_log(record)  # what did fit is intact; the record cut short is reported
    assert len(log.records) == recorder.records and log.corrupt_records == 0


def test_serve_says_by_its_exit_code_that_the_recording_is_incomplete(
        tmp_path: Path, small_tmpfs: Path, model_file: Path) -> None:
    _replay_log(build_model(), tmp_path / "session.log", 3000)
    done = subprocess.run(
        [*FACESTREAM, "serve", "--model", str(model_file), "--source",
         f"replay://{tmp_path / 'session.log'}?speed=0", "--record",
         str(small_tmpfs / "recording.log"), "--status-interval", "0"],
        capture_output=True, text=True, timeout=60)
    assert done.returncode == 3, done.stderr  # the stream ran; its recording is incomplete
    assert done.stderr.count("RECORDING FAILED") == 1


def test_a_disk_that_fills_and_frees_loses_only_the_payloads_between(small_tmpfs: Path) -> None:
    messages: list[str] = []
    path = small_tmpfs / "recording.log"
    recorder = RecorderSink(open_recording(path, _header()), str(path),
                            on_message=messages.append)
    filler = small_tmpfs / "filler"
    filler.write_bytes(b"\0" * (100 * 1024))
    payloads = [b"payload %05d " % i + b"x" * 80 for i in range(1300)]
    for i, p in enumerate(payloads[:1000]):
        recorder.record(i, p)
    before = recorder.records
    assert recorder.failing and before + recorder.lost == 1000 and recorder.lost > 0
    filler.unlink()  # the operator frees space
    for i, p in enumerate(payloads[1000:], start=1000):
        recorder.record(i, p)
    recorder.close()
    assert [m.split(":")[0] for m in messages] == ["RECORDING FAILED", "recording resumed"]
    assert f"{recorder.lost} received payload(s) are missing" in messages[1]
    assert recorder.records == before + 300
    log = read_log(path)
    # Every append that succeeded is in the log, before and after the full disk.
    assert [r.payload for r in log.records] == payloads[:before] + payloads[1000:]


def test_a_recording_failure_is_said_once_when_it_starts_and_once_when_it_clears() -> None:
    messages: list[str] = []
    writer = DiskFullFor(start=100, stop=160)
    recorder = RecorderSink(writer, "trial.log", on_message=messages.append)
    for i in range(300):
        recorder.record(i, b"%d" % i)
    assert len(messages) == 2
    assert messages[0].startswith("RECORDING FAILED: trial.log: OSError: [Errno 28]")
    assert messages[1] == ("recording resumed: trial.log; 60 received payload(s) "
                           "are missing from the log")
    assert (recorder.records, recorder.lost) == (240, 60)
    status = recorder.status()
    assert status.dropped == 60 and "60 payload(s) NOT recorded" in status.note
    assert recorder.failed


# ----------------------------------------------------------------------- LSL

_LSL_PROBE = textwrap.dedent("""
    import json, os, sys
    try:
        from facestream.service.lsl_output import LslSink
        sink = LslSink([f"M{i}_{c}" for i in range(3) for c in "xyz"], 120.0)
    except Exception as exc:
        print(json.dumps({"unusable": f"{type(exc).__name__}: {exc}"}))
        sys.exit(0)
    print(json.dumps({"note": sink.config_note}), flush=True)
    sys.stdin.read()  # hold the outlet open until the test has looked
""")


@pytest.mark.skipif(not LINUX, reason="reads the process's sockets from /proc (Linux)")
def test_the_lsl_outlet_answers_discovery_on_this_machine_only() -> None:
    env = {k: v for k, v in os.environ.items() if k != "LSLAPICFG"}
    proc = subprocess.Popen([sys.executable, "-c", _LSL_PROBE], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        hello = json.loads(proc.stdout.readline())
        if "unusable" in hello:
            pytest.skip(f"pylsl/liblsl unusable: {hello['unusable']}")
        assert hello["note"].startswith("local-only LSL config")
        sockets = process_sockets(proc.pid)  # liblsl binds while the outlet is made
        proc.stdin.close()
        proc.wait(WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    discovery = [s for s in sockets if s[2] == 16571]
    assert discovery and all(s[:2] == ("udp", "127.0.0.1") for s in discovery), sockets
    assert [s for s in sockets if s[0].endswith("6")] == [], sockets  # no IPv6 at all
    # Documented limitation (docs/service.md): liblsl 1.18 binds its data
    # ports on every interface whatever the configuration; discovery is not among them.
    anywhere = {(s[0], s[2]) for s in sockets if s[1] == "0.0.0.0"}
    assert all(16572 <= port < 16572 + 32 for _, port in anywhere), sockets

