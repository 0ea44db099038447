"""Where packets come from: serial devices, UDP, OSC bridges, replay logs.

A source only moves bytes. It stamps each chunk or datagram with
``time.perf_counter_ns()`` the moment its transport hands it over and passes
``(kind, payload, receive_ns)`` to a :class:`PacketHandler` (the server's
ingest), which records it, decodes it with :mod:`protocol` and runs the
pipeline. ``kind`` selects the framing: ``"serial"`` (COBS stream, chunks of
any size), ``"udp"`` (one packet per datagram) or ``"osc"`` (one OSC input
datagram). A replay log remembers the kind of the source it was recorded
from, so replay runs exactly the decoder that live input ran.

Serial. The port is opened with ``serial.serial_for_url`` in the default
executor (opening a real port can block for a long time), and the open port is
wrapped in ``serial_asyncio_fast.SerialTransport``. Ports without a file
descriptor (pyserial's ``loop://``) are read by a small polling reader of our
own (:class:`_PolledPortReader`).
When the device disappears (the transport reports ``connection_lost`` with a
``SerialException``, or the open fails) the source waits with capped
exponential backoff (0.1 s doubling up to ``reconnect_max_s``) and tries
again, forever; the outage is visible in the status line and counted.

UDP and OSC. A datagram endpoint bound to 127.0.0.1 unless the operator asks
for another interface *and* passes ``allow_remote`` (a lab network is not a
place to open a port by accident). An optional allow-list of sender IP
addresses drops (and counts) everything else.

Replay (:mod:`facestream.service.replay_source`) plays a recorded log as a
source.

URLs (:func:`parse_source_url`)::

    serial:///dev/ttyUSB0?baud=921600   serial://COM3?baud=115200
    loop://   socket://127.0.0.1:7000   (raw pyserial URLs, for tests)
    udp://127.0.0.1:9100   osc://127.0.0.1:9101   (host defaults to 127.0.0.1)
    replay://replay_logs/b.log?speed=1.0   (speed=0: as fast as possible)
    qtm://127.0.0.1:22223?frequency=60   (Qualisys QTM, see facestream.service.qtm_source)
    natnet://127.0.0.1?mode=unicast   (OptiTrack Motive, see facestream.service.natnet_source)
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import socket
import struct
import sys
import time
import urllib.parse
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import serial
import serial_asyncio_fast
from facestream.service.config import ConfigError, SourceError, check_option, parse_host_port
from facestream.service.status import ServerStats

__all__ = [
    "PacketHandler",
    "SerialSource",
    "SourceSpec",
    "UdpSource",
    "parse_source_url",
]

_SERIAL_RAW_SCHEMES = ("loop", "socket", "rfc2217", "spy", "alt", "hwgrep")


class PacketHandler(Protocol):
    """What sources feed (:class:`facestream.service.ingest.Ingest`)."""

    def on_data(self, kind: str, payload: bytes, receive_ns: int, source: str) -> None: ...

    def on_batch(
        self, kind: str, payloads: Sequence[bytes], receive_ns: int | Sequence[int], source: str
    ) -> None: ...

    def warm(self) -> None: ...

    def on_source_state(self, source: str, state: str) -> None: ...


@dataclass(frozen=True)
class SourceSpec:
    """A parsed ``--source`` URL.

    Parameters
    ----------
    kind : str
        ``serial``, ``udp``, ``osc`` or ``replay``.
    target : str
        Serial: the pyserial URL or device path. Replay: the log path.
        UDP/OSC: the host.
    port : int
        UDP/OSC port (0 = any free port); 0 otherwise.
    baud : int
        Serial baud rate.
    speed : float
        Replay speed factor (0 = as fast as possible).
    text : str
        The URL as given.
    """

    kind: str
    target: str
    port: int = 0
    baud: int = 921600
    speed: float = 1.0
    text: str = ""


def parse_source_url(text: str) -> SourceSpec:
    """Parse a source URL (see the module docstring).

    Raises
    ------
    ConfigError
        Unknown scheme, missing path or port, or a bad query value.
    """
    scheme, sep, rest = text.partition("://")
    if not sep:
        raise ConfigError(
            f"source {text!r} is not a URL; use serial://DEVICE, udp://HOST:PORT, "
            "osc://HOST:PORT or replay://PATH"
        )
    scheme = scheme.lower()
    body, _, query_text = rest.partition("?")
    query = dict(urllib.parse.parse_qsl(query_text, keep_blank_values=True))
    if scheme in _SERIAL_RAW_SCHEMES:
        return SourceSpec("serial", text, baud=_int_query(text, query, "baud", 921600), text=text)
    if scheme == "serial":
        if not body:
            raise ConfigError(f"source {text!r}: no device (serial:///dev/ttyUSB0?baud=921600)")
        target = body
        # serial://socket://host:port or serial://loop:// pass through to pyserial.
        inner = body.partition("://")[0].lower()
        if inner in _SERIAL_RAW_SCHEMES:
            target = body if not query_text else f"{body}?{query_text}"
            query = {k: v for k, v in query.items() if k == "baud"}
        return SourceSpec("serial", target, baud=_int_query(text, query, "baud", 921600), text=text)
    if scheme in ("udp", "osc"):
        host, port = parse_host_port(body or "127.0.0.1:0", what=f"source {text!r}")
        return SourceSpec(scheme, host, port=port, text=text)
    if scheme == "qtm":
        from facestream.service.qtm_source import parse_qtm_url

        qtm = parse_qtm_url(text)
        return SourceSpec("qtm", qtm.host, port=qtm.port, text=text)
    if scheme == "natnet":
        from facestream.service.natnet_source import parse_natnet_url

        natnet = parse_natnet_url(text)
        return SourceSpec("natnet", natnet.server, port=natnet.command_port, text=text)
    if scheme == "replay":
        if not body:
            raise ConfigError(f"source {text!r}: no log path (replay://path/to/session.log)")
        speed_text = query.get("speed", "1.0")
        try:
            speed = float(speed_text)
        except ValueError:
            raise ConfigError(f"source {text!r}: speed {speed_text!r} is not a number") from None
        try:
            check_option("speed", speed)
        except ConfigError as exc:
            raise ConfigError(f"source {text!r}: {exc}") from None
        return SourceSpec("replay", body, speed=speed, text=text)
    raise ConfigError(
        f"source {text!r}: unknown scheme {scheme!r} "
        "(serial, udp, osc, replay, qtm, natnet, loop, socket)"
    )


def _int_query(text: str, query: dict[str, str], key: str, default: int) -> int:
    value = query.get(key)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"source {text!r}: {key}={value!r} is not an integer") from None


# ------------------------------------------------------------------------ serial


class _SerialProtocol(asyncio.Protocol):
    def __init__(self, source: SerialSource) -> None:
        self.source = source
        self.lost: asyncio.Future[Exception | None] = asyncio.get_running_loop().create_future()
        self._on_data = source.handler.on_data
        self._name = source.name

    def data_received(self, data: bytes) -> None:
        self._on_data("serial", data, time.perf_counter_ns(), self._name)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class _PolledPortReader:
    """Reads a pyserial port that has no file descriptor (``loop://``) every 1 ms.

    serial_asyncio_fast's transport waits on the port's descriptor in the
    selector; pyserial's URL handlers for tests have none. Rather than
    override that transport's private methods, this small task polls the
    port's public API (``in_waiting``, ``read``) and reports to the same
    protocol, so the source cannot tell the two apart.
    """

    poll_s = 0.001

    def __init__(self, port: serial.SerialBase, protocol: _SerialProtocol) -> None:
        self._port = port
        self._protocol = protocol
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        lost: Exception | None = None
        try:
            while True:
                waiting = self._port.in_waiting
                if waiting:
                    self._protocol.data_received(self._port.read(waiting))
                await asyncio.sleep(self.poll_s)
        except (serial.SerialException, OSError) as exc:
            lost = exc
        self._protocol.connection_lost(lost)

    def close(self) -> None:
        self._task.cancel()
        with contextlib.suppress(Exception):
            self._port.close()
        self._protocol.connection_lost(None)


class SerialSource:
    """A serial device (or pyserial URL) that reconnects when it disappears.

    Parameters
    ----------
    spec : SourceSpec
        Kind ``serial``.
    handler : PacketHandler
        Receives the chunks.
    stats : ServerStats
        Outages are counted here.
    reconnect_max_s : float
        Cap of the exponential backoff, seconds.
    """

    def __init__(
        self,
        spec: SourceSpec,
        handler: PacketHandler,
        stats: ServerStats,
        *,
        reconnect_max_s: float = 5.0,
        reconnect_min_s: float = 0.1,
    ) -> None:
        self.spec = spec
        self.handler = handler
        self.stats = stats
        self.kind = "serial"
        self.name = f"serial {spec.target}"
        self.reconnect_max_s = reconnect_max_s
        self.reconnect_min_s = reconnect_min_s
        self.port: serial.SerialBase | None = None  # the open port (tests write into loop://)
        self.connected = asyncio.Event()
        self.connections = 0
        self.outages = 0
        self.last_error = ""
        self._transport: serial_asyncio_fast.SerialTransport | _PolledPortReader | None = None

    def _open(self) -> serial.SerialBase:
        return serial.serial_for_url(self.spec.target, baudrate=self.spec.baud, timeout=0)

    async def run(self) -> None:
        """Open, read until lost, back off, reopen; forever (until cancelled)."""
        loop = asyncio.get_running_loop()
        delay = self.reconnect_min_s
        first = True
        try:
            while True:
                try:
                    port = await loop.run_in_executor(None, self._open)
                except (serial.SerialException, OSError, ValueError) as exc:
                    self.last_error = str(exc)
                    state = f"{self.name}: cannot open ({exc}); retrying in {delay:.1f} s"
                    if first and isinstance(exc, ValueError):
                        raise SourceError(f"{self.name}: {exc}") from None
                    self.handler.on_source_state(self.name, state)
                    await asyncio.sleep(delay)
                    delay = min(delay * 2.0, self.reconnect_max_s)
                    continue
                first = False
                proto = _SerialProtocol(self)
                self.port = port
                try:
                    port.fileno()
                except Exception:  # loop:// and friends have no descriptor
                    self._transport = _PolledPortReader(port, proto)
                else:
                    self._transport = serial_asyncio_fast.SerialTransport(loop, proto, port)
                self.connections += 1
                self.connected.set()
                delay = self.reconnect_min_s
                self.handler.on_source_state(self.name, f"{self.name}: connected")
                lost_exc = await proto.lost
                self.connected.clear()
                self.port = None
                self._transport = None
                self.outages += 1
                self.stats.outages += 1
                self.last_error = str(lost_exc) if lost_exc else "closed"
                self.handler.on_source_state(
                    self.name,
                    f"{self.name}: DEVICE LOST ({self.last_error}); reconnecting "
                    f"(outage {self.outages})",
                )
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, self.reconnect_max_s)
        finally:
            if self._transport is not None:
                with contextlib.suppress(Exception):
                    self._transport.close()
                await asyncio.sleep(0)  # let the transport's close callbacks run


# --------------------------------------------------------------------------- UDP


# Linux's SO_MEMINFO (sock_diag(7)): nine u32 counters of the socket, the
# last (SK_MEMINFO_DROPS) the datagrams the kernel dropped because the receive
# buffer was full. Read with getsockopt, it is exact at any moment, also after
# the last datagram that got through (SO_RXQ_OVFL, stamped on each received
# datagram, misses drops after it). Python's socket module does not name it.
_SO_MEMINFO = 55 if sys.platform.startswith("linux") else None
_MEMINFO = struct.Struct("=9I")
_MAX_DATAGRAM = 65535


def normalize_address(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """An IP address for comparison: an IPv4-mapped IPv6 address becomes the IPv4 one."""
    addr = ipaddress.ip_address(host.split("%", 1)[0])
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        return addr.ipv4_mapped
    return addr


class UdpSource:
    """A UDP (marker packets) or OSC (``/face/in/markers``) datagram source.

    Parameters
    ----------
    spec : SourceSpec
        Kind ``udp`` or ``osc``.
    handler : PacketHandler
        Receives the datagrams.
    stats : ServerStats
        Rejected senders are counted here.
    allow_remote : bool
        Permit binding an address other than loopback.
    allow_senders : iterable of str
        Sender IP addresses to accept (empty = all); compared normalized, so
        ``127.0.0.1`` also admits ``::ffff:127.0.0.1`` on a dual-stack socket.
    receive_buffer_bytes : int
        SO_RCVBUF to ask for; the size the kernel granted is reported
        (``granted_buffer_bytes``; Linux doubles the request, within
        ``net.core.rmem_max``).
    max_batch : int
        Datagrams read from the socket per wake-up and handed on as one batch.

    Each wake-up of the loop drains what the socket holds (up to
    ``max_batch``) and hands it to the handler as one batch, as the serial
    source does with a chunk. The kernel's drop counter (SO_MEMINFO, Linux)
    is read on every status tick (:meth:`refresh_drops`), after a wake-up
    that found a backlog (``max_batch`` datagrams) and when the source
    stops, into ``kernel_drops`` and the server's stats.
    """

    def __init__(
        self,
        spec: SourceSpec,
        handler: PacketHandler,
        stats: ServerStats,
        *,
        allow_remote: bool = False,
        allow_senders: Iterable[str] = (),
        receive_buffer_bytes: int = 4 * 1024 * 1024,
        max_batch: int = 256,
    ) -> None:
        self.spec = spec
        self.kind = spec.kind
        self.handler = handler
        self.stats = stats
        self.name = f"{spec.kind} {spec.target}:{spec.port}"
        senders = []
        for s in allow_senders:
            try:
                senders.append(normalize_address(s))
            except ValueError:
                raise ConfigError(f"allow_sender {s!r} is not an IP address") from None
        self.allowed_senders = frozenset(senders) if senders else None
        self._allowed_text: dict[str, bool] = {}  # sender text -> allowed, cached
        if not allow_remote and not _is_loopback(spec.target):
            raise ConfigError(
                f"source {spec.text or self.name}: binding {spec.target!r} would accept packets "
                "from the network; pass --allow-remote (allow_remote = true) to do that, "
                "ideally with --allow-sender ADDRESS"
            )
        self.errors = 0
        self.receive_buffer_bytes = receive_buffer_bytes
        self.granted_buffer_bytes = 0
        self.max_batch = max_batch
        self.kernel_drops = 0
        self.bound = asyncio.Event()
        self.address: tuple[str, int] | None = None
        self._sock: socket.socket | None = None

    def _open_socket(self) -> socket.socket:
        infos = socket.getaddrinfo(
            self.spec.target, self.spec.port, type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE
        )
        family, _type, _proto, _canon, sockaddr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.receive_buffer_bytes)
            self.granted_buffer_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            sock.bind(sockaddr)
        except OSError:
            sock.close()
            raise
        return sock

    def _readable(self) -> None:
        sock = self._sock
        if sock is None:
            return
        payloads: list[bytes] = []
        allowed = self.allowed_senders
        backlog = True  # read max_batch datagrams: the buffer may have overflowed
        for _ in range(self.max_batch):
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                backlog = False
                break
            except OSError:
                self.errors += 1
                break
            if allowed is not None and not self._sender_allowed(addr[0], allowed):
                self.stats.rejected_senders += 1
                continue
            payloads.append(data)
        if payloads:
            self.handler.on_batch(self.kind, payloads, time.perf_counter_ns(), self.name)
        if backlog:  # a live stream's wake-ups pay no syscall for the counter
            self.refresh_drops()

    def refresh_drops(self) -> None:
        """Read the kernel's count of datagrams dropped for a full receive buffer."""
        sock = self._sock
        if sock is None or _SO_MEMINFO is None:
            return
        try:
            info = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _MEMINFO.size)
        except OSError:  # an older kernel: no counter to read
            return
        drops = _MEMINFO.unpack(info)[8]
        if drops != self.kernel_drops:
            self.stats.kernel_drops += drops - self.kernel_drops
            self.kernel_drops = drops

    def _sender_allowed(self, host: str, allowed: frozenset[object]) -> bool:
        ok = self._allowed_text.get(host)
        if ok is None:
            try:
                ok = normalize_address(host) in allowed
            except ValueError:
                ok = False
            if len(self._allowed_text) > 1024:  # many spoofed senders: keep it bounded
                self._allowed_text.clear()
            self._allowed_text[host] = ok
        return ok

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            sock = self._open_socket()
        except OSError as exc:
            raise SourceError(f"{self.name}: cannot bind ({exc.strerror or exc})") from None
        self._sock = sock
        sockname = sock.getsockname()
        self.address = (sockname[0], sockname[1])
        self.name = f"{self.spec.kind} {sockname[0]}:{sockname[1]}"
        loop.add_reader(sock.fileno(), self._readable)
        self.handler.on_source_state(self.name, f"{self.name}: listening")
        self.bound.set()
        try:
            await asyncio.Event().wait()  # until cancelled
        finally:
            loop.remove_reader(sock.fileno())
            self.refresh_drops()  # drops after the last datagram count too
            self._sock = None
            sock.close()


def _is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
