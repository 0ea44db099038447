"""The emulators' take player: a device that fails mid-take wakes the waiter with the error."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from facestream.service.emulators.player import TakePlayer
from facestream.service.emulators.session_frames import EmulatedTake


class _FailingDevice:
    wrong_unit_scale = 1e-3

    def __init__(self, fail_at: int) -> None:
        self.fail_at = fail_at
        self.sent: list[int] = []

    def listening(self) -> bool:
        return True

    def send_frame(self, number, timestamp_us, positions_mm) -> bool:
        if number == self.fail_at:
            raise ConnectionResetError(104, "Connection reset by peer")
        self.sent.append(number)
        return True

    async def restart(self) -> None: ...

    async def disconnect(self) -> None: ...

    def end_of_take(self) -> None: ...


@pytest.mark.asyncio
async def test_a_failing_device_sets_finished_and_keeps_the_error() -> None:
    take = EmulatedTake(("A", "B", "C"), np.zeros((50, 3, 3), dtype=np.float32), 120.0)
    said: list[str] = []
    player = TakePlayer(take, speed=10.0, say=said.append)
    device = _FailingDevice(fail_at=5)
    player.start(device)
    await asyncio.wait_for(player.finished.wait(), timeout=5.0)  # was: waited for ever
    assert isinstance(player.error, ConnectionResetError)
    assert device.sent == [1, 2, 3, 4]
    await player.close()
