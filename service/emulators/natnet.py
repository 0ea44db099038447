"""A loopback NatNet server (Motive) that plays a take, unicast to its clients.

It answers ``NAT_CONNECT`` with ``NAT_SERVERINFO`` (NatNet 3.1 or 4.1, as
asked), ``NAT_REQUEST_MODELDEF`` with one marker set (``Face``, the take's
labels) plus Motive's ``all`` set, and sends ``NAT_FRAMEOFDATA`` (metres, the
marker set and the labelled markers with the occluded bit) at the take's rate
times ``speed`` to every client that connected, from the first connect on.
Faults: drop every n-th frame, occlude one label, restart once (silence for
a while, frame counter reset), rename a label (the marker set changes).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from facestream.protocol.errors import RemoteProtocolError
from facestream.protocol.natnet import (
    NAT_CONNECT,
    NAT_FRAMEOFDATA,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    MarkerSetDescription,
    decode_message,
    encode_frame,
    encode_message,
    encode_model_def,
    encode_server_info,
)
from facestream.service.emulators.qtm import NO_FAULTS, QtmFaults
from facestream.service.emulators.session_frames import EmulatedTake, label_columns

__all__ = ["NatNetEmulator"]

SET_NAME = "Face"


class _Server(asyncio.DatagramProtocol):
    def __init__(self, emulator: NatNetEmulator) -> None:
        self.emulator = emulator

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.emulator.on_command(data, addr)


class NatNetEmulator:
    """Play a take as Motive on 127.0.0.1 (faults as for :class:`QtmEmulator`)."""

    def __init__(self, take: EmulatedTake, *, version: tuple[int, int] = (4, 1),
                 speed: float = 1.0, loop: bool = False, faults: QtmFaults = NO_FAULTS,
                 say: Callable[[str], None] = lambda _: None) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.take = take
        self.labels = list(take.labels)
        self.version = version
        self.speed = speed
        self.loop = loop
        self.faults = faults
        self.say = say
        self.clients: set[tuple[str, int]] = set()
        self.frames_sent = 0
        self.finished = asyncio.Event()
        self._occlude = label_columns(self.labels, faults.occlude)
        self._transport: asyncio.DatagramTransport | None = None
        self._player: asyncio.Task[None] | None = None
        self._silent_until = 0.0
        self._reset = False
        self._models_changed = False
        self.port = 0

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> int:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Server(self), local_addr=(host, port)
        )
        self.port = int(self._transport.get_extra_info("sockname")[1])
        return self.port

    async def close(self) -> None:
        if self._player is not None:
            self._player.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._player
        if self._transport is not None:
            self._transport.close()

    def restart(self, down_s: float = 0.5) -> None:
        """Motive restarted: silent for ``down_s``, clients forgotten, frame counter reset."""
        self.say("restarting (frame counter reset)")
        self._silent_until = time.perf_counter() + down_s
        self.clients.clear()
        self._reset = True

    def rename(self, old: str, new: str) -> None:
        self.labels[self.labels.index(old)] = new
        self.say(f"label {old!r} renamed to {new!r}")
        self._models_changed = True  # flagged in every frame until the client asks again

    def on_command(self, data: bytes, addr: tuple[str, int]) -> None:
        if time.perf_counter() < self._silent_until or self._transport is None:
            return
        try:
            message_id, _ = decode_message(data)
        except RemoteProtocolError:
            return
        if message_id == NAT_CONNECT:
            self.clients.add(addr)
            info = encode_server_info("Motive (facestream emulate)", (3, 1, 0, 0),
                                      (self.version[0], self.version[1], 0, 0))
            self._transport.sendto(encode_message(NAT_SERVERINFO, info), addr)
            if self._player is None:
                self._player = asyncio.get_running_loop().create_task(self._play())
        elif message_id == NAT_REQUEST_MODELDEF:
            self._models_changed = False
            sets = [MarkerSetDescription(SET_NAME, tuple(self.labels)),
                    MarkerSetDescription("all", tuple(self.labels))]
            self._transport.sendto(
                encode_message(NAT_MODELDEF, encode_model_def(sets, self.version)), addr
            )

    async def _play(self) -> None:
        take = self.take
        period_s = 1.0 / (take.rate_hz * self.speed)
        t_start = time.perf_counter()
        number = 0
        position = 0
        restarted = False
        while True:
            if position >= take.n_frames:
                if not self.loop:
                    break
                position = 0
            if self._reset:
                self._reset, number = False, 0
            if not self.clients:  # Motive sends unicast frames to its clients only
                await asyncio.sleep(0.01)
                t_start = time.perf_counter() - number * period_s
                continue
            delay = t_start + number * period_s - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            number += 1
            frame = take.positions_mm[position].astype(np.float64)
            position += 1
            if self._occlude:
                frame[self._occlude] = np.nan
            drop = self.faults.drop_every
            if not (drop and number % drop == 0):
                self._send_frame(number, frame)
            after = self.faults.restart_after_s
            if after and not restarted and time.perf_counter() - t_start >= after:
                restarted = True
                self.restart()
        self.say(f"end of take: {self.frames_sent} frames sent")
        self.finished.set()

    def _send_frame(self, number: int, frame: np.ndarray) -> None:
        if self._transport is None or not self.clients:
            return
        occluded = np.isnan(frame).any(axis=1).tolist()
        labeled = [(0x10000 | (j + 1), [0.0, 0.0, 0.0] if occ else xyz, occ)
                   for j, (xyz, occ) in enumerate(zip(frame.tolist(), occluded, strict=True))]
        payload = encode_frame(number, (number - 1) / self.take.rate_hz,
                               [(SET_NAME, frame), ("all", frame)], labeled, self.version,
                               models_changed=self._models_changed)
        datagram = encode_message(NAT_FRAMEOFDATA, payload)
        for addr in list(self.clients):
            self._transport.sendto(datagram, addr)
        self.frames_sent += 1
