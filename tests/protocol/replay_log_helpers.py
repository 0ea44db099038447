"""Reading replay-log bytes in chunks, whole and cut short, for the replay-log tests."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from itertools import accumulate

from facestream.protocol.replay_log import CorruptRecord, LogDecoder, LogEnd


def read(data: bytes, chunk: int = 1 << 16) -> tuple[list, LogEnd]:
    """Every event of ``data`` fed ``chunk`` bytes at a time, and the decoder's end report."""
    dec = LogDecoder()
    events: list = []
    for i in range(0, len(data), chunk):
        dec.feed(data[i : i + chunk])
        events.extend(dec.events())
    end = dec.close()
    events.extend(dec.events())
    return events, end


def ends_of(head_bytes: bytes, encoded: Iterable[bytes]) -> list[int]:
    """Byte offsets where the header and then each encoded record end."""
    return list(accumulate((len(b) for b in encoded), initial=len(head_bytes)))


def read_every_cut(
    log: bytes, ends: list[int], step: int
) -> Iterator[tuple[int, list, LogEnd, int]]:
    """Read ``log`` cut at every ``step``-th byte after its header (:func:`ends_of` gives ``ends``).

    Checks what holds for every cut: the decoder says the log is truncated
    exactly where the cut is not at a record's end, and reports no damage.
    Yields the cut, its events, its end report and how many records lie
    wholly before it.
    """
    for cut in range(ends[0], len(log) + 1, step):
        events, end = read(log[:cut], 64)
        assert end.truncated == (cut not in ends), cut
        assert not any(isinstance(e, CorruptRecord) for e in events), cut
        yield cut, events, end, sum(1 for e in ends[1:] if e <= cut)
