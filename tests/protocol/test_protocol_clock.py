"""CaptureClock: the batch form is the scalar form N times; never in the future."""

from __future__ import annotations

import doctest

import facestream.protocol.clock as clock_module
import numpy as np
import pytest
from facestream.protocol.clock import CaptureClock
from facestream.protocol.errors import LocalProtocolError
from hypothesis import given, settings
from hypothesis import strategies as st

NOW = 1_700_000_000.0

# Device times that advance by about a frame (with jitter, resets and jumps),
# each received with its own delay.
steps = st.lists(
    st.tuples(
        st.one_of(st.integers(8000, 8700), st.integers(-10**7, 10**7)),  # device step, µs
        st.floats(0.0, 0.02),  # transport delay, s
    ),
    min_size=1,
    max_size=60,
)


def _frames(start_us: int, draws: list[tuple[int, float]]) -> tuple[list[int], list[float]]:
    times, nows = [], []
    t, now = start_us, NOW
    for step_us, delay_s in draws:
        t = max(0, t + step_us)
        now += abs(step_us) * 1e-6 + delay_s
        times.append(t)
        nows.append(now)
    return times, nows


@settings(max_examples=200)
@given(st.integers(0, 2**40), steps, st.integers(1, 8))
def test_batches_equal_scalar_calls(start_us: int, draws, batch: int) -> None:
    times, nows = _frames(start_us, draws)
    many = CaptureClock()
    for i in range(0, len(times), batch):
        # A batch is received at one moment: the scalar calls get the same now.
        now = nows[i + min(batch, len(times) - i) - 1]
        chunk = times[i : i + batch]
        ref = CaptureClock()
        ref.restore(many.snapshot())
        scalar = [ref.capture_time_s(t, now) for t in chunk]
        array = many.capture_times_s(np.array(chunk, dtype=np.uint64), now)
        assert array.dtype == np.float64 and array.tolist() == scalar  # bit for bit


@settings(max_examples=200)
@given(st.integers(0, 2**40), steps)
def test_never_in_the_future(start_us: int, draws) -> None:
    times, nows = _frames(start_us, draws)
    clock = CaptureClock()
    for t, now in zip(times, nows, strict=True):
        assert clock.capture_time_s(t, now) <= now
    assert (clock.capture_times_s(times, nows[-1]) <= nows[-1]).all()


@given(st.integers(0, 2**40), steps, steps)
def test_snapshot_and_restore_round_trip(start_us: int, before, after) -> None:
    clock = CaptureClock()
    times, nows = _frames(start_us, before)
    clock.capture_times_s(times, nows[-1])
    state = clock.snapshot()
    later, later_nows = _frames(times[-1], after)
    first = [clock.capture_time_s(t, n) for t, n in zip(later, later_nows, strict=True)]
    clock.restore(state)
    again = [clock.capture_time_s(t, n) for t, n in zip(later, later_nows, strict=True)]
    assert again == first
    other = CaptureClock()
    other.restore(state)
    assert [other.capture_time_s(t, n) for t, n in zip(later, later_nows, strict=True)] == first


def test_offset_follows_the_fastest_frame_and_slews_up() -> None:
    clock = CaptureClock()
    assert clock.capture_time_s(1_000_000, NOW) == NOW  # the first frame sets the offset
    # 8333 µs later on the device but received 5 ms late: the offset holds
    # (plus 10 µs of slew), so the capture time is not pulled late.
    t = clock.capture_time_s(1_008_333, NOW + 0.013333)
    assert t == pytest.approx(NOW + 0.008333 + 1e-5, abs=1e-9)
    # A device clock jump of 10 s re-bases the offset on that frame.
    assert clock.capture_time_s(1_008_333 - 10_000_000, NOW + 0.02) == pytest.approx(NOW + 0.02)


def test_bad_input_and_bad_state() -> None:
    clock = CaptureClock()
    assert clock.capture_times_s([], NOW).shape == (0,)
    with pytest.raises(LocalProtocolError, match="1-D integer array"):
        clock.capture_times_s([1.5, 2.5], NOW)
    with pytest.raises(LocalProtocolError, match="needs a CaptureClock.snapshot"):
        clock.restore(3.0)
    state = clock.snapshot()
    with pytest.raises(AttributeError, match="cannot assign"):
        state.offset_s = 1.0  # type: ignore[attr-defined]


def test_docstring_examples() -> None:
    assert doctest.testmod(clock_module).failed == 0
