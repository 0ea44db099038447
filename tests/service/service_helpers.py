"""Shared helpers for the service tests: small region models built in-test, frames, receivers.

Kept out of ``conftest.py`` under a name unique in the whole test tree: test
modules import these with ``from service_helpers import ...``. A plain
``from conftest import ...`` resolved to whichever ``conftest`` module pytest
imported first (``tests/renderer/conftest.py`` when the whole suite runs),
which broke collection.

The model uses the default 57-marker layout with k = 4 selected lip markers
and three forehead markers as head references. Its coefficients are random
(seeded) with ``C[:, S] = I``, so the expected output of the server is simply
``rest + Cᵀ·disp_selected``: the tests compute it independently with
``RegionModelFile.reconstruct``.

:func:`running_server` is the one way the tests run a :class:`StreamServer`
in-process: local OSC receivers, the server task, its status stream, and a
clean stop. Tests wait on events (a datagram, a line on the status stream)
with generous timeouts; they never sleep and hope.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import os
import re
import shutil
import socket
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import MeshData, RegionModelFile
from facestream.protocol.frames import MarkerFrame

if TYPE_CHECKING:  # imported when used: a broken server must not stop every test's collection
    from facestream.service.server import ServeSummary, StreamServer

__all__ = [
    "HEAD_IDS",
    "SELECTED_IDS",
    "WAIT_S",
    "LineRecorder",
    "OscCollector",
    "RunningServer",
    "build_model",
    "disp_at",
    "expected_positions",
    "make_frame",
    "osc_messages",
    "running_server",
    "start_collector",
    "status_fields",
    "write_log",
]

SELECTED_IDS = (40, 36, 34, 38)  # LIP_LCN, LIP_UC, LIP_LC, LIP_RC
HEAD_IDS = (1, 2, 3)  # FH_R, FH_C, FH_L
# How long any wait in these tests may take before it fails. Generous: the
# machine has two noisy cores, and a wait ends as soon as its event happens.
WAIT_S = 10.0


def build_model(*, mesh_vertices: int = 0, seed: int = 1, selected=SELECTED_IDS,
                head=HEAD_IDS) -> RegionModelFile:
    layout = default_layout()
    n = layout.n_markers
    k = len(selected)
    rng = np.random.default_rng(seed)
    coeff = rng.normal(0.0, 0.3, size=(k, n))
    cols = [layout.index_of_id(i) for i in selected]
    coeff[:, cols] = np.eye(k)
    mesh = None
    if mesh_vertices:
        v = mesh_vertices
        verts = rng.normal(0.0, 50.0, size=(v, 3))
        faces = np.array([[i, i + 1, i + 2] for i in range(0, v - 2, 3)], dtype=np.int32)
        weights = rng.uniform(0.0, 1.0, size=(v, k)) / k
        mesh = MeshData(verts, faces, weights, np.arange(n, dtype=np.int64) % v, "test", 0.0)
    return RegionModelFile(
        layout=layout,
        rest_positions_mm=np.array(layout.rest_positions_mm, dtype=np.float64),
        selected_ids=tuple(selected),
        coefficients=coeff,
        head_marker_ids=tuple(head),
        rate_hz=120.0,
        method="test",
        mesh=mesh,
    )


def disp_at(frame_index: int, k: int) -> np.ndarray:
    """A known displacement (k, 3) in mm for frame ``frame_index``."""
    t = frame_index / 120.0
    j = np.arange(k)[:, None]
    c = np.arange(3)[None, :]
    return 3.0 * np.sin(2 * np.pi * (1.5 + 0.3 * j) * t + c) + 0.5 * j


def make_frame(model: RegionModelFile, i: int, *, occlude: int | None = None,
               extra_ids: tuple[int, ...] = (), drop_ids: tuple[int, ...] = ()) -> MarkerFrame:
    layout = model.layout
    ids = [m for m in model.selected_ids if m not in drop_ids]
    disp = disp_at(i, len(model.selected_ids))
    pos = []
    for j, mid in enumerate(model.selected_ids):
        if mid in drop_ids:
            continue
        p = model.rest_positions_mm[layout.index_of_id(mid)] + disp[j]
        if occlude is not None and j == occlude:
            p = np.full(3, np.nan)
        pos.append(tuple(float(x) for x in p))
    for mid in extra_ids:
        ids.append(mid)
        pos.append(tuple(float(x) for x in model.rest_positions_mm[layout.index_of_id(mid)]))
    return MarkerFrame(i, i * 8333, tuple(ids), tuple(pos))


def expected_positions(model: RegionModelFile, i: int) -> np.ndarray:
    disp = disp_at(i, len(model.selected_ids))
    return model.rest_positions_mm + model.reconstruct(disp)


def write_log(path: Path, model: RegionModelFile, frames: Sequence[MarkerFrame], *,
              framing: str = "udp", period_us: int = 8333) -> None:
    """Write ``frames`` as a replay log: one record every ``period_us``, in ``framing``'s packets.

    The records' times start at 0; each packet keeps its frame's own number
    and device time (the replay paces by the records, the server reads the
    device times).
    """
    from facestream.protocol.marker_packet import encode_packet, encode_serial
    from facestream.protocol.replay_log import LogHeader
    from facestream.service.logfile import LogWriter

    header = LogHeader(layout_name=model.layout.name, rate_hz=120.0, source="test",
                       framing=framing, start_unix_ns=1_700_000_000_000_000_000)
    with LogWriter(path, header) as log:
        for i, f in enumerate(frames):
            payload = encode_packet(f) if framing == "udp" else encode_serial(f)
            log.append(i * period_us, payload)


class OscCollector(asyncio.DatagramProtocol):
    """A local OSC receiver on 127.0.0.1:0 that keeps every datagram."""

    _FENCE = b"/facestream-test/fence\x00\x00,\x00\x00\x00"

    def __init__(self) -> None:
        self.datagrams: list[bytes] = []
        self.event = asyncio.Event()
        self.transport: asyncio.DatagramTransport | None = None
        self._fences = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if data == self._FENCE:
            self._fences += 1
        else:
            self.datagrams.append(data)
        self.event.set()

    async def _until(self, done: Callable[[], bool], timeout: float) -> None:
        async def _wait() -> None:
            while not done():
                self.event.clear()
                await self.event.wait()

        await asyncio.wait_for(_wait(), timeout)

    async def wait_for(self, n: int, timeout: float = WAIT_S) -> None:
        """Return once ``n`` datagrams have arrived."""
        await self._until(lambda: len(self.datagrams) >= n, timeout)

    async def flush(self, timeout: float = WAIT_S) -> None:
        """Return once every datagram already in the socket's queue is in ``datagrams``.

        Sends a fence datagram to itself and waits for it: a loopback UDP socket
        queues datagrams in the order they were sent, so whatever a sender had
        handed to the kernel before the fence is read first. The fence itself is
        not kept.
        """
        assert self.transport is not None
        target = self._fences + 1
        self.transport.sendto(self._FENCE, self.transport.get_extra_info("sockname"))
        await self._until(lambda: self._fences >= target, timeout)


async def start_collector(port: int = 0):
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # A receiver in the test's own loop only reads between the server's batches.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", port))
    transport, proto = await loop.create_datagram_endpoint(OscCollector, sock=sock)
    return transport, proto, transport.get_extra_info("sockname")[1]


# ------------------------------------------------------------- a running server

_STATUS_PREFIX = "[serve "
_LISTENING = re.compile(r"^facestream serve: (?:udp|osc) (\S+):(\d+): listening$")


def status_fields(line: str) -> list[str]:
    """The ``" | "``-separated fields of a status line; ``[]`` for any other line.

    Match a field exactly (``"rejected senders 5" in status_fields(line)``) so
    that ``5`` does not also match ``50``.
    """
    return line.split(" | ") if line.startswith(_STATUS_PREFIX) else []


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


class LineRecorder(io.StringIO):
    """A text stream that keeps each complete line and wakes the coroutines waiting for one.

    Give it to ``StreamServer(config, model, out=...)``: the server writes its
    messages, status lines and summary here. ``getvalue()`` still returns
    everything written.
    """

    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []
        self._partial = ""
        # (predicate, lines still needed, lines found, future) of each waiter
        self._waiters: list[tuple[Callable[[str], bool], int, list[str], asyncio.Future[None]]] = []

    def write(self, text: str) -> int:
        written = super().write(text)
        *complete, self._partial = (self._partial + text).split("\n")
        for line in complete:
            self.lines.append(line)
            for predicate, count, found, future in self._waiters:
                if len(found) < count and predicate(line):
                    found.append(line)
                    if len(found) == count:
                        # Thread-safe, should a writer thread ever be the one writing.
                        future.get_loop().call_soon_threadsafe(_resolve, future)
        return written

    def matching(self, predicate: Callable[[str], bool]) -> list[str]:
        """Every complete line so far for which ``predicate`` is true."""
        return [line for line in self.lines if predicate(line)]

    async def wait_for_line(
        self, predicate: Callable[[str], bool], *, count: int = 1, timeout: float = WAIT_S
    ) -> list[str]:
        """Return the matching lines once ``count`` of them have been written (earlier ones count).

        Raises
        ------
        AssertionError
            Not that many within ``timeout`` seconds; the message shows the last lines.
        """
        found = self.matching(predicate)
        if len(found) >= count:
            return found
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        entry = (predicate, count, found, future)
        self._waiters.append(entry)
        try:
            await asyncio.wait_for(future, timeout)
        except TimeoutError:
            tail = "\n".join(self.lines[-15:])
            raise AssertionError(
                f"{len(found)} of {count} awaited line(s) within {timeout} s; last lines:\n{tail}"
            ) from None
        finally:
            self._waiters.remove(entry)
        return found


class RunningServer:
    """A :class:`StreamServer` running on the test's loop; made by :func:`running_server`.

    Attributes
    ----------
    server : StreamServer
    out : LineRecorder
        The server's ``out`` stream.
    receivers : list of OscCollector
        The local OSC receivers the server sends to, in ``--osc`` order.
    osc_ports : list of int
        Their UDP ports.
    """

    def __init__(self, server: StreamServer, out: LineRecorder, receivers: list[OscCollector],
                 osc_ports: list[int]) -> None:
        self.server = server
        self.out = out
        self.receivers = receivers
        self.osc_ports = osc_ports
        self._task = asyncio.create_task(server.run(install_signals=False))
        self._awaited = False  # stop() or wait_stopped() has taken the task's outcome
        self._senders: list[asyncio.DatagramTransport] = []

    @property
    def datagrams(self) -> list[bytes]:
        """What the first receiver got."""
        return self.receivers[0].datagrams

    async def _unless_server_fails(self, waiting: Any) -> Any:
        # A server that dies while a test waits fails the test at once, with its error.
        waiter = asyncio.ensure_future(waiting)
        await asyncio.wait({waiter, self._task}, return_when=asyncio.FIRST_COMPLETED)
        if not waiter.done() and not self._task.cancelled() and self._task.exception():
            waiter.cancel()
            raise AssertionError("the server failed while the test waited") from (
                self._task.exception()
            )
        return await waiter

    async def wait_for_frames(self, n: int, *, receiver: int = 0,
                              timeout: float = WAIT_S) -> list[bytes]:
        """Return a receiver's datagrams once it has ``n``."""
        collector = self.receivers[receiver]
        await self._unless_server_fails(collector.wait_for(n, timeout))
        return collector.datagrams

    async def wait_for_line(self, predicate: Callable[[str], bool], *, count: int = 1,
                            timeout: float = WAIT_S) -> list[str]:
        """Lines of ``out`` for which ``predicate`` is true, once there are ``count`` of them."""
        found: list[str] = await self._unless_server_fails(
            self.out.wait_for_line(predicate, count=count, timeout=timeout)
        )
        return found

    async def wait_for_status(self, predicate: Callable[[list[str]], bool], *,
                              timeout: float = WAIT_S) -> str:
        """The first status line whose :func:`status_fields` satisfy ``predicate``."""
        lines = await self.wait_for_line(
            lambda line: bool(status_fields(line)) and predicate(status_fields(line)),
            timeout=timeout,
        )
        return lines[0]

    async def udp_sender(self, *, source: int = 0) -> asyncio.DatagramTransport:
        """A datagram endpoint connected to a UDP/OSC source once it listens (closed on exit)."""
        lines = await self.wait_for_line(lambda line: bool(_LISTENING.match(line)),
                                         count=source + 1)
        match = _LISTENING.match(lines[source])
        assert match is not None
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=(match[1], int(match[2]))
        )
        self._senders.append(transport)
        return transport

    async def stop(self, reason: str = "test done", *, timeout: float = WAIT_S) -> ServeSummary:
        """Ask the server to stop; return its summary (or raise the error it ended with)."""
        self.server.request_stop(reason)
        return await self.wait_stopped(timeout=timeout)

    async def wait_stopped(self, *, timeout: float = WAIT_S) -> ServeSummary:
        """The summary of a server that stops by itself (end of replay), or its error."""
        self._awaited = True
        summary: ServeSummary = await asyncio.wait_for(asyncio.shield(self._task), timeout)
        return summary

    async def _close(self, *, quiet: bool) -> None:
        for sender in self._senders:
            sender.close()
        if self._awaited and self._task.done():
            return
        try:
            await self.stop()
        except Exception:
            if not quiet:
                raise
        finally:
            if not self._task.done():  # did not stop in time: do not leak the task
                self._task.cancel()
                with contextlib.suppress(BaseException):
                    await self._task


@contextlib.asynccontextmanager
async def running_server(
    model: Any,
    *,
    sources: Sequence[str] = ("udp://127.0.0.1:0",),
    receivers: int = 1,
    **config_overrides: Any,
) -> AsyncIterator[RunningServer]:
    """Run ``StreamServer(ServeConfig(...), model)`` on the test's loop for the ``async with`` body.

    Parameters
    ----------
    model : RegionModelFile
    sources : sequence of str
        Source URLs (``--source``).
    receivers : int
        Local OSC receivers to start; the server sends to them first, then to
        any ``osc=`` given in ``config_overrides``.
    **config_overrides
        Other :class:`ServeConfig` fields. ``status_interval`` defaults to 0.1 s
        so that status lines come soon.

    On exit the server is stopped (unless the body already stopped it) and the
    receivers and senders are closed. An error the server ended with is raised,
    unless the body itself is raising.
    """
    from facestream.service.config import ServeConfig
    from facestream.service.server import StreamServer

    transports: list[asyncio.DatagramTransport] = []
    try:
        collectors: list[OscCollector] = []
        ports: list[int] = []
        for _ in range(receivers):
            transport, collector, port = await start_collector()
            transports.append(transport)
            collectors.append(collector)
            ports.append(port)
        osc = (*(f"127.0.0.1:{p}" for p in ports), *config_overrides.pop("osc", ()))
        config = ServeConfig(
            model="in-memory",
            source=tuple(sources),
            osc=osc,
            status_interval=config_overrides.pop("status_interval", 0.1),
            **config_overrides,
        ).validate()
        out = LineRecorder()
        handle = RunningServer(StreamServer(config, model, out=out), out, collectors, ports)
        try:
            yield handle
        except BaseException:
            await handle._close(quiet=True)
            raise
        await handle._close(quiet=False)
    finally:
        for transport in transports:
            transport.close()


def osc_messages(datagram: bytes) -> dict[str, list]:
    """Address -> arguments of every message in a datagram (bundle or bare), via python-osc."""
    from pythonosc.osc_bundle import OscBundle
    from pythonosc.osc_message import OscMessage

    out: dict[str, list] = {}

    def walk(dg: bytes) -> None:
        if OscBundle.dgram_is_bundle(dg):
            b = OscBundle(dg)
            for item in b:
                if isinstance(item, OscBundle):
                    walk(item.dgram)
                else:
                    out[item.address] = list(item.params)
        else:
            m = OscMessage(dg)
            out[m.address] = list(m.params)

    walk(datagram)
    return out


@contextlib.contextmanager
def local_lsl_config() -> Iterator[None]:
    """liblsl kept on this machine inside the block (``LSLAPICFG``), its file removed after.

    For a test that makes its own outlets or inlets, or starts a recorder
    that inherits the variable; the server's sink shares a config set here
    (:func:`use_local_lsl_config` counts its users).
    """
    from facestream.service.lsl_config import release_local_lsl_config, use_local_lsl_config

    _note, path = use_local_lsl_config()
    try:
        yield
    finally:
        release_local_lsl_config(path)


_SYNTH_SENTENCE: list[Path] = []


def _remove_in_process(folder: Path, pid: int) -> None:
    """Remove ``folder`` at exit, in the process that made it (not in a forked child)."""
    if os.getpid() == pid:
        shutil.rmtree(folder, ignore_errors=True)


def synthetic_sentence_b() -> Path:
    """One sentence (s01.c3d) of the synthetic talker's session b, written once per run.

    Built here, not read from data/synth: the test command's set-up
    (``setup.sh --no-data``) does not generate the default data. Its folder
    is removed when the process exits (the emulate tests' child processes
    read it while the tests run).
    """
    if not _SYNTH_SENTENCE:
        import atexit
        import tempfile

        from facestream.calibration.synth import write_sessions

        out = Path(tempfile.mkdtemp(prefix="facestream-synth-"))
        atexit.register(_remove_in_process, out, os.getpid())
        _SYNTH_SENTENCE.append(write_sessions(out, n_sentences=1, sessions=("b",))["b"][0])
    return _SYNTH_SENTENCE[0]
