"""FrameSequenceTracker: a table of frame-number sequences and the events they give."""

from __future__ import annotations

import pytest
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.sequence import FrameSequenceTracker, SequenceEvent, SequenceEventKind

K = SequenceEventKind
TOP = 2**32 - 1

CASES = [
    ("continuous", [5, 6, 7, 8], [None, None, None, None]),
    ("gap", [5, 6, 9], [None, None, SequenceEvent(K.GAP, 9, 6, 2)]),
    ("repeat", [5, 5, 6], [None, SequenceEvent(K.REPEAT, 5, 5), None]),
    ("wrap", [TOP - 1, TOP, 0, 1], [None, None, SequenceEvent(K.WRAP, 0, TOP, 0, True), None]),
    ("gap across wrap", [TOP - 1, 2], [None, SequenceEvent(K.GAP, 2, TOP - 1, 3, True)]),
    (
        "late datagram",
        [10, 12, 11, 13],
        [None, SequenceEvent(K.GAP, 12, 10, 1), SequenceEvent(K.OUT_OF_ORDER, 11, 12), None],
    ),
    ("reset to zero", [500, 501, 0, 1], [None, None, SequenceEvent(K.RESET, 0, 501), None]),
    ("reset small jump to 1", [4, 1, 2], [None, SequenceEvent(K.RESET, 1, 4), None]),
    ("big backward jump", [10_000, 200], [None, SequenceEvent(K.RESET, 200, 10_000)]),
    (
        "huge forward jump reads as backward",
        [5, 2**31 + 10],
        [None, SequenceEvent(K.RESET, 2**31 + 10, 5)],
    ),
]


@pytest.mark.parametrize(("numbers", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_sequences(numbers: list[int], expected: list) -> None:
    tracker = FrameSequenceTracker()
    assert [tracker.observe(n) for n in numbers] == expected


def test_counters() -> None:
    t = FrameSequenceTracker()
    # wrap, gap of 2, repeat, late, ok, gap of 95, reset
    for n in [TOP - 1, TOP, 0, 3, 3, 2, 4, 100, 1]:
        t.observe(n)
    assert t.frames == 9
    assert (t.gaps, t.missing_frames) == (2, 97)
    assert (t.repeats, t.out_of_order, t.wraps, t.resets) == (1, 1, 1, 1)
    assert t.last_frame_number == 1


def test_forget_previous() -> None:
    t = FrameSequenceTracker()
    t.observe(10)
    t.reset()
    assert t.observe(3) is None


def test_options_and_range() -> None:
    t = FrameSequenceTracker(reorder_window=0)
    t.observe(10)
    assert t.observe(9) == SequenceEvent(K.RESET, 9, 10)
    with pytest.raises(LocalProtocolError, match="outside u32"):
        t.observe(2**32)
    with pytest.raises(LocalProtocolError, match="reorder_window"):
        FrameSequenceTracker(reorder_window=-1)
