"""The one playing loop every emulated device shares: timing, looping and faults.

A :class:`TakePlayer` plays an :class:`EmulatedTake` at its rate times
``speed`` into a :class:`Device` (the QTM, NatNet, serial and UDP emulators).
Frame numbers start at 1 and the device time (µs) is
``(number - 1) / rate``: a frame's number and timestamp say where it is in
the take. The player owns what every device does alike, so each exists once:

* the schedule: absolute deadlines from the start, no drift; while the
  device has nobody to send to (:meth:`Device.listening` is False) the clock
  waits, so no frame is numbered for nobody;
* ``loop``: start the take over at its end (the frame numbers run on);
* the faults (:class:`Faults`): drop every n-th frame (its number is used
  up), occlude one label throughout, send the wrong unit, and, once each,
  restart the device (:meth:`Device.restart`: the device goes down in its own
  way and the player's counter and take start again at frame 1) and
  disconnect it (:meth:`Device.disconnect`: the counter runs on).

A device's own restart (a test calls it directly) resets the counter through
:meth:`TakePlayer.reset_counter`.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from facestream.service.emulators.session_frames import EmulatedTake, label_columns
from numpy.typing import NDArray

__all__ = ["NO_FAULTS", "Device", "Faults", "TakePlayer"]


@dataclass(frozen=True)
class Faults:
    """Faults to inject.

    Parameters
    ----------
    drop_every : int
        Leave out every n-th frame (0 = none); frame numbers still advance.
    occlude : str
        A label sent as missing in every frame ("" = none).
    restart_after_s : float
        Restart the device once this long after streaming began (0 = never).
    disconnect_after_s : float
        Disconnect once this long after streaming began (0 = never).
    wrong_units : bool
        Send the other unit: metres where mm are expected (QTM, serial,
        UDP), mm where metres are (NatNet).
    """

    drop_every: int = 0
    occlude: str = ""
    restart_after_s: float = 0.0
    disconnect_after_s: float = 0.0
    wrong_units: bool = False


NO_FAULTS = Faults()


class Device(Protocol):
    """What the player plays into."""

    wrong_unit_scale: float
    """Factor from mm to the wrong unit (``Faults.wrong_units``)."""

    def listening(self) -> bool:
        """Whether anybody would get a frame now (the schedule waits while not)."""
        ...

    def send_frame(self, number: int, timestamp_us: int, positions_mm: NDArray[np.float32]) -> bool:
        """Send one frame (positions in mm, NaN = missing); True if it went out."""
        ...

    async def restart(self) -> None:
        """Go down and come back as a restarted device (and reset the counter)."""
        ...

    async def disconnect(self) -> None:
        """Drop the connection(s) as a pulled cable would."""
        ...

    def end_of_take(self) -> None:
        """The take ended (and does not loop)."""
        ...


class TakePlayer:
    """Play a take into a device.

    Parameters
    ----------
    take : EmulatedTake
    speed : float
        Playback speed factor (> 0).
    loop : bool
        Start over at the end.
    faults : Faults
    say : callable
        Operator messages.

    Raises
    ------
    ValueError
        A speed that is not > 0, or an occluded label the take lacks.
    """

    def __init__(
        self,
        take: EmulatedTake,
        *,
        speed: float = 1.0,
        loop: bool = False,
        faults: Faults = NO_FAULTS,
        say: Callable[[str], None] = lambda _: None,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.take = take
        self.speed = speed
        self.loop = loop
        self.faults = faults
        self.say = say
        self.frames_sent = 0
        self.finished = asyncio.Event()
        self.error: BaseException | None = None  # what stopped the take, if it failed
        self._occlude = label_columns(list(take.labels), faults.occlude)
        self._reset = False
        self._task: asyncio.Task[None] | None = None

    @property
    def started(self) -> bool:
        return self._task is not None

    def start(self, device: Device) -> None:
        """Start playing (once; later calls do nothing)."""
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._play(device))

    async def close(self) -> None:
        task, self._task = self._task, None
        if task is not None and task is not asyncio.current_task():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    def reset_counter(self) -> None:
        """The device restarted: the next frame is number 1 of the take again."""
        self._reset = True

    async def _play(self, device: Device) -> None:
        # However the take ends, whoever waits on ``finished`` is woken: a
        # failed send (the client's socket gone) must not leave it hanging.
        try:
            await self._play_take(device)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # reported to the waiter, who says it
            self.error = exc
        finally:
            self.finished.set()

    async def _play_take(self, device: Device) -> None:
        take = self.take
        faults = self.faults
        period_s = 1.0 / (take.rate_hz * self.speed)
        scale = device.wrong_unit_scale if faults.wrong_units else 1.0
        number = 0  # frames since the start or the last restart: the counter a device sends
        position = 0
        t_start = time.perf_counter()
        t_first: float | None = None  # the first frame's time: the timed faults count from it
        restarted = disconnected = False
        while True:
            if self._reset:
                self._reset, number, position = False, 0, 0
            if position >= take.n_frames:
                if not self.loop:
                    break
                position = 0
            if not device.listening():
                await asyncio.sleep(0.01)
                t_start = time.perf_counter() - number * period_s
                continue
            delay = t_start + number * period_s - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            number += 1
            if t_first is None:
                t_first = time.perf_counter()
            frame = take.positions_mm[position]
            position += 1
            if not (faults.drop_every and number % faults.drop_every == 0):
                if self._occlude or scale != 1.0:
                    frame = frame * np.float32(scale)
                    frame[self._occlude] = np.nan
                timestamp_us = round((number - 1) * 1e6 / take.rate_hz)
                if device.send_frame(number, timestamp_us, frame):
                    self.frames_sent += 1
            streamed_s = time.perf_counter() - t_first
            if faults.restart_after_s and not restarted and streamed_s >= faults.restart_after_s:
                restarted = True
                await device.restart()
            if (
                faults.disconnect_after_s
                and not disconnected
                and streamed_s >= faults.disconnect_after_s
            ):
                disconnected = True
                await device.disconnect()
        device.end_of_take()
        self.say(f"end of take: {self.frames_sent} frames sent")
