"""QTM's UDP discovery, both ends, on the layout ``qtm-rt`` defines.

A client sends a 10-byte discovery packet to UDP port 22226: the RT header
``<II`` (size 10, type 7 = ``PacketDiscover``) and the port to answer to,
big-endian ``>H``. Every QTM that hears it answers from its own address with
the RT header, an info text (``"host, QTM version, n cameras"``, NUL
terminated) and its **base port**, big-endian; its little-endian RT port
is the base port + 1. The structs and the answer's parser are ``qtm-rt``'s
(:mod:`qtm_rt.discovery`); :func:`discover` sends the packet either as QTM's
own client does (a broadcast from a named interface, ``qtm_rt``'s
``QRTDiscoveryProtocol.send_discovery_packet``) or to one address (the
loopback, where nothing broadcasts), and collects the answers for a while.
:class:`DiscoveryResponder` is the emulator's side
(``facestream emulate qtm``), :func:`discover` the client's
(``facestream discover qtm``).
"""

from __future__ import annotations

import asyncio
import socket
import struct
from collections.abc import Callable
from typing import Any, cast

from qtm_rt.discovery import (
    QRTDiscoveryBasePort,
    QRTDiscoveryP1,
    QRTDiscoveryP2,
    QRTDiscoveryPacketSize,
    QRTDiscoveryProtocol,
    QRTDiscoveryResponse,
)
from qtm_rt.packet import QRTPacketType

__all__ = ["DISCOVERY_PORT", "DiscoveryResponder", "discover"]

DISCOVERY_PORT = 22226
_DISCOVER = QRTPacketType.PacketDiscover.value


class _Answers(asyncio.DatagramProtocol):
    """``qtm-rt``'s answer parser, guarded: a malformed answer is counted, never raised."""

    def __init__(self, receiver: Callable[[QRTDiscoveryResponse], None]) -> None:
        self.qtm = QRTDiscoveryProtocol(receiver=receiver)
        self.malformed = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.qtm.connection_made(transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            self.qtm.datagram_received(data, addr)
        except struct.error:
            self.malformed += 1

    def error_received(self, exc: Exception) -> None:
        pass  # an ICMP "port unreachable" for the loopback unicast: nobody is listening


class _Responder(asyncio.DatagramProtocol):
    def __init__(self, owner: DiscoveryResponder) -> None:
        self.owner = owner
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if len(data) != QRTDiscoveryPacketSize or self.transport is None:
            return  # not a discovery packet: QTM ignores it too
        size, kind = QRTDiscoveryP1.unpack_from(data)
        if (size, kind) != (QRTDiscoveryPacketSize, _DISCOVER):
            return
        (reply_port,) = QRTDiscoveryP2.unpack_from(data, QRTDiscoveryP1.size)
        self.owner.requests += 1
        self.transport.sendto(self.owner.answer(), (addr[0], reply_port))


class DiscoveryResponder:
    """Answer QTM discovery for an emulated QTM whose little-endian RT port is ``rt_port``.

    Parameters
    ----------
    rt_port : int
        The emulator's RT port (the answer's base port is one less).
    info : str
        The answer's info text.
    """

    def __init__(self, rt_port: int, info: str = "") -> None:
        self.rt_port = rt_port
        self.info = info or f"{socket.gethostname()}, QTM 2024.2 (facestream emulate), 0 cameras"
        self.requests = 0
        self.port = 0
        self._transport: asyncio.DatagramTransport | None = None

    def answer(self) -> bytes:
        info = self.info.encode() + b"\x00"
        size = QRTDiscoveryP1.size + len(info) + QRTDiscoveryBasePort.size
        packet: bytes = (
            QRTDiscoveryP1.pack(size, _DISCOVER)
            + info
            + QRTDiscoveryBasePort.pack(self.rt_port - 1)
        )
        return packet

    async def start(self, host: str = "127.0.0.1", port: int = DISCOVERY_PORT) -> int:
        """Listen; return the port (a free one when ``port`` is 0)."""
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Responder(self), local_addr=(host, port)
        )
        self.port = int(self._transport.get_extra_info("sockname")[1])
        return self.port

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


async def discover(
    interface: str = "127.0.0.1",
    *,
    timeout_s: float = 1.0,
    port: int = DISCOVERY_PORT,
) -> list[QRTDiscoveryResponse]:
    """The QTM servers that answer discovery within ``timeout_s``, in order of answer.

    Parameters
    ----------
    interface : str
        An IPv4 address of this machine. A loopback address asks the QTM on
        this machine (a unicast to ``interface:port``); any other broadcasts
        from that interface, as QTM's own client does.
    timeout_s : float
        How long to collect answers, s.
    port : int
        The discovery port (22226; broadcasts always go to 22226).

    Returns
    -------
    list of qtm_rt.discovery.QRTDiscoveryResponse
        ``(info, host, port)``: the info text (bytes), the answering address
        and its base port (little-endian RT port = base + 1), once per server.

    Raises
    ------
    OSError
        The interface is not an address of this machine.
    """
    loop = asyncio.get_running_loop()
    found: list[QRTDiscoveryResponse] = []

    def received(response: QRTDiscoveryResponse) -> None:
        if all((r.host, r.port) != (response.host, response.port) for r in found):
            found.append(response)

    transport, protocol = await loop.create_datagram_endpoint(
        lambda: _Answers(received),
        local_addr=(interface, 0),
        allow_broadcast=True,
    )
    try:
        if interface.startswith("127."):
            reply_port = transport.get_extra_info("sockname")[1]
            transport.sendto(
                QRTDiscoveryP1.pack(QRTDiscoveryPacketSize, _DISCOVER)
                + QRTDiscoveryP2.pack(reply_port),
                (interface, port),
            )
        else:
            protocol.qtm.send_discovery_packet()
        await asyncio.sleep(timeout_s)
    finally:
        transport.close()
    return found
