"""Qualisys QTM as a source: ``--source qtm://HOST[:PORT]?frequency=&password=&label_map=&udp=``.

The official ``qtm-rt`` client (asyncio) does the talking: it connects to the
little-endian port (22223 by default) with RT protocol 1.25, reads the labels
and the capture frequency with ``GetParameters General 3D``
(``The_3D/Label/Name``, ``General/Frequency``: the LSL outlet's nominal
rate, ``on_rate``) and streams the ``3d`` component. The labels are
matched to the model's layout exactly as the C3D loader matches a file's
labels
(:func:`facestream.calibration.recording_labels.match_labels`: label map,
exact, ``Subject:`` prefix, case), and the operator is told which of the
model's selected and head markers the QTM project lacks.

Each data packet becomes a run of one frame (QTM's frame number, its
timestamp in µs as device time, the labelled markers in mm with NaN for a
missing one) handed to :meth:`facestream.service.ingest.Ingest.on_runs`,
which records it and takes it down the same path as every other source.

Labels that change mid-session are never mixed: a marker count that differs
from the label count, or an event after which QTM's settings may differ
(capture or RT-from-file started, camera settings changed), keeps the frames
back until the labels are read again. If they did not change, the kept
frames are delivered then (a capture's first frames are not lost); if they
did, the kept frames are dropped, and the change (renamed, added, removed
labels) and the frames held back are reported. On a disconnect or a failed
connect the source retries with capped exponential backoff, forever.

``udp=PORT`` or ``udp=ADDR:PORT`` streams over UDP (``StreamFrames ... UDP:
[ADDR:]PORT 3D``): a lost datagram is a missing frame instead of a TCP
retransmission that delays every frame after it. ``qtm-rt``'s asyncio client
has no UDP receiver, and QTM answers a successful UDP ``StreamFrames`` with
nothing on TCP (only an error packet on failure), so ``stream_frames`` would
leave a future in the client's FIFO of pending commands that the next
command's answer would fill. The stream is therefore asked for on a second
connection of its own that sends no other command after it (the first
connection keeps events, ``GetState`` and ``GetParameters``, and their
answers stay paired), and the datagrams arrive on our own asyncio endpoint
(127.0.0.1 by default), are read with ``qtm_rt.packet`` and go down the same
path as the TCP packets (:meth:`QtmSource._on_packet`). A datagram that is
not a QTM data packet is counted and named, never raised.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import qtm_rt
from facestream.calibration.c3d_io import RecordingError
from facestream.calibration.layout import Layout
from facestream.calibration.marker_units import unit_warning
from facestream.calibration.recording_labels import load_label_map
from facestream.protocol.errors import CorruptReason
from facestream.service.config import ConfigError
from facestream.service.labelled_sources import (
    LabelMapping,
    RunHandler,
    SourceCounts,
    describe_label_change,
)
from facestream.service.pipeline import ArrayRun
from facestream.service.qtm_options import QTM_PORT, QtmOptions, is_loopback, parse_qtm_url
from facestream.service.status import ServerStats
from qtm_rt.packet import (
    QRTComponentType,
    QRTEvent,
    QRTPacket,
    QRTPacketType,
    RT3DComponent,
    RTDataQRTPacket,
    RTheader,
)
from qtm_rt.protocol import QRTCommandException

__all__ = ["QTM_PORT", "QtmOptions", "QtmSource", "packet_of_datagram", "parse_qtm_url"]

RT_VERSION = "1.25"
_RELABEL_EVENTS = (
    QRTEvent.EventCaptureStarted,
    QRTEvent.EventRTfromFileStarted,
    QRTEvent.EventCameraSettingsChanged,
)
_UDP_ERROR_WAIT_S = 0.5  # QTM refuses a bad UDP StreamFrames at once; success has no answer
_MAX_HELD = 600  # frames kept while the labels are read again (5 s at 120 Hz)
_CAPTURE_EVENTS = (QRTEvent.EventCaptureStarted, QRTEvent.EventCaptureStopped)
_EVENT_TEXT = {
    QRTEvent.EventConnected: "connected",
    QRTEvent.EventConnectionClosed: "connection closed",
    QRTEvent.EventCaptureStarted: "capture started",
    QRTEvent.EventCaptureStopped: "capture stopped",
    QRTEvent.EventRTfromFileStarted: "RT from file started",
    QRTEvent.EventRTfromFileStopped: "RT from file stopped",
    QRTEvent.EventCameraSettingsChanged: "camera settings changed",
    QRTEvent.EventQTMShuttingDown: "QTM shutting down",
}


def packet_of_datagram(data: bytes) -> QRTPacket | None:
    """A QTM UDP datagram as a data packet (None for *no more data*).

    Raises
    ------
    ValueError
        Not one whole QTM data packet (size, type or components wrong), named.
    """
    if len(data) < RTheader.size:
        raise ValueError(f"{len(data)} bytes, fewer than a QTM packet header")
    size, kind = RTheader.unpack_from(data)
    if size != len(data):
        raise ValueError(f"the header says {size} bytes, the datagram holds {len(data)}")
    try:
        packet_type = QRTPacketType(kind)
    except ValueError:
        raise ValueError(f"unknown QTM packet type {kind}") from None
    if packet_type is QRTPacketType.PacketNoMoreData:
        return None
    if packet_type is not QRTPacketType.PacketData:
        raise ValueError(f"a {packet_type.name} packet, not frame data")
    body = data[RTheader.size:]
    if len(body) < RTDataQRTPacket.size:
        raise ValueError(f"{len(data)} bytes, fewer than a QTM data packet header")
    components = RTDataQRTPacket.unpack_from(body)[2]
    if components > len(QRTComponentType):  # garbage; qtm-rt would loop over all of them
        raise ValueError(f"{components} components, QTM has {len(QRTComponentType)} kinds")
    try:
        return QRTPacket(body)  # an unknown component type: ValueError, worded by qtm-rt
    except struct.error:
        raise ValueError("its components run past the end of the datagram") from None


def labels_of_parameters(xml_text: bytes | str) -> list[str]:
    """The marker labels of a ``GetParameters 3D`` answer, in stream order."""
    root = ET.fromstring(xml_text)
    return [(e.text or "").strip() for e in root.findall("./The_3D/Label/Name")]


def frequency_of_parameters(xml_text: bytes | str) -> float | None:
    """QTM's capture frequency, Hz, from a ``GetParameters General`` answer (None: not there)."""
    text = ET.fromstring(xml_text).findtext("./General/Frequency")
    try:
        hz = float(text) if text is not None else math.nan
    except ValueError:
        return None
    return hz if 0 < hz < math.inf else None


class QtmSource(SourceCounts):
    """Stream labelled 3D markers from QTM into the ingest.

    Parameters
    ----------
    text : str
        The ``qtm://`` URL.
    handler : RunHandler
    layout : Layout
        The model's layout.
    needed : mapping of str to sequence of int
        Ids the model needs, by role (``{"selected": ..., "head": ...}``).
    reconnect_min_s, reconnect_max_s : float
        The reconnect backoff, s.
    on_capture : callable, optional
        Told True when QTM's capture starts and False when it stops (and the
        state on every connect, from ``GetState``): ``--record-with-capture``.
    allow_remote : bool
        Let ``udp=ADDR:PORT`` bind a non-loopback address (``--allow-remote``).
    stats : ServerStats, optional
        The server's counters: corrupt packets and datagrams from other hosts
        are counted there, so the status line and the stop summary see them
        (default: a record of its own, for a source run alone).
    on_rate : callable, optional
        Told the rate QTM streams at, Hz, and where it comes from, on every
        read of the parameters: ``General/Frequency`` (what ``AllFrames``
        streams), divided as ``frequency=`` asks (the LSL sink's nominal rate).
    """

    kind = "qtm"

    def __init__(self, text: str, handler: RunHandler, layout: Layout, *,
                 needed: Mapping[str, Sequence[int]],
                 reconnect_min_s: float = 0.1, reconnect_max_s: float = 5.0,
                 on_capture: Callable[[bool], None] | None = None,
                 allow_remote: bool = False, stats: ServerStats | None = None,
                 on_rate: Callable[[float, str], None] | None = None) -> None:
        self.text = text
        self.on_rate = on_rate
        self.stats = stats if stats is not None else ServerStats()
        self.on_capture = on_capture
        self.options = parse_qtm_url(text)
        if (self.options.udp_address and not allow_remote
                and not is_loopback(self.options.udp_address)):
            raise ConfigError(
                f"source {text}: receiving UDP on {self.options.udp_address} would accept "
                "datagrams from the network; pass --allow-remote (allow_remote = true) to do that")
        self.udp_address: tuple[str, int] | None = None  # where the datagrams arrive, once bound
        self.name = f"qtm {self.options.host}:{self.options.port}"
        self.handler = handler
        self.layout = layout
        self.needed = needed
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.label_map: dict[str, str] = (
            load_label_map(self.options.label_map) if self.options.label_map else {}
        )
        self.mapping: LabelMapping | None = None
        self.server_ips: frozenset[str] | None = None  # QTM's addresses, resolved by run()
        self.connects = 0
        self.relabels = 0
        self._stale = True
        self._relabel = asyncio.Event()
        self._held: list[tuple[QRTPacket, int]] = []  # frames waiting for the labels
        self._held_labels: tuple[str, ...] = ()
        self._last_frame = 0
        self._first_packet = True
        self._epoch = 0  # counter restarts seen: each starts a new frame sequence
        self._udp_transport: asyncio.DatagramTransport | None = None
        self._stream_conn: qtm_rt.QRTConnection | None = None

    def _state(self, text: str) -> None:
        self.handler.on_source_state(self.name, f"{self.name}: {text}")

    async def run(self) -> None:
        delay = self.reconnect_min_s
        with contextlib.suppress(OSError):  # unresolvable: the connect says so, and retries
            found = await asyncio.get_running_loop().getaddrinfo(self.options.host, None)
            self.server_ips = frozenset(str(info[4][0]) for info in found)
        while True:
            try:
                streamed = await self._session()
            except (OSError, RuntimeError, ValueError) as exc:  # a client or peer surprise
                self._state(f"connection failed: {type(exc).__name__}: {exc}")
                streamed = False
            if streamed:
                delay = self.reconnect_min_s
            self._state(f"not connected; retrying in {delay:g} s")
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.reconnect_max_s)

    async def _session(self) -> bool:
        loop = asyncio.get_running_loop()
        lost: asyncio.Future[Exception | None] = loop.create_future()

        def on_disconnect(exc: Exception | None) -> None:
            if not lost.done():
                lost.set_result(exc)

        conn = await qtm_rt.connect(
            self.options.host, port=self.options.port, version=RT_VERSION,
            on_event=self._on_event, on_disconnect=on_disconnect, timeout=5,
        )
        if conn is None:
            return False
        self._stale = True
        self._first_packet = True
        self.count_held_back(len(self._held))  # frames of the last connection: gone
        self._held = []
        try:
            self.connects += 1
            if self.options.password:
                try:
                    await conn.take_control(self.options.password)
                    self._state("in control of QTM")
                except QRTCommandException as exc:
                    self._state(f"could not take control ({exc}); streaming as a regular client")
            if self.on_capture is not None:
                # A capture may be running already (or have stopped while we were away).
                state = await asyncio.wait_for(conn.get_state(), 5)
                self.on_capture(state == QRTEvent.EventCaptureStarted)
            await self._read_labels(conn, connected=True)
            if self.options.udp_port is None:
                with contextlib.suppress(asyncio.TimeoutError):
                    # qtm-rt waits for the first frame; QTM may not be measuring yet.
                    await conn.stream_frames(
                        frames=self.options.frames, components=["3d"], on_packet=self._on_packet
                    )
                via = ""
            else:
                udp = await self._stream_udp(on_disconnect)
                via = f" over UDP to {udp[0]}:{udp[1]}"
            self._state(f"streaming {len(self.mapping.ids) if self.mapping else 0} markers{via}")
            while not lost.done():
                relabel = loop.create_task(self._relabel.wait())
                await asyncio.wait((lost, relabel), return_when=asyncio.FIRST_COMPLETED)
                relabel.cancel()
                if self._relabel.is_set() and not lost.done():
                    self._relabel.clear()
                    await self._read_labels(conn)
        except (TimeoutError, QRTCommandException, RecordingError, ET.ParseError) as exc:
            self._state(f"session ended: {type(exc).__name__}: {exc}")
        finally:
            if conn.has_transport():
                conn.disconnect()
            self._close_udp()
            # Disconnected or stopped: frames still waiting for the labels never go out.
            self.count_held_back(len(self._held))
            self._held = []
        reason = lost.result() if lost.done() else None
        self._state(f"disconnected ({reason or 'connection closed'})")
        return True

    async def _stream_udp(
        self, on_disconnect: Callable[[Exception | None], None]
    ) -> tuple[str, int]:
        """Bind the datagram endpoint, then ask for UDP frames on a stream-only connection.

        QTM answers a UDP ``StreamFrames`` on TCP only if it refuses it. The
        stream connection sends nothing after it, so the answer qtm-rt waits
        for and never gets can be paired with no later command's.
        """
        loop = asyncio.get_running_loop()
        host = self.options.udp_address or "127.0.0.1"
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _QtmDatagrams(self), local_addr=(host, self.options.udp_port or 0))
        except OSError as exc:
            raise OSError(f"cannot receive UDP on {host}:{self.options.udp_port}: {exc}") from None
        self._udp_transport = transport
        bound = transport.get_extra_info("sockname")
        self.udp_address = (str(bound[0]), int(bound[1]))
        stream = await qtm_rt.connect(
            self.options.host, port=self.options.port, version=RT_VERSION,
            on_disconnect=on_disconnect, timeout=5,
        )
        if stream is None:
            raise OSError("QTM refused the stream connection")
        self._stream_conn = stream
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stream.stream_frames(
                frames=self.options.udp_frames(self.udp_address[1]), components=["3d"]),
                _UDP_ERROR_WAIT_S)
        return self.udp_address

    def _close_udp(self) -> None:
        stream, self._stream_conn = self._stream_conn, None
        if stream is not None and stream.has_transport():
            stream.disconnect()  # QTM stops sending when the connection goes
        transport, self._udp_transport = self._udp_transport, None
        if transport is not None:
            transport.close()

    def on_datagram(self, data: bytes, sender: tuple[str, int]) -> None:
        """A UDP datagram: QTM's frame goes the TCP packets' way, anything else is counted."""
        allowed = self.server_ips
        if allowed is not None and sender[0] not in allowed:
            n = self.count_foreign()  # another host on the port: never mixed in
            if n == 1 or n % 1000 == 0:
                self._state(f"UDP datagram from {sender[0]}:{sender[1]} ignored, not from QTM at "
                            f"{self.options.host} ({n} so far)")
            return
        try:
            packet = packet_of_datagram(data)
        except (ValueError, struct.error) as exc:
            n = self.count_corrupt(CorruptReason.FORMAT, f"UDP datagram not read: {exc}")
            if n == 1 or n % 1000 == 0:
                self._state(f"UDP datagram from {sender[0]}:{sender[1]} not read "
                            f"({n} so far): {exc}")
            return
        if packet is not None:
            self._on_packet(packet)

    async def _read_labels(self, conn: qtm_rt.QRTConnection, *, connected: bool = False) -> None:
        self._relabel.clear()  # this read answers every relabel asked for so far
        xml = await conn.get_parameters(["general", "3d"])
        labels = labels_of_parameters(xml)
        self._say_rate(xml)
        old = self.mapping
        mapping = LabelMapping(labels, self.layout, self.label_map, source=self.name)
        if old is not None and old.labels != mapping.labels:
            self.relabels += 1
            self._state(f"LABELS CHANGED after frame {self._last_frame}: "
                        f"{describe_label_change(old.labels, mapping.labels)}; "
                        f"{self.frames_held_back + len(self._held)} frame(s) held back so far")
        if connected or old is None or old.labels != mapping.labels:
            self._state(mapping.report("QTM project", self.needed))
        self.mapping = mapping
        # An event during the read asks for another: the frames keep waiting for it.
        self._stale = self._relabel.is_set()
        if not self._stale:
            self._release_held()

    def _say_rate(self, xml: bytes | str) -> None:
        """Tell ``on_rate`` the rate QTM streams at: its frequency, divided as asked."""
        capture_hz = frequency_of_parameters(xml)
        if self.on_rate is None or capture_hz is None:
            return
        asked_hz = self.options.frequency_hz
        if not asked_hz:
            self.on_rate(capture_hz, "QTM's capture frequency")
            return
        divisor = max(1, round(capture_hz / asked_hz))  # QTM streams every divisor-th frame
        self.on_rate(capture_hz / divisor, f"QTM's {capture_hz:g} Hz / {divisor} (frequency=)")

    def _on_event(self, event: QRTEvent) -> None:
        self._state(f"QTM event: {_EVENT_TEXT.get(event, event.name)}")
        if event in _RELABEL_EVENTS:
            self._stale = True
            self._relabel.set()
        if self.on_capture is not None and event in _CAPTURE_EVENTS:
            self.on_capture(event == QRTEvent.EventCaptureStarted)

    def _on_packet(self, packet: QRTPacket) -> None:
        try:
            self._take_packet(packet, time.perf_counter_ns())
        except Exception as exc:  # a bug here must cost this frame, never qtm-rt's connection
            what = f"frame {packet.framenumber} not read: {type(exc).__name__}: {exc}"
            n = self.count_corrupt(CorruptReason.FORMAT, what)
            if n == 1 or n % 1000 == 0:
                self._state(f"frame {packet.framenumber} not read ({n} so far): "
                            f"{type(exc).__name__}: {exc}")

    def _take_packet(self, packet: QRTPacket, receive_ns: int) -> None:
        position = packet.components.get(QRTComponentType.Component3d)
        mapping = self.mapping
        if position is None or mapping is None:
            return
        head = position + RT3DComponent.format.size
        count = RT3DComponent.format.unpack_from(packet.data, position)[0] if head <= len(
            packet.data) else -1
        if count < 0 or head + 12 * count > len(packet.data):
            # More markers than the packet holds: say so, never raise into qtm-rt
            # (an exception there would close the connection).
            what = f"frame {packet.framenumber} says {count} markers, holds fewer"
            n = self.count_corrupt(CorruptReason.LENGTH, what)
            if n == 1 or n % 1000 == 0:
                self._state(f"corrupt QTM packet ({n} so far): {what}")
            return
        if count != len(mapping.labels) and not self._stale:
            self._stale = True
            self._relabel.set()
        if self._stale:
            # Kept until the labels are read again: delivered if they did not change.
            if not self._held:
                self._held_labels = mapping.labels  # what the held frames were sent under
            if len(self._held) < _MAX_HELD:
                self._held.append((packet, receive_ns))
            else:
                self.count_held_back()
            return
        self._deliver(packet, position, count, receive_ns)

    def _release_held(self) -> None:
        """Deliver the frames that waited for the labels, or count them as held back.

        They are delivered (late, in order, with their receive times) when the
        labels they were sent under still hold and their marker count fits.
        """
        held, self._held = self._held, []
        mapping = self.mapping
        unchanged = mapping is not None and mapping.labels == self._held_labels
        for packet, receive_ns in held:
            position = packet.components.get(QRTComponentType.Component3d)
            count = RT3DComponent.format.unpack_from(packet.data, position)[0]
            if unchanged and mapping is not None and count == len(mapping.labels):
                self._deliver(packet, position, count, receive_ns)
            else:
                self.count_held_back()

    def _deliver(self, packet: QRTPacket, position: int, count: int, receive_ns: int) -> None:
        mapping = self.mapping
        assert mapping is not None
        xyz = np.frombuffer(
            packet.data, dtype="<f4", count=3 * count, offset=position + RT3DComponent.format.size
        ).reshape(count, 3)
        number = int(packet.framenumber)
        if self._first_packet:
            self._first_packet = False
            if number < self._last_frame:
                # QTM restarted: its counter starts again; a new sequence, not 1000s late frames.
                self._epoch += 1
                self._state(f"QTM frame counter restarted at {number} (was {self._last_frame})")
            warning = unit_warning(xyz[mapping.columns])
            if warning:
                self._state(f"UNITS? {warning}")
        self._last_frame = number
        run = ArrayRun(
            mapping.ids,
            np.array([packet.framenumber], dtype=np.int64),
            np.array([packet.timestamp], dtype=np.int64),
            xyz[mapping.columns].astype(np.float64)[None],
        )
        key = self.name if not self._epoch else f"{self.name} #{self._epoch}"
        self.handler.on_runs(key, (run,), receive_ns)


class _QtmDatagrams(asyncio.DatagramProtocol):
    """Hands each datagram to :meth:`QtmSource.on_datagram`."""

    def __init__(self, source: QtmSource) -> None:
        self.source = source

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.source.on_datagram(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        self.source._state(f"UDP receive error: {exc}")
