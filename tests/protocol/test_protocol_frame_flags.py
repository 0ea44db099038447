"""The scalar wire flag of one frame is the batch rule's value for it."""

from __future__ import annotations

import numpy as np
from facestream.protocol.frame_flags import wire_flag, wire_flags
from hypothesis import given
from hypothesis import strategies as st

_FLAGS = st.integers(min_value=0, max_value=(1 << 31) - 1)
_MISSING = st.integers(min_value=-5, max_value=10_000)


@given(st.lists(st.tuples(_FLAGS, _MISSING), min_size=1, max_size=20))
def test_wire_flag_equals_wire_flags_frame_by_frame(frames: list[tuple[int, int]]) -> None:
    flags, missing = zip(*frames, strict=True)
    batch = wire_flags(np.array(flags), np.array(missing))
    assert [wire_flag(f, m) for f, m in frames] == batch.tolist()
    assert all(0 <= v < 1 << 16 for v in batch.tolist())  # state bits and a count <= 255
