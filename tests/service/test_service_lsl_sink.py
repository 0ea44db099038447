"""LslSink's live path: a frame at a time gives the very samples and stamps a batch gives.

The sink has a scalar path for a batch of one frame (the live case) beside
the array path; these tests drive both with the same frames and the same
clocks (pinned, so that the stamps can be compared exactly) and compare
what reaches the outlets, with fake outlets that keep what ``push_chunk``
was given. The start of a stream, held back while the clock estimate
settles, is tested on its own (the other tests hold nothing back).
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
import pytest
from facestream.service import lsl_output
from facestream.service.lsl_metadata import INFO_CHANNELS
from facestream.service.lsl_output import LslSink
from facestream.service.results import BatchResult

pytest.importorskip("pylsl")

N_MARKERS = 4
K = 2
PERIOD_US = 5000  # 200 Hz


class FakeOutlet:
    """Keeps each push_chunk's rows and stamps; has no consumers."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.stamps: list[float] = []
        self.calls = 0

    def push_chunk(self, rows: Any, stamps: list[float]) -> None:
        rows = np.asarray(rows)
        assert rows.ndim == 2 and rows.shape[0] == len(stamps)  # one stamp per sample
        self.rows.extend(np.array(rows))  # a copy: the sink may reuse its buffers
        self.stamps.extend(stamps)
        self.calls += 1

    def have_consumers(self) -> bool:
        return False


def _sink(monkeypatch: pytest.MonkeyPatch, *, frame_info: bool = True,
          settle_s: float = 0.0) -> LslSink:
    labels = [f"M{m}_{a}" for m in range(N_MARKERS) for a in "xyz"]
    sink = LslSink(labels, 200.0, name="facestream-sink-test", model_id="t",
                   selected_markers=("M1", "M3"), frame_info=frame_info, settle_s=settle_s)
    sink.outlet = FakeOutlet()
    if frame_info:
        sink.info_outlet = FakeOutlet()
    # Pinned clocks: local_clock() - perf_counter is the same for every batch.
    sink._local_clock = lambda: 1000.0
    monkeypatch.setattr(lsl_output.time, "perf_counter_ns", lambda: 400_000_000_000)
    return sink


def _frames(n: int, seed: int = 0) -> BatchResult:
    rng = np.random.default_rng(seed)
    batch = BatchResult(n, N_MARKERS, K)
    batch.count = n
    batch.frame_numbers[:] = np.arange(n) + 7
    batch.device_times_us[:] = 1_000_000 + np.arange(n) * PERIOD_US
    batch.positions_mm[:] = rng.normal(0, 20, (n, N_MARKERS, 3))
    batch.flags[:] = rng.integers(0, 2, n)
    batch.n_missing[:] = rng.integers(0, 2, n)
    batch.head_pose[:, :3] = rng.normal(0, 5, (n, 3))
    batch.unobserved[:] = rng.integers(0, 2, (n, K)).astype(bool)
    return batch


def _one(batch: BatchResult, i: int) -> BatchResult:
    """Frame ``i`` of ``batch`` as a batch of its own (with spare capacity, as the pipeline's)."""
    one = BatchResult(4, N_MARKERS, K)
    one.count = 1
    for name in ("frame_numbers", "device_times_us", "flags", "positions_mm", "n_missing",
                 "head_pose", "unobserved"):
        getattr(one, name)[0] = getattr(batch, name)[i]
    return one


def _receive_ns(n: int) -> np.ndarray:
    # The transport's receive times: the device's period plus a loop's jitter.
    jitter = np.array([300, 2100, 50, 900, 4000, 10, 700, 1500] * 8)[:n]
    return (400_000_000_000 + np.arange(n) * PERIOD_US * 1000 + jitter * 1000).astype(np.int64)


@pytest.mark.parametrize("frame_info", [True, False])
def test_frames_one_at_a_time_reach_the_outlets_as_a_batch_does(
    monkeypatch: pytest.MonkeyPatch, frame_info: bool
) -> None:
    n = 40
    frames, recv = _frames(n), _receive_ns(n)
    batched = _sink(monkeypatch, frame_info=frame_info)
    batched.offer_batch(frames, recv)
    batched._push_queued()
    live = _sink(monkeypatch, frame_info=frame_info)
    for i in range(n):
        live.offer_batch(_one(frames, i), recv[i : i + 1])
        live._push_queued()  # one sample queued: the view path
    assert live.outlet.calls == n and batched.outlet.calls == 1
    assert live.sent == batched.sent == n and live.errors == batched.errors == 0
    np.testing.assert_array_equal(np.array(live.outlet.rows), np.array(batched.outlet.rows))
    assert live.outlet.stamps == batched.outlet.stamps  # bit for bit
    rows = np.array(live.outlet.rows)
    np.testing.assert_array_equal(rows[:, :-1], frames.positions_mm.reshape(n, -1)
                                  .astype(np.float32))
    # Once the least-delayed frame (the 6th) was seen, the stamps keep the
    # device's period, not the receive jitter (up to 4 ms here).
    np.testing.assert_allclose(np.diff(live.outlet.stamps[5:]), PERIOD_US * 1e-6, atol=1e-6)
    if frame_info:
        info = np.array(live.info_outlet.rows)
        np.testing.assert_array_equal(info, np.array(batched.info_outlet.rows))
        assert live.info_outlet.stamps == live.outlet.stamps
        assert info[:, INFO_CHANNELS.index("frame_number")].tolist() == list(range(7, 7 + n))
        np.testing.assert_array_equal(info[:, -K:], frames.unobserved[:n])
    else:
        assert live.info_outlet is None


def test_a_queue_of_several_live_frames_goes_out_in_one_chunk(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    n = 5
    frames, recv = _frames(n, seed=1), _receive_ns(n)
    sink = _sink(monkeypatch)
    for i in range(n):  # the loop was busy: five frames queued before the sink ran
        sink.offer_batch(_one(frames, i), recv[i : i + 1])
    sink._push_queued()
    assert sink.outlet.calls == sink.info_outlet.calls == 1 and sink.sent == n
    assert len(sink.outlet.rows) == len(sink.info_outlet.rows) == n
    assert sink.info_outlet.stamps == sink.outlet.stamps
    assert [r[0] for r in sink.info_outlet.rows] == list(range(7, 7 + n))


def test_a_failing_outlet_counts_the_frames_and_keeps_the_reason(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    sink = _sink(monkeypatch)

    def refuse(rows: Any, stamps: list[float]) -> None:
        raise RuntimeError("the outlet is gone")

    sink.outlet.push_chunk = refuse
    sink.offer_batch(_one(_frames(1), 0), _receive_ns(1))
    sink._push_queued()
    assert (sink.sent, sink.errors) == (0, 1)
    assert "RuntimeError: the outlet is gone" in sink.status().note


def _late_start(n: int) -> np.ndarray:
    # The first frames of a run arrive late (25, 16, 8 ms: the loop was
    # starting its tasks), then with a little jitter.
    delay_us = np.array([300, 700, 50, 900, 200, 10, 600, 400] * (n // 8 + 1))[:n]
    delay_us[:3] = [25_000, 16_000, 8_000]
    return (400_000_000_000 + (np.arange(n) * PERIOD_US + delay_us) * 1000).astype(np.int64)


def _play(sink: LslSink, frames: BatchResult, recv: np.ndarray, n: int) -> None:
    for i in range(n):
        sink.offer_batch(_one(frames, i), recv[i : i + 1])
        sink._push_queued()
    asyncio.run(sink.drain())


@pytest.mark.parametrize("n", [120, 20])  # past the settling time, and a stream shorter than it
def test_a_late_start_is_stamped_at_the_devices_intervals(
    monkeypatch: pytest.MonkeyPatch, n: int
) -> None:
    frames, recv = _frames(n, seed=2), _late_start(n)
    sink = _sink(monkeypatch, settle_s=0.25)  # 50 frames at 200 Hz
    _play(sink, frames, recv, n)
    assert sink.sent == n and len(sink.outlet.stamps) == len(sink.info_outlet.stamps) == n
    stamps = np.asarray(sink.outlet.stamps)
    np.testing.assert_allclose(np.diff(stamps), PERIOD_US * 1e-6, atol=1e-6)
    host_recv_s = 1000.0 - 400.0 + recv * 1e-9  # the pinned local_clock() - perf_counter
    assert np.all(stamps <= host_recv_s + 1e-9)  # never after the frame was received
    assert sink.info_outlet.stamps == sink.outlet.stamps
    assert [r[0] for r in sink.info_outlet.rows] == list(range(7, 7 + n))

    # Stamped at once instead, the first intervals are squeezed together.
    eager = _sink(monkeypatch)
    _play(eager, frames, recv, n)
    squeezed = np.diff(np.asarray(eager.outlet.stamps))[:3]
    assert np.all(squeezed < 0.5 * PERIOD_US * 1e-6), squeezed


def test_a_batch_that_spans_the_settling_time_is_stamped_as_live_frames_are(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    n = 120
    frames, recv = _frames(n, seed=3), _late_start(n)
    live = _sink(monkeypatch, settle_s=0.25)
    _play(live, frames, recv, n)
    batched = _sink(monkeypatch, settle_s=0.25)
    batched.offer_batch(frames, recv)
    asyncio.run(batched.drain())
    assert batched.outlet.stamps == live.outlet.stamps
    np.testing.assert_array_equal(np.array(batched.outlet.rows), np.array(live.outlet.rows))


def test_a_few_frames_and_a_pause_are_held_no_longer_than_the_settling_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    sink = _sink(monkeypatch, settle_s=0.25)
    frames, recv = _frames(3, seed=4), _late_start(3)

    async def main() -> tuple[int, int, float]:
        task = asyncio.create_task(sink.run())
        t0 = time.monotonic()
        for i in range(3):  # then the device pauses
            sink.offer_batch(_one(frames, i), recv[i : i + 1])
        await asyncio.sleep(0.05)
        early = sink.sent
        while sink.sent < 3 and time.monotonic() - t0 < 5:
            await asyncio.sleep(0.01)
        task.cancel()
        return early, sink.sent, time.monotonic() - t0

    early, sent, waited_s = asyncio.run(main())
    assert (early, sent) == (0, 3)
    assert 0.2 <= waited_s < 1.0
    np.testing.assert_allclose(np.diff(sink.outlet.stamps), PERIOD_US * 1e-6, atol=1e-6)
