"""A loopback QTM RT server that plays a take, for the real ``qtm-rt`` client.

It speaks the little-endian QTM RT protocol (version 1.25) as far as a
streaming client needs it. Every packet is ``<II`` (size including this
8-byte header, type) followed by the body:

* on connect a command packet ``QTM RT Interface connected``;
* commands (type 1, NUL-terminated, case-insensitive): ``Version n`` ->
  ``Version set to n``; ``QTMVersion``; ``ByteOrder``; ``GetState`` (an event
  packet with the current state); ``GetParameters 3D`` (an XML packet with
  ``The_3D/Label/Name``), ``GetParameters General`` (``General/Frequency``,
  the take's rate), or both in one; ``StreamFrames AllFrames|Frequency:n [UDP:[address:]port]
  3D`` (data packets from then on: on the TCP connection, or, with ``UDP:``,
  as datagrams to that port of the address given or else of the client's
  address, with no answer on TCP, as QTM does); ``StreamFrames Stop``;
  ``TakeControl [password]``;
  ``ReleaseControl``; anything else is an error packet;
* a data packet (type 3): ``<qII`` timestamp (µs), frame number, component
  count = 1, then the 3D component ``<II`` (size, type 1), ``<Ihh`` (marker
  count, drop rate, out-of-sync rate) and ``<3f`` per label, in mm, NaN for
  a missing marker;
* an event packet (type 6): one byte, the QTM event number.

The take plays once per server at its rate times ``speed``, from the moment
the first client asks for frames; frame numbers start at 1. Faults for
rehearsals: drop every n-th frame, occlude one label, restart (every
connection closed, the port closed for a moment, the frame counter reset),
disconnect the clients, rename a label (the parameters change and an
``EventCameraSettingsChanged`` is sent, as QTM does when its settings change).
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
from collections.abc import Callable
from xml.sax.saxutils import escape

import numpy as np
from facestream.service.emulators.player import NO_FAULTS, Faults, TakePlayer
from facestream.service.emulators.session_frames import EmulatedTake
from numpy.typing import NDArray

__all__ = ["QTM_EVENTS", "QtmEmulator"]

_HEADER = struct.Struct("<II")
_DATA_HEAD = struct.Struct("<qII")
_COMPONENT = struct.Struct("<II")
_3D_HEAD = struct.Struct("<Ihh")
_TYPE_ERROR, _TYPE_COMMAND, _TYPE_XML, _TYPE_DATA, _TYPE_NO_MORE_DATA, _TYPE_EVENT = (
    0,
    1,
    2,
    3,
    4,
    6,
)
_COMPONENT_3D = 1
QTM_EVENTS = {
    "connected": 1,
    "connection_closed": 2,
    "capture_started": 3,
    "capture_stopped": 4,
    "rt_from_file_started": 8,
    "rt_from_file_stopped": 9,
    "camera_settings_changed": 11,
    "qtm_shutting_down": 12,
}
"""QTM RT event numbers (the ``QRTEvent`` values of ``qtm-rt``)."""
_MAX_COMMAND_BYTES = 65536


def _packet(kind: int, body: bytes) -> bytes:
    return _HEADER.pack(_HEADER.size + len(body), kind) + body


def _text(kind: int, text: str) -> bytes:
    return _packet(kind, text.encode() + b"\x00")


class _Client(asyncio.Protocol):
    def __init__(self, server: QtmEmulator) -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None
        self.streaming = False
        self.divisor = 1
        self.udp_target: tuple[str, int] | None = None  # stream as datagrams there
        self._buffer = b""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.server.clients.add(self)
        transport.write(_text(_TYPE_COMMAND, "QTM RT Interface connected"))

    def connection_lost(self, exc: Exception | None) -> None:
        self.server.clients.discard(self)
        self.transport = None

    def data_received(self, data: bytes) -> None:
        self._buffer += data
        while len(self._buffer) >= _HEADER.size:
            size, kind = _HEADER.unpack_from(self._buffer)
            if size < _HEADER.size or size > _MAX_COMMAND_BYTES:
                self.close()
                return
            if len(self._buffer) < size:
                return
            body, self._buffer = self._buffer[_HEADER.size : size], self._buffer[size:]
            if kind == _TYPE_COMMAND:
                self._command(body.rstrip(b"\x00").decode("ascii", "replace").strip())

    def send(self, packet: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(packet)

    def send_data(self, packet: bytes) -> None:
        """A frame (or *no more data*): on TCP, or as a datagram when streaming over UDP."""
        if self.udp_target is None:
            self.send(packet)
        elif self.server.udp is not None:
            self.server.udp.sendto(packet, self.udp_target)
            self.server.datagrams_sent += 1

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def _command(self, text: str) -> None:
        words = text.split()
        verb = words[0].lower() if words else ""
        args = [w.lower() for w in words[1:]]
        server = self.server
        if verb == "version" and args:
            self.send(_text(_TYPE_COMMAND, f"Version set to {words[1]}"))
        elif verb == "qtmversion":
            self.send(_text(_TYPE_COMMAND, "QTM Version is 2024.2 (facestream emulate)"))
        elif verb == "byteorder":
            self.send(_text(_TYPE_COMMAND, "Byte order is little endian"))
        elif verb == "getstate":
            self.send(_packet(_TYPE_EVENT, bytes([server.state_event])))
        elif verb == "getparameters" and ("3d" in args or "general" in args):
            xml = server.parameters_xml(the_3d="3d" in args, general="general" in args)
            self.send(_text(_TYPE_XML, xml))
        elif verb == "streamframes" and args == ["stop"]:
            self.streaming = False
            self.udp_target = None
        elif verb == "streamframes" and "3d" in args and self._rate(args) and self._udp(args):
            self.streaming = True
            server.start_playing()
        elif verb == "takecontrol":
            given = words[1] if len(words) > 1 else ""
            if server.password and given != server.password:
                self.send(_text(_TYPE_ERROR, "Wrong or missing password"))
            else:
                self.send(_text(_TYPE_COMMAND, "You are now master"))
        elif verb == "releasecontrol":
            self.send(_text(_TYPE_COMMAND, "You are now a regular client"))
        else:
            self.send(_text(_TYPE_ERROR, "Parse error"))

    def _udp(self, args: list[str]) -> bool:
        """``udp:port`` or ``udp:address:port``: where the datagrams go (False: a bad one)."""
        self.udp_target = None
        for a in args:
            if not a.startswith("udp:"):
                continue
            address, _, port_text = a[4:].rpartition(":")
            if not address and self.transport is not None:
                address = str(self.transport.get_extra_info("peername")[0])
            try:
                port = int(port_text)
            except ValueError:
                return False
            if not 0 < port <= 65535 or not address:
                return False
            self.udp_target = (address, port)
        return True

    def _rate(self, args: list[str]) -> bool:
        for a in args:
            if a.startswith("frequency:"):
                try:
                    hz = float(a.split(":", 1)[1])
                except ValueError:
                    return False
                if not hz > 0:
                    return False
                self.divisor = max(1, round(self.server.rate_hz / hz))
            elif a.startswith("frequencydivisor:"):
                try:
                    self.divisor = max(1, int(a.split(":", 1)[1]))
                except ValueError:
                    return False
        return True


class QtmEmulator:
    """Play a take as a QTM RT server on 127.0.0.1.

    Parameters
    ----------
    take : EmulatedTake
    speed : float
        Playback speed factor (> 0).
    loop : bool
        Start over at the end (the frame numbers run on).
    password : str
        Needed by ``TakeControl`` ("" = none).
    faults : Faults
    capture_s : tuple of (float, float), optional
        Send ``capture started`` and ``capture stopped`` this many seconds
        after the first client asked for frames (QTM starting and stopping a
        measurement).
    say : callable
        Operator messages.
    """

    wrong_unit_scale = 1e-3  # metres where QTM sends mm

    def __init__(
        self,
        take: EmulatedTake,
        *,
        speed: float = 1.0,
        loop: bool = False,
        password: str = "",
        faults: Faults = NO_FAULTS,
        capture_s: tuple[float, float] | None = None,
        say: Callable[[str], None] = lambda _: None,
    ) -> None:
        self.player = TakePlayer(take, speed=speed, loop=loop, faults=faults, say=say)
        self.take = take
        self.labels = list(take.labels)
        self.rate_hz = take.rate_hz
        self.password = password
        self.capture_s = capture_s
        self.say = say
        self.clients: set[_Client] = set()
        self.state_event = QTM_EVENTS["connected"]
        self.restarts = 0
        self.finished = self.player.finished
        self._server: asyncio.Server | None = None
        self.udp: asyncio.DatagramTransport | None = None  # sends the UDP clients' frames
        self.datagrams_sent = 0
        self._capture: asyncio.Task[None] | None = None
        self.host = "127.0.0.1"
        self.port = 0

    @property
    def frames_sent(self) -> int:
        return self.player.frames_sent

    # ------------------------------------------------------------ lifecycle
    async def start(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Listen; return the port (a free one when ``port`` is 0)."""
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _Client(self), host, port)
        if self.udp is None:
            self.udp, _ = await loop.create_datagram_endpoint(
                asyncio.DatagramProtocol, local_addr=(host, 0))
        self.host = host
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self.port

    async def close(self) -> None:
        if self._capture is not None:
            self._capture.cancel()
        await self.player.close()
        await self._stop_listening()
        if self.udp is not None:
            self.udp.close()
            self.udp = None

    async def _stop_listening(self) -> None:
        for client in list(self.clients):
            client.close()
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None

    def disconnect_clients(self) -> None:
        """Drop every connection (QTM closed, a cable pulled); keep listening."""
        self.say(f"disconnecting {len(self.clients)} client(s)")
        for client in list(self.clients):
            client.close()

    async def disconnect(self) -> None:
        self.disconnect_clients()

    async def restart(self, down_s: float = 0.5) -> None:
        """QTM restarted: connections closed, port closed a while, frame counter reset."""
        self.say("restarting (frame counter reset)")
        self.broadcast_event("qtm_shutting_down")
        self.restarts += 1
        self.player.reset_counter()
        await self._stop_listening()
        await asyncio.sleep(down_s)
        await self.start(self.host, self.port)

    def rename(self, old: str, new: str) -> None:
        """Rename a label mid-session (QTM re-labelling)."""
        self.labels[self.labels.index(old)] = new
        self.say(f"label {old!r} renamed to {new!r}")
        self.broadcast_event("camera_settings_changed")

    # ------------------------------------------------------------- content
    def parameters_xml(self, *, the_3d: bool = True, general: bool = False) -> str:
        """A ``GetParameters`` answer: the labels (``The_3D``), the frequency (``General``)."""
        parts = []
        if general:  # QTM's capture frequency: what AllFrames streams at
            parts.append(
                f"<General><Frequency>{self.rate_hz:g}</Frequency>"
                "<Capture_Time>10</Capture_Time></General>"
            )
        if the_3d:
            labels = "".join(
                f"<Label><Name>{escape(lab)}</Name><RGBColor>16711680</RGBColor></Label>"
                for lab in self.labels
            )
            parts.append(
                "<The_3D><AxisUpwards>+Z</AxisUpwards>"
                "<CalibrationTime>2026-01-01 00:00:00</CalibrationTime>"
                f"<Labels>{len(self.labels)}</Labels>{labels}</The_3D>"
            )
        return (
            '<?xml version="1.0" encoding="UTF-8"?>\n<QTM_Parameters_Ver_1.25>'
            f"{''.join(parts)}</QTM_Parameters_Ver_1.25>"
        )

    def data_packet(self, frame_number: int, timestamp_us: int, positions_mm: np.ndarray) -> bytes:
        xyz = np.ascontiguousarray(positions_mm, dtype="<f4")
        markers = xyz.tobytes()
        component = _3D_HEAD.pack(xyz.shape[0], 0, 0) + markers
        body = (
            _DATA_HEAD.pack(timestamp_us, frame_number, 1)
            + _COMPONENT.pack(_COMPONENT.size + len(component), _COMPONENT_3D)
            + component
        )
        return _packet(_TYPE_DATA, body)

    def broadcast_event(self, name: str) -> None:
        packet = _packet(_TYPE_EVENT, bytes([QTM_EVENTS[name]]))
        for client in list(self.clients):
            client.send(packet)

    # ------------------------------------------------------------- playing
    def start_playing(self) -> None:
        """A client asked for frames: the take starts (once per server)."""
        if not self.player.started:
            self.state_event = QTM_EVENTS["rt_from_file_started"]
            self.broadcast_event("rt_from_file_started")
            if self.capture_s is not None:
                self._capture = asyncio.get_running_loop().create_task(self._captures())
        self.player.start(self)

    async def _captures(self) -> None:
        assert self.capture_s is not None
        start_s, stop_s = self.capture_s
        await asyncio.sleep(start_s)
        self.say("capture started")
        self.state_event = QTM_EVENTS["capture_started"]  # what GetState answers from now
        self.broadcast_event("capture_started")
        await asyncio.sleep(max(0.0, stop_s - start_s))
        self.say("capture stopped")
        self.state_event = QTM_EVENTS["capture_stopped"]
        self.broadcast_event("capture_stopped")

    def listening(self) -> bool:
        return any(client.streaming for client in self.clients)

    def end_of_take(self) -> None:
        self.state_event = QTM_EVENTS["rt_from_file_stopped"]
        for client in list(self.clients):
            if client.streaming:
                client.send_data(_packet(_TYPE_NO_MORE_DATA, b""))
        self.broadcast_event("rt_from_file_stopped")

    def send_frame(self, number: int, timestamp_us: int, positions_mm: NDArray[np.float32]) -> bool:
        packet = b""
        for client in list(self.clients):
            if client.streaming and (number - 1) % client.divisor == 0:
                packet = packet or self.data_packet(number, timestamp_us, positions_mm)
                client.send_data(packet)
        return bool(packet)
