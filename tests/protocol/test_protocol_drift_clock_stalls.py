"""DriftClock under the faults a lab network has: a stall on the way, a late first frame.

LSL consumers and XDF readers take the stamps as capture times: a stall
must not move them (the frames were captured on time, they only arrived
late), a late first frame must not make them go backwards, and a stall
must not tilt the drift fit for the rest of the window.
"""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.clock import DriftClock

RATE_HZ = 120.0


def _stamp_errors_ms(delays_s: list[float]) -> tuple[np.ndarray, np.ndarray]:
    clock = DriftClock()
    stamps, errors = [], []
    for i, delay in enumerate(delays_s):
        dev_us = round(i * 1e6 / RATE_HZ)
        capture_s = 1000.0 + dev_us * 1e-6
        stamp = clock.host_time_s(dev_us, now_s=capture_s + delay)
        stamps.append(stamp)
        errors.append((stamp - capture_s) * 1e3)
    return np.array(stamps), np.array(errors)


def _stalled(n: int, at: int, stall_s: float) -> list[float]:
    delays = [0.001] * n
    for j in range(at, n):
        backlog = stall_s - (j - at) / RATE_HZ  # the held frames arrive in a burst
        if backlog <= 0:
            break
        delays[j] = backlog + 0.001
    return delays


def test_a_stall_keeps_the_stamps_of_the_held_frames_and_the_fit() -> None:
    n = int(40 * RATE_HZ)
    _, errors = _stamp_errors_ms(_stalled(n, at=600, stall_s=0.6))
    # 1 ms transit everywhere: during the stall, after it, and 30 s later.
    assert np.max(np.abs(errors - 1.0)) < 0.05, np.argmax(np.abs(errors - 1.0))


def test_a_late_first_frame_does_not_make_the_stamps_go_back() -> None:
    stamps, errors = _stamp_errors_ms([0.030] + [0.001] * int(5 * RATE_HZ))
    assert np.all(np.diff(stamps) >= 0)
    assert abs(errors[-1] - 1.0) < 0.05  # and the estimate recovers


def test_a_device_clock_that_stops_is_refitted_after_the_confirmation_time() -> None:
    clock = DriftClock()
    dev_us = [round(i * 1e6 / RATE_HZ) for i in range(int(5 * RATE_HZ))]
    for d in dev_us:
        clock.host_time_s(d, now_s=10.0 + d * 1e-6 + 0.001)
    # The device's clock now runs from 3 s behind (it stopped for 3 s): every
    # later frame is late by 3 s, for good. After LATE_CONFIRM_S the fit is
    # redone and the stamps follow the new relation.
    last = dev_us[-1]
    out = []
    for i in range(1, int(4 * RATE_HZ)):
        d = last + round(i * 1e6 / RATE_HZ)
        out.append(clock.host_time_s(d, now_s=13.0 + d * 1e-6 + 0.001) - (13.0 + d * 1e-6))
    assert abs(out[-1] - 0.001) < 0.2e-3


def test_a_reordered_frame_keeps_the_fit() -> None:
    clock = DriftClock()
    for i in range(int(5 * RATE_HZ)):
        dev_us = round(i * 1e6 / RATE_HZ)
        clock.host_time_s(dev_us, now_s=10.0 + dev_us * 1e-6 + 0.001)
    fit = clock._fit
    assert fit is not None
    # Frame n arrives after n + 1 (UDP reordering): one frame behind, not a device reset.
    n = int(5 * RATE_HZ) + 1
    late, early = round(n * 1e6 / RATE_HZ), round((n + 1) * 1e6 / RATE_HZ)
    clock.host_time_s(early, now_s=10.0 + early * 1e-6 + 0.001)
    clock.host_time_s(late, now_s=10.0 + early * 1e-6 + 0.0012)
    assert clock._fit is not None and clock.drift_ppm == pytest.approx(0.0, abs=5.0)
