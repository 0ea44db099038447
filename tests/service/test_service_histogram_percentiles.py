"""One percentile rule for latency histograms: the status line's and the web console's."""

from __future__ import annotations

import math

import numpy as np
from facestream.service.status import LatencyRecorder, histogram_percentiles


def test_the_session_and_a_window_use_the_same_rule() -> None:
    rng = np.random.default_rng(5)
    rec = LatencyRecorder()
    first = rng.integers(50_000, 400_000, size=500)  # ns
    rec.add_many_ns(1_000_000, 1_000_000 - first)
    before = rec.session_values().copy()
    second = rng.integers(1_000_000, 2_000_000, size=300)
    rec.add_many_ns(3_000_000, 3_000_000 - second)
    window = rec.session_values() - before
    p50, p99 = histogram_percentiles(window, max_us=rec.max_us)
    us = np.sort(second / 1000.0)
    # Upper bin edges of the ranked samples (1-µs bins).
    assert p50 == math.floor(us[math.ceil(0.5 * 300) - 1]) + 1
    assert p99 == min(math.floor(us[math.ceil(0.99 * 300) - 1]) + 1, rec.max_us)
    assert rec.session_percentiles() == histogram_percentiles(
        rec.session_values(), max_us=rec.max_us
    )
    assert all(math.isnan(v) for v in histogram_percentiles(window * 0))
