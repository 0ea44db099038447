"""Replay of a recorded log as a source: the original timing, a speed factor, or flat out.

Records are dispatched at ``t0 + (rec_time - rec_t0) / speed`` on the loop
clock, each deadline computed from the start, never by chaining sleeps, so
errors cannot accumulate. Because the selector's timeout is rounded up to
whole milliseconds, the source sleeps until about 1 ms before the deadline
and then yields to the loop (``sleep(0)``) until the deadline has passed; the
dispatch error is recorded per record. ``speed=0`` dispatches as fast as
possible, in batches, and yields to the loop every few hundred records.

Record times come from a file and are not trusted. The gap between two
consecutive records must be between 0 and ``max_gap_s`` (one hour by
default); a record whose gap is outside that (a time that goes backwards, a
damaged or concatenated log, a CRC-valid time of 2**64 - 1 us) is played one
period after the previous record instead, the period being the median of the
log's regular gaps, and the timeline continues from there. The first such
record is reported once, with the count of the others, when playing starts
(:func:`schedule_records`). So no record makes the replay wait longer than
``max_gap_s / speed``, and none makes the records after it burst out.
"""

from __future__ import annotations

import asyncio
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass

from facestream.service.sources import PacketHandler, SourceSpec
from facestream.service.status import LatencyRecorder

__all__ = ["MAX_RECORD_GAP_S", "ReplaySchedule", "ReplaySource", "schedule_records"]

#: Time left between the end of the warm-up run and the deadline.
_WARM_MARGIN_S = 0.0002

#: The longest gap between consecutive records that a replay waits for (record time).
MAX_RECORD_GAP_S = 3600.0


@dataclass(frozen=True)
class ReplaySchedule:
    """When each record of a log is played, relative to the first one.

    Parameters
    ----------
    offsets_us : list of int, length n
        Play time of each record after the first, us of record time;
        non-decreasing, consecutive ones at most ``max_gap_us`` apart.
    period_us : float
        Median of the regular gaps (0 when there are none): what an
        irregular gap is replaced with, and the pause between laps.
    jumps : int
        Records whose gap to the previous record was irregular.
    first_jump : tuple of (int, int) or None
        ``(index, gap_us)`` of the first of them (index from 0).
    """

    offsets_us: list[int]
    period_us: float
    jumps: int
    first_jump: tuple[int, int] | None

    def describe_jumps(self, name: str) -> str | None:
        """The one line that reports the irregular gaps, or None when there are none."""
        if self.first_jump is None:
            return None
        index, gap_us = self.first_jump
        way = "ahead" if gap_us > 0 else "back"
        others = self.jumps - 1
        more = f" ({others} more such record{'s' if others > 1 else ''})" if others else ""
        return (
            f"{name}: record {index + 1} of {len(self.offsets_us)} jumps "
            f"{abs(gap_us) * 1e-6:.3g} s {way} in time; playing it one period "
            f"({self.period_us * 1e-3:.3g} ms) after the previous one{more}"
        )


def schedule_records(
    times_us: Sequence[int], *, max_gap_s: float = MAX_RECORD_GAP_S
) -> ReplaySchedule:
    """The play times of records stamped ``times_us``, irregular gaps replaced.

    Parameters
    ----------
    times_us : sequence of int, length n
        The records' receive times, us, in file order (any integers).
    max_gap_s : float
        Longest regular gap between consecutive records, s of record time.

    Returns
    -------
    ReplaySchedule

    Examples
    --------
    >>> s = schedule_records([0, 10, 20, 2**64 - 1, 40, 50])
    >>> s.offsets_us, s.jumps, s.first_jump
    ([0, 10, 20, 30, 40, 50], 2, (3, 18446744073709551595))
    """
    max_gap_us = max_gap_s * 1e6
    gaps = [b - a for a, b in zip(times_us, times_us[1:], strict=False)]
    regular = [g for g in gaps if 0 < g <= max_gap_us]
    period_us = float(statistics.median(regular)) if regular else 0.0
    step = round(period_us)
    offsets = [0] * len(times_us)
    offset = 0
    jumps = 0
    first_jump: tuple[int, int] | None = None
    for i, gap in enumerate(gaps, start=1):
        if not 0 <= gap <= max_gap_us:
            jumps += 1
            if first_jump is None:
                first_jump = (i, gap)
            gap = step
        offset += gap
        offsets[i] = offset
    return ReplaySchedule(offsets, period_us, jumps, first_jump)


class ReplaySource:
    """Play a replay log at its original timing, at a speed factor, or as fast as possible.

    Parameters
    ----------
    spec : SourceSpec
        Kind ``replay``; ``speed`` 0 = as fast as possible.
    handler : PacketHandler
        Receives the payloads, as the kind the log was recorded from.
    records : iterable of (int, bytes)
        ``(receive_time_us, payload)`` in file order.
    kind : str
        ``serial``, ``udp`` or ``osc``: the framing of the payloads.
    repeat : int
        Play the records this many times (benchmarks); the timeline continues.
    spin_s : float
        How long before a deadline to stop sleeping and start yielding.
    batch : int
        At speed 0, records dispatched between two yields to the loop.
    chunk : int
        At speed 0, records handed to the handler's ``on_batch`` at once:
        the pipeline's batch size.
    max_gap_s : float
        Longest gap between consecutive records that is played as recorded
        (s of record time); see the module docstring.
    """

    def __init__(
        self,
        spec: SourceSpec,
        handler: PacketHandler,
        records: list[tuple[int, bytes]],
        *,
        kind: str,
        repeat: int = 1,
        spin_s: float = 0.0015,
        batch: int = 256,
        chunk: int = 64,
        max_gap_s: float = MAX_RECORD_GAP_S,
    ) -> None:
        self.spec = spec
        self.handler = handler
        self.records = records
        self.kind = kind
        self.repeat = repeat
        self.spin_s = spin_s
        self.batch = batch
        self.chunk = max(1, int(chunk))
        self.max_gap_s = max_gap_s
        self.name = f"replay {spec.target}"
        self.timing_error = LatencyRecorder()  # dispatch - deadline, per record
        self.dispatched = 0
        self.done = asyncio.Event()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        on_data = self.handler.on_data
        kind = self.kind
        name = self.name
        records = self.records
        perf = time.perf_counter_ns
        speed = self.spec.speed
        schedule = None
        if records and speed != 0:
            schedule = schedule_records([t for t, _p in records], max_gap_s=self.max_gap_s)
            jumps = schedule.describe_jumps(name)
            if jumps is not None:  # before "playing", which stays the source's state
                self.handler.on_source_state(name, jumps)
        self.handler.on_source_state(name, f"{name}: playing at speed {speed:g}")
        if not records:
            self.done.set()
            return
        if speed == 0:
            batch = self.batch
            on_batch = self.handler.on_batch
            payloads = [payload for _t, payload in records]
            count = 0
            chunk = self.chunk
            for _ in range(self.repeat):
                # Chunks of `chunk` packets go through the pipeline as one
                # batch; the loop gets a turn every `batch` records.
                for start in range(0, len(payloads), chunk):
                    part = payloads[start : start + chunk]
                    on_batch(kind, part, perf(), name)
                    before = count
                    count += len(part)
                    if count // batch != before // batch:
                        await asyncio.sleep(0)
            self.dispatched = count
        else:
            assert schedule is not None
            offsets_us = schedule.offsets_us
            payloads = [payload for _t, payload in records]
            span_us = offsets_us[-1]
            period_us = schedule.period_us
            t0 = loop.time() + 0.002  # a little head room for the first deadline
            spin_s = self.spin_s
            clock = loop.time
            sleep = asyncio.sleep
            errors = self.timing_error
            # Warm the caches just before each deadline (see Ingest.warm).
            warm = self.handler.warm
            warm_s = 0.0005  # a running mean of how long warm() takes
            count = 0
            for lap in range(self.repeat):
                lap_us = lap * (span_us + period_us)
                for offset_us, payload in zip(offsets_us, payloads, strict=True):
                    target = t0 + (offset_us + lap_us) * 1e-6 / speed
                    wait = target - clock()
                    if wait > spin_s:
                        await sleep(wait - spin_s)
                        # Warm so that it ends just before the deadline: the
                        # caches it fills go cold again within a millisecond.
                        warm_at = target - warm_s - _WARM_MARGIN_S
                        while clock() < warm_at:
                            await sleep(0)
                        started = clock()
                        warm()
                        warm_s += (clock() - started - warm_s) * 0.1
                    while clock() < target:
                        await sleep(0)
                    now = clock()
                    on_data(kind, payload, perf(), name)
                    errors.add_ns(int((now - target) * 1e9))
                    count += 1
            self.dispatched = count
        self.handler.on_source_state(name, f"{name}: end of replay ({self.dispatched} records)")
        self.done.set()
