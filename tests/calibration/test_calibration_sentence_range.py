"""calibration.matrix.parse_sentence_range: the one parser of sentence ranges.

Both of its uses: sorted numbers (calibrate, compare, render) and the order
as written with "all" and the session's size as the upper bound (stream-log,
whose tests of its former own parser moved here).
"""

from __future__ import annotations

import pytest
from facestream.calibration.matrix import SentenceRangeError, parse_sentence_range


def test_sorted_by_default_and_in_written_order_on_request() -> None:
    assert parse_sentence_range("5,1-2,2") == (1, 2, 5)
    assert parse_sentence_range("5,1-2,2", keep_order=True) == (5, 1, 2)


def test_stream_log_ranges_within_a_session_of_four() -> None:
    assert parse_sentence_range("all", n_sentences=4, keep_order=True) == (1, 2, 3, 4)
    assert parse_sentence_range("2-3", n_sentences=4, keep_order=True) == (2, 3)
    assert parse_sentence_range("1,3-4,3", n_sentences=4, keep_order=True) == (1, 3, 4)
    with pytest.raises(SentenceRangeError, match=r"31-50 is outside 1\.\.4"):
        parse_sentence_range("31-50", n_sentences=4)
    with pytest.raises(SentenceRangeError, match="cannot read 'x'"):
        parse_sentence_range("x", n_sentences=4)
    with pytest.raises(SentenceRangeError, match="3-1 is descending"):
        parse_sentence_range("3-1", n_sentences=4)


def test_the_upper_bound_is_inclusive() -> None:
    assert parse_sentence_range("4", n_sentences=4) == (4,)
    with pytest.raises(SentenceRangeError, match="outside"):
        parse_sentence_range("1,5", n_sentences=4)


def test_all_needs_the_session_size() -> None:
    assert parse_sentence_range(" ALL ", n_sentences=2) == (1, 2)
    with pytest.raises(SentenceRangeError, match="needs the session's sentence count"):
        parse_sentence_range("all")
    with pytest.raises(SentenceRangeError, match="no sentences"):
        parse_sentence_range("all", n_sentences=0)


def test_empty_and_zero_are_refused() -> None:
    with pytest.raises(SentenceRangeError, match="empty"):
        parse_sentence_range("", n_sentences=4)
    with pytest.raises(SentenceRangeError, match="start at 1"):
        parse_sentence_range("0-2")
