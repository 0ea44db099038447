"""The subprocess harness of the fault tests and of ``benchmarks/fault_figures.py``.

:class:`ServeProcess` runs ``facestream serve --source udp://127.0.0.1:0`` as a
subprocess whose stdout and stderr are one pipe, either full before the
server starts (the operator's terminal or log reader stalled) or read by a
thread; its OSC output goes to a :class:`FrameReceiver`, a thread that stamps
each datagram with CLOCK_MONOTONIC. :func:`send_paced` sends packets at a
given rate from another process and returns the send times on the same
clock, so arrival minus send is each frame's delay through the server.
:func:`process_sockets` reads which addresses a process has bound from /proc
(Linux); a stalled server cannot say which port it got.

The tests (``test_service_faults.py``) run it for seconds; the benchmark runs
the same code for 30 s and at 100,000 packets/s. Two in-process doubles sit
here too: :class:`BatchRecorder` (a source's packet handler) and
:class:`DiskFullFor` (a recorder's writer whose disk fills, then frees).
"""

from __future__ import annotations

import array
import asyncio
import contextlib
import errno
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from facestream.calibration.model_file import RegionModelFile
from facestream.protocol.marker_packet import encode_packet
from service_helpers import WAIT_S, make_frame

__all__ = [
    "FACESTREAM",
    "BatchRecorder",
    "DiskFullFor",
    "FrameReceiver",
    "ServeProcess",
    "alternating_packets",
    "frame_number_of",
    "full_pipe",
    "process_sockets",
    "send_paced",
]

FACESTREAM = (sys.executable, "-m", "facestream.service")
clock_ns = time.monotonic_ns  # CLOCK_MONOTONIC: comparable between processes on Linux


def alternating_packets(model: RegionModelFile, first: int, count: int) -> list[bytes]:
    """Frames ``first..first+count-1``, each leaving out another selected marker.

    A device that omits an occluded marker (instead of sending NaN) changes
    its marker set every frame: the server's "WRONG MODEL OR MISSING
    MARKERS?" message would fire on every one of these frames.
    """
    ids = model.selected_ids
    return [encode_packet(make_frame(model, i, drop_ids=(ids[i % len(ids)],)))
            for i in range(first, first + count)]


def frame_number_of(datagram: bytes) -> int:
    """The frame number of an OSC frame datagram (``/face/frame ,ii``), -1 for any other."""
    at = datagram.find(b"/face/frame\x00")
    if at < 0 or datagram[at + 12:at + 16] != b",ii\x00":
        return -1
    return int.from_bytes(datagram[at + 16:at + 20], "big")


_PACED_SENDER = textwrap.dedent("""
    import array, socket, struct, sys, time
    path, host, port, rate_hz, out = sys.argv[1:]
    data = open(path, "rb").read()
    packets, at = [], 0
    while at < len(data):
        (n,) = struct.unpack_from("<H", data, at)
        packets.append(data[at + 2:at + 2 + n])
        at += 2 + n
    rate_hz = float(rate_hz)
    group = max(1, int(rate_hz / 1000))  # packets per tick: at most 1000 ticks a second
    tick_ns = group * 1e9 / rate_hz
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect((host, int(port)))
    sent = array.array("q")
    clock = time.monotonic_ns
    t0 = clock()
    for g in range(0, len(packets), group):
        due = t0 + int(g // group * tick_ns)
        ahead = due - clock()
        if ahead > 500_000:
            time.sleep((ahead - 300_000) * 1e-9)
        while clock() < due:
            pass
        for p in packets[g:g + group]:
            sock.send(p)
            sent.append(clock())
    open(out, "wb").write(sent.tobytes())
""")


def send_paced(packets: Sequence[bytes], port: int, rate_hz: float, workdir: Path) -> list[int]:
    """Send ``packets`` to 127.0.0.1:``port`` from another process at ``rate_hz``.

    Returns the CLOCK_MONOTONIC time (ns) at which each one was handed to the kernel.
    """
    path, out = workdir / "packets.bin", workdir / "sent_ns.bin"
    path.write_bytes(b"".join(struct.pack("<H", len(p)) + p for p in packets))
    subprocess.run([sys.executable, "-c", _PACED_SENDER, str(path), "127.0.0.1", str(port),
                    str(rate_hz), str(out)], check=True, timeout=len(packets) / rate_hz + 30)
    sent = array.array("q")
    sent.frombytes(out.read_bytes())
    return sent.tolist()


class FrameReceiver:
    """A thread on 127.0.0.1:0 that stamps each OSC datagram with CLOCK_MONOTONIC.

    Keeps ``(arrival_ns, frame_number)`` pairs only, so that it can count
    hundreds of thousands of datagrams.
    """

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port: int = self.sock.getsockname()[1]
        self.arrival_ns = array.array("q")
        self.frames = array.array("q")
        self._new = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="frame-receiver", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            t = clock_ns()
            with self._new:
                self.arrival_ns.append(t)
                self.frames.append(frame_number_of(data))
                self._new.notify_all()

    def wait_until(self, done: Callable[[FrameReceiver], bool], timeout_s: float = WAIT_S) -> bool:
        with self._new:
            return self._new.wait_for(lambda: done(self), timeout_s)

    def arrivals(self) -> dict[int, int]:
        """Frame number -> arrival time (ns) of its first datagram."""
        with self._new:
            pairs = list(zip(self.frames, self.arrival_ns, strict=True))
        out: dict[int, int] = {}
        for frame, t in pairs:
            out.setdefault(frame, t)
        return out

    def close(self) -> None:
        self._stop = True
        self._thread.join(5)
        self.sock.close()


def process_sockets(pid: int) -> list[tuple[str, str, int, str]]:
    """``(protocol, local address, local port, state)`` of every inet socket ``pid`` holds.

    Read from /proc/PID/fd (socket inodes) and /proc/PID/net/{tcp,udp,tcp6,udp6}.
    State is the kernel's hex code: ``07`` an unconnected UDP socket, ``0A`` listening TCP.
    """
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for proto in ("tcp", "udp", "tcp6", "udp6"):
        with open(f"/proc/{pid}/net/{proto}") as table:
            next(table)
            for row in table:
                fields = row.split()
                if fields[9] in inodes:
                    address, port = fields[1].split(":")
                    found.append((proto, _proc_address(address), int(port, 16), fields[3]))
    return found


def _proc_address(hex_text: str) -> str:
    raw = bytes.fromhex(hex_text)
    # /proc prints each 32-bit word in host order.
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    family = socket.AF_INET if len(raw) == 4 else socket.AF_INET6
    return socket.inet_ntop(family, words if sys.byteorder == "little" else raw)


def full_pipe() -> tuple[int, int]:
    """A pipe ``(read_fd, write_fd)`` whose buffer is already full; the write end blocks."""
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    for size in (4096, 1):  # whole pages, then the last bytes of the last one
        with contextlib.suppress(BlockingIOError):
            while True:
                os.write(write_fd, b"\0" * size)
    os.set_blocking(write_fd, True)
    return read_fd, write_fd


class ServeProcess:
    """``facestream serve --source udp://127.0.0.1:0`` in a subprocess, its output to a pipe.

    With ``stalled`` the pipe is full before the server starts and nobody
    reads it until :meth:`drain`; otherwise a thread reads it from the start.
    OSC goes to a :class:`FrameReceiver`. The source port is read from /proc
    (the "listening" line may be stuck in the pipe).
    """

    def __init__(self, model_path: Path, *, stalled: bool, status_interval: float = 0.05,
                 source: str = "udp://127.0.0.1:0") -> None:
        self.receiver = FrameReceiver()
        self.read_fd, write_fd = full_pipe() if stalled else os.pipe()
        self.output = bytearray()
        self._drainer: threading.Thread | None = None
        self.proc = subprocess.Popen(
            [*FACESTREAM, "serve", "--model", str(model_path), "--source", source,
             "--osc", f"127.0.0.1:{self.receiver.port}", "--status-interval",
             str(status_interval)],
            stdout=write_fd, stderr=write_fd, stdin=subprocess.DEVNULL,
        )
        os.close(write_fd)
        if not stalled:
            self.drain()
        self._port = 0

    @property
    def port(self) -> int:
        """The source's UDP port, read from /proc once the server has bound it."""
        deadline = time.monotonic() + WAIT_S
        while not self._port and time.monotonic() < deadline and self.proc.poll() is None:
            for proto, address, port, state in process_sockets(self.proc.pid):
                if proto == "udp" and address == "127.0.0.1" and state == "07":
                    self._port = port  # unconnected: the source, not an OSC endpoint
            time.sleep(0.02)
        if not self._port:
            raise AssertionError(f"serve did not bind its source (rc {self.proc.poll()})")
        return self._port

    def start_stream(self, packets: Sequence[bytes]) -> None:
        """Send ``packets`` one by one until the first comes back as OSC (the server is up)."""
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for p in packets:
                tx.sendto(p, ("127.0.0.1", self.port))
                if self.receiver.wait_until(lambda r: len(r.frames) > 0, 0.2):
                    return
        finally:
            tx.close()
        raise AssertionError("no OSC datagram came back from the server")

    def drain(self) -> None:
        """Start reading the pipe (the stall ends); what is read collects in ``output``."""

        def read() -> None:
            while chunk := os.read(self.read_fd, 65536):
                self.output += chunk

        self._drainer = threading.Thread(target=read, name="pipe-drainer", daemon=True)
        self._drainer.start()

    def text(self) -> str:
        return self.output.replace(b"\0", b"").decode(errors="replace")

    def interrupt(self, timeout_s: float = 5.0) -> tuple[int | None, float]:
        """SIGINT; ``(exit code or None if still running, seconds it took)``."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None, time.monotonic() - t0
        return self.proc.returncode, time.monotonic() - t0

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        if self._drainer is not None:
            self._drainer.join(5)  # it reads to the end now that the writer is gone
        os.close(self.read_fd)
        self.receiver.close()


# ------------------------------------------------------ in-process doubles


class BatchRecorder:
    """A PacketHandler that keeps the datagrams and wakes a waiter on each batch."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []
        self.batch_sizes: list[int] = []
        self.event = asyncio.Event()

    def on_batch(self, kind: str, payloads: Sequence[bytes], receive_ns: object,
                 source: str) -> None:
        self.payloads.extend(payloads)
        self.batch_sizes.append(len(payloads))
        self.event.set()

    def on_data(self, kind: str, payload: bytes, receive_ns: int, source: str) -> None:
        self.on_batch(kind, (payload,), receive_ns, source)

    def warm(self) -> None:
        pass

    def on_source_state(self, source: str, state: str) -> None:
        pass

    async def until(self, done: Callable[[], bool]) -> None:
        async with asyncio.timeout(WAIT_S):
            while not done():
                self.event.clear()
                await self.event.wait()


class DiskFullFor:
    """A RecordWriter that raises ENOSPC for appends ``start..stop-1``, then recovers."""

    def __init__(self, start: int, stop: int) -> None:
        self.start, self.stop = start, stop
        self.calls = 0
        self.payloads: list[bytes] = []

    def append(self, receive_time_us: int, payload: bytes) -> None:
        self.calls += 1
        if self.start < self.calls <= self.stop:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.payloads.append(payload)

    def flush(self) -> None:
        pass

    def sync(self) -> None:
        pass

    def close(self) -> None:
        pass
