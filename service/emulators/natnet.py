"""A loopback NatNet server (Motive) that plays a take, unicast to its clients.

It answers ``NAT_CONNECT`` with ``NAT_SERVERINFO`` (NatNet 3.1 or 4.1, as
asked), ``NAT_REQUEST_MODELDEF`` with one marker set (``Face``, the take's
labels) plus Motive's ``all`` set, and sends ``NAT_FRAMEOFDATA`` (metres, the
marker set and the labelled markers with the occluded bit) at the take's rate
times ``speed`` to every client that connected, from the first connect on.
Faults (:class:`facestream.service.emulators.player.Faults`): drop every
n-th frame, occlude one label (NaN in the marker set, the occluded bit in
the labelled markers), mm instead of metres, restart (silence for a while,
clients forgotten, frame counter reset), disconnect (clients forgotten: they
must connect again), rename a label (the marker set changes). With ``asset``
(4.1+) the face is an asset (a trained markerset: its markers named in the
model definition, streamed as labelled markers only) instead of a marker
set. ``capture_s`` sets the frames' *recording* bit for a while, as Motive
does while it records a take.
"""

from __future__ import annotations

import asyncio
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
from facestream.service.emulators.player import NO_FAULTS, Faults, TakePlayer
from facestream.service.emulators.session_frames import EmulatedTake
from numpy.typing import NDArray

__all__ = ["NatNetEmulator"]

SET_NAME = "Face"
ASSET_ID = 1  # the face's model id in its labelled markers' ids


class _Server(asyncio.DatagramProtocol):
    def __init__(self, emulator: NatNetEmulator) -> None:
        self.emulator = emulator

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.emulator.on_command(data, addr)


class NatNetEmulator:
    """Play a take as Motive on 127.0.0.1 (options as for :class:`QtmEmulator`)."""

    wrong_unit_scale = 1e3  # mm where Motive sends metres

    def __init__(
        self,
        take: EmulatedTake,
        *,
        version: tuple[int, int] = (4, 1),
        speed: float = 1.0,
        loop: bool = False,
        faults: Faults = NO_FAULTS,
        capture_s: tuple[float, float] | None = None,
        asset: bool = False,
        say: Callable[[str], None] = lambda _: None,
    ) -> None:
        if asset and version < (4, 1):
            raise ValueError("an asset needs NatNet 4.1 or later")
        self.asset = asset
        self.capture_s = capture_s
        self._t_first: float | None = None
        self._recording = False
        self.player = TakePlayer(take, speed=speed, loop=loop, faults=faults, say=say)
        self.take = take
        self.labels = list(take.labels)
        self.version = version
        self.say = say
        self.clients: set[tuple[str, int]] = set()
        self.finished = self.player.finished
        self._transport: asyncio.DatagramTransport | None = None
        self._silent_until = 0.0
        self._models_changed = False
        self.port = 0

    @property
    def frames_sent(self) -> int:
        return self.player.frames_sent

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> int:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Server(self), local_addr=(host, port)
        )
        self.port = int(self._transport.get_extra_info("sockname")[1])
        return self.port

    async def close(self) -> None:
        await self.player.close()
        if self._transport is not None:
            self._transport.close()

    async def restart(self, down_s: float = 0.5) -> None:
        """Motive restarted: silent for ``down_s``, clients forgotten, frame counter reset."""
        self.say("restarting (frame counter reset)")
        self._silent_until = time.perf_counter() + down_s
        self.clients.clear()
        self.player.reset_counter()

    async def disconnect(self) -> None:
        """The network went away: every client is forgotten and must connect again."""
        self.say(f"disconnecting {len(self.clients)} client(s)")
        self.clients.clear()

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
            info = encode_server_info(
                "Motive (facestream emulate)",
                (3, 1, 0, 0),
                (self.version[0], self.version[1], 0, 0),
            )
            self._transport.sendto(encode_message(NAT_SERVERINFO, info), addr)
            self.player.start(self)
        elif message_id == NAT_REQUEST_MODELDEF:
            self._models_changed = False
            labels = tuple(self.labels)
            sets = [MarkerSetDescription("all", labels)]
            if not self.asset:
                sets.insert(0, MarkerSetDescription(SET_NAME, labels))
            assets = [(SET_NAME, ASSET_ID, labels)] if self.asset else []
            self._transport.sendto(
                encode_message(NAT_MODELDEF, encode_model_def(sets, self.version, assets)), addr
            )

    def listening(self) -> bool:
        # Motive sends unicast frames to the clients that connected only.
        return bool(self.clients) and self._transport is not None

    def end_of_take(self) -> None:
        pass

    def _recording_now(self) -> bool:
        """The recording bit: on from ``capture_s[0]`` to ``capture_s[1]`` after the first frame."""
        now = time.perf_counter()
        if self._t_first is None:
            self._t_first = now
        if self.capture_s is None:
            return False
        start_s, stop_s = self.capture_s
        recording = start_s <= now - self._t_first < stop_s
        if recording != self._recording:
            self._recording = recording
            self.say(f"recording {'started' if recording else 'stopped'}")
        return recording

    def send_frame(self, number: int, timestamp_us: int, positions_mm: NDArray[np.float32]) -> bool:
        if self._transport is None or not self.clients:
            return False
        frame = positions_mm.astype(np.float64)
        missing = np.asarray(np.isnan(frame).any(axis=1), dtype=np.bool_)
        # An occluded labelled marker: the bit set, the position zeros.
        positions = np.where(missing[:, None], 0.0, frame).tolist()
        labeled = [
            (ASSET_ID << 16 | (j + 1), xyz, occ)
            for j, (xyz, occ) in enumerate(zip(positions, missing.tolist(), strict=True))
        ]
        payload = encode_frame(
            number,
            (number - 1) / self.take.rate_hz,
            [("all", frame)] if self.asset else [(SET_NAME, frame), ("all", frame)],
            labeled,
            self.version,
            models_changed=self._models_changed,
            recording=self._recording_now(),
        )
        datagram = encode_message(NAT_FRAMEOFDATA, payload)
        for addr in list(self.clients):
            self._transport.sendto(datagram, addr)
        return True
