"""DriftClock: device times onto a host clock, with the device's jitter, not the host's."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.clock import DriftClock
from facestream.protocol.errors import LocalProtocolError

RATE_HZ = 120.0


def _session(seconds: float, *, drift_ppm: float, seed: int = 1, stall_every: int = 0):
    """A 120 Hz device seen by a busy host: (device_times_us, receive_s, true_host_s).

    The host clock runs ``drift_ppm`` fast against the device's; each frame
    takes 0.3 ms plus an exponential delay (mean 2 ms, up to tens of ms), and
    every ``stall_every``-th frame waits 40 ms, with the frames behind it
    arriving in the same wake-up (one receive time for a batch).
    """
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE_HZ)
    device_us = np.round(np.arange(n) * 1e6 / RATE_HZ).astype(np.int64) + 5_000_000_000
    true_host_s = 1000.0 + (device_us - device_us[0]) * 1e-6 * (1 + drift_ppm * 1e-6)
    receive_s = true_host_s + 0.0003 + rng.exponential(0.002, n)
    if stall_every:
        for i in range(stall_every, n, stall_every):
            hold = true_host_s[i] + 0.040
            j = i
            while j < n and receive_s[j] < hold:
                receive_s[j] = hold
                j += 1
    return device_us, receive_s, true_host_s


def _map(clock: DriftClock, device_us, receive_s):
    out = np.empty(len(device_us))
    i = 0
    while i < len(device_us):  # frames that share a receive time arrive as one batch
        j = i + 1
        while j < len(device_us) and receive_s[j] == receive_s[i]:
            j += 1
        out[i:j] = clock.host_times_s(device_us[i:j], receive_s[i])
        i = j
    return out


@pytest.mark.parametrize("drift_ppm", [0.0, 150.0, -80.0])
def test_the_host_jitter_is_removed_and_the_drift_is_found(drift_ppm: float) -> None:
    device_us, receive_s, true_host_s = _session(20.0, drift_ppm=drift_ppm, stall_every=97)
    mapped = _map(DriftClock(), device_us, receive_s)
    settled = slice(int(2 * RATE_HZ), None)
    error_s = mapped[settled] - (true_host_s[settled] + 0.0003)
    # Within 0.3 ms of capture + the least transit delay, after 2 s.
    assert np.max(np.abs(error_s)) < 0.3e-3, np.max(np.abs(error_s))
    expected_dt = (1 + drift_ppm * 1e-6) / RATE_HZ
    jitter_in = np.abs(np.diff(receive_s[settled]) - expected_dt)
    jitter_out = np.abs(np.diff(mapped[settled]) - np.diff(device_us[settled]) * 1e-6)
    assert np.percentile(jitter_in, 99) > 5e-3  # the input really is jittered
    assert np.percentile(jitter_out, 99) < 0.1e-3
    assert np.all(mapped <= receive_s)  # never after it was received


def test_the_drift_estimate_converges() -> None:
    device_us, receive_s, _ = _session(30.0, drift_ppm=200.0, seed=3)
    clock = DriftClock()
    _map(clock, device_us, receive_s)
    assert clock.drift_ppm == pytest.approx(200.0, abs=20.0)


def test_a_device_clock_reset_rebases_the_fit() -> None:
    device_us, receive_s, true_host_s = _session(6.0, drift_ppm=0.0, seed=5)
    half = len(device_us) // 2
    device_us[half:] -= device_us[half] - 1000  # the device restarted its clock
    clock = DriftClock()
    mapped = _map(clock, device_us, receive_s)
    after = slice(half + int(RATE_HZ), None)
    assert np.max(np.abs(mapped[after] - (true_host_s[after] + 0.0003))) < 0.5e-3


def test_frames_received_together_all_map_before_the_receive_time() -> None:
    clock = DriftClock()
    out = clock.host_times_s(np.array([0, 8333, 16667]), now_s=50.0)
    assert out.tolist() == [50.0, 50.0, 50.0]  # no history: the last is the least delayed
    assert clock.host_time_s(25_000, now_s=50.0084) == pytest.approx(50.008333)


def test_bad_arguments_are_the_callers_fault() -> None:
    with pytest.raises(LocalProtocolError, match="1-D integer array"):
        DriftClock().host_times_s(np.array([0.5, 1.5]), now_s=1.0)
    with pytest.raises(LocalProtocolError, match="block_s > 0"):
        DriftClock(block_s=0.0)


def test_a_slope_no_clock_has_is_not_taken_for_drift() -> None:
    # Device time running twice as fast as the host's (a replay at speed 2).
    clock = DriftClock()
    dev_us = np.round(np.arange(600) * 1e6 / RATE_HZ).astype(np.int64)
    recv_s = 10.0 + dev_us * 0.5e-6 + 0.001
    pairs = zip(dev_us.tolist(), recv_s.tolist(), strict=True)
    mapped = np.array([clock.host_time_s(d, r) for d, r in pairs])
    assert clock.drift_ppm == 0.0
    assert np.all(mapped <= recv_s)


def test_estimate_maps_an_earlier_frame_with_what_was_learned_since_and_changes_nothing() -> None:
    clock = DriftClock()
    assert np.isnan(clock.estimate_s(0))
    # The first frame arrived 25 ms late, the next ones 1 ms after capture.
    first = clock.host_time_s(0, now_s=100.025)
    assert first == pytest.approx(100.025)
    for i in range(1, 10):
        clock.host_time_s(i * 8333, now_s=100.001 + i * 8333e-6)
    state = (clock.offset_s, clock.drift_ppm)
    assert clock.estimate_s(0) == pytest.approx(100.001)  # not 100.025 any more
    assert clock.estimate_s(4 * 8333) == pytest.approx(100.001 + 4 * 8333e-6)
    assert (clock.offset_s, clock.drift_ppm) == state
    assert clock.host_time_s(10 * 8333, now_s=100.001 + 10 * 8333e-6) == pytest.approx(
        100.001 + 10 * 8333e-6
    )
