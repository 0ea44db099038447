"""The project's own version-1 marker packets, as a device sends them: on a pty or in datagrams.

A v1 device streams layout ids, not labels, so the take's labels are matched
to a layout exactly like a C3D file's
(:class:`facestream.service.labelled_sources.LabelMapping`: label map, exact,
``Subject:`` prefix, case); labels that match nothing are left out (and said).
Each frame becomes one :func:`facestream.protocol.marker_packet.encode_packet`
packet (NaN for a missing marker):

* :class:`SerialEmulator`: the packet framed for a serial line
  (:func:`facestream.protocol.marker_packet.encode_serial`) written to the
  master side of a pseudo-terminal (``os.openpty``) in raw mode; a server
  reads the slave side, ``serial:///dev/pts/N``. A serial line keeps nothing
  for a listener that is not there: when the pty's buffer is full the
  unread bytes are discarded. ``link`` keeps a symlink to the current pty, so
  that a disconnect (the pty closed and a new one opened) can be reconnected
  to under the same name.
* :class:`UdpEmulator`: one packet per datagram to ``host:port``. A
  disconnect is a cable pulled for ``down_s``: the frames of that time are
  lost (their numbers used up).

A restart is silence for ``down_s`` and the frame counter back at 1.
The timing and the faults are :class:`facestream.service.emulators.player.TakePlayer`'s.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import termios
import time
import tty
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.layout import Layout, default_layout
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet, encode_serial
from facestream.service.emulators.player import NO_FAULTS, Faults, TakePlayer
from facestream.service.emulators.session_frames import EmulatedTake
from facestream.service.labelled_sources import LabelMapping
from numpy.typing import NDArray

__all__ = ["SerialEmulator", "UdpEmulator"]


class _V1Device:
    """What both v1 devices share: the label mapping, the player, restart silence."""

    wrong_unit_scale = 1e-3  # metres where the packet carries mm

    def __init__(
        self,
        take: EmulatedTake,
        *,
        layout: Layout | None = None,
        label_map: Mapping[str, str] | None = None,
        speed: float = 1.0,
        loop: bool = False,
        faults: Faults = NO_FAULTS,
        down_s: float = 0.5,
        say: Callable[[str], None] = lambda _: None,
    ) -> None:
        self.player = TakePlayer(take, speed=speed, loop=loop, faults=faults, say=say)
        self.take = take
        layout = layout or default_layout()
        self.mapping = LabelMapping(take.labels, layout, label_map, source="the take")
        if not self.mapping.ids:
            raise ValueError(f"no label of the take matches layout {layout.name!r}")
        self.ids = np.asarray(self.mapping.ids)
        self.down_s = down_s
        self.say = say
        self.finished = self.player.finished
        self._silent_until = 0.0
        self._muted_until = 0.0
        unmatched = self.mapping.match.unmatched
        if unmatched:
            say(
                f"{len(unmatched)} label(s) not in layout {layout.name!r} are not sent: "
                f"{', '.join(unmatched[:5])}{' ...' if len(unmatched) > 5 else ''}"
            )

    @property
    def frames_sent(self) -> int:
        return self.player.frames_sent

    def frame(
        self, number: int, timestamp_us: int, positions_mm: NDArray[np.float32]
    ) -> MarkerFrame:
        """One frame of the matched columns, under their layout ids."""
        return MarkerFrame.from_arrays(
            number, timestamp_us, self.ids, positions_mm[self.mapping.columns]
        )

    def listening(self) -> bool:
        return time.perf_counter() >= self._silent_until

    async def restart(self) -> None:
        """Powered off for ``down_s``; the counter starts again at 1."""
        self.say(f"restarting ({self.down_s:g} s silent, frame counter reset)")
        self._silent_until = time.perf_counter() + self.down_s
        self.player.reset_counter()

    def end_of_take(self) -> None:
        pass

    def _muted(self) -> bool:
        return time.perf_counter() < self._muted_until


class UdpEmulator(_V1Device):
    """Send the take as v1 datagrams to ``host:port`` (options as :class:`_V1Device`)."""

    def __init__(self, take: EmulatedTake, **kw: Any) -> None:
        super().__init__(take, **kw)
        self._transport: asyncio.DatagramTransport | None = None
        self.target = ("127.0.0.1", 0)

    async def start(self, host: str = "127.0.0.1", port: int = 9100) -> int:
        """Open the socket and start playing; return the target port."""
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=(host, port)
        )
        self.target = (host, port)
        self.player.start(self)
        return port

    async def close(self) -> None:
        await self.player.close()
        if self._transport is not None:
            self._transport.close()

    async def disconnect(self) -> None:
        self.say(f"cable pulled for {self.down_s:g} s (frames of that time are lost)")
        self._muted_until = time.perf_counter() + self.down_s

    def send_frame(self, number: int, timestamp_us: int, positions_mm: NDArray[np.float32]) -> bool:
        if self._transport is None or self._muted():
            return False
        self._transport.sendto(encode_packet(self.frame(number, timestamp_us, positions_mm)))
        return True


class SerialEmulator(_V1Device):
    """Write the take as COBS-framed v1 packets to a pty (options as :class:`_V1Device`).

    Parameters
    ----------
    link : str or Path, optional
        A symlink kept pointing at the current pty.
    """

    def __init__(self, take: EmulatedTake, *, link: str | Path | None = None, **kw: Any) -> None:
        super().__init__(take, **kw)
        self.link = Path(link) if link is not None else None
        self.path = ""
        self._master = -1
        self._slave = -1

    def _open_pty(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)  # bytes as sent: no echo, no line editing, no CR/LF translation
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.path)
            tmp.replace(self.link)
        return self.path

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    async def start(self) -> str:
        """Open the pty and start playing; return the path to connect to."""
        self._open_pty()
        self.player.start(self)
        return str(self.link) if self.link is not None else self.path

    async def close(self) -> None:
        await self.player.close()
        self._close_pty()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    async def disconnect(self) -> None:
        """The cable pulled: the pty closes (the reader sees an I/O error) and a new one opens."""
        old = self.path
        self._close_pty()
        await asyncio.sleep(self.down_s)
        new = self._open_pty()
        where = f" ({self.link} -> {new})" if self.link is not None else ""
        self.say(f"disconnected {old}; the device is back on {new}{where}")

    def send_frame(self, number: int, timestamp_us: int, positions_mm: NDArray[np.float32]) -> bool:
        if self._master < 0 or self._muted():
            return False
        data = encode_serial(self.frame(number, timestamp_us, positions_mm))
        try:
            os.write(self._master, data)
        except BlockingIOError:
            # Nobody reads: drop what waits, as a serial line would have.
            termios.tcflush(self._slave, termios.TCIFLUSH)
            return False
        except OSError:
            return False
        return True
