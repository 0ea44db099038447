"""Replay of a recorded log as a source: the original timing, a speed factor, or flat out.

Records are dispatched at ``t0 + (rec_time - rec_t0) / speed`` on the loop
clock, each deadline computed from the start, never by chaining sleeps, so
errors cannot accumulate. Because the selector's timeout is rounded up to
whole milliseconds, the source sleeps until about 1 ms before the deadline
and then yields to the loop (``sleep(0)``) until the deadline has passed; the
dispatch error is recorded per record. ``speed=0`` dispatches as fast as
possible, in batches, and yields to the loop every few hundred records.
"""

from __future__ import annotations

import asyncio
import time

from facestream.service.sources import PacketHandler, SourceSpec
from facestream.service.status import LatencyRecorder

__all__ = ["ReplaySource"]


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
    ) -> None:
        self.spec = spec
        self.handler = handler
        self.records = records
        self.kind = kind
        self.repeat = repeat
        self.spin_s = spin_s
        self.batch = batch
        self.chunk = max(1, int(chunk))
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
        self.handler.on_source_state(name, f"{name}: playing at speed {self.spec.speed:g}")
        if not records:
            self.done.set()
            return
        speed = self.spec.speed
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
            rec_t0 = records[0][0]
            span_us = records[-1][0] - rec_t0
            period_us = span_us / max(len(records) - 1, 1)
            t0 = loop.time() + 0.002  # a little head room for the first deadline
            spin_s = self.spin_s
            clock = loop.time
            sleep = asyncio.sleep
            errors = self.timing_error
            # Warm the caches just before each deadline (see Ingest.warm).
            warm = self.handler.warm
            count = 0
            for lap in range(self.repeat):
                lap_us = lap * (span_us + period_us)
                for rec_time_us, payload in records:
                    target = t0 + (rec_time_us - rec_t0 + lap_us) * 1e-6 / speed
                    wait = target - clock()
                    if wait > spin_s:
                        await sleep(wait - spin_s)
                        warm()
                    while clock() < target:
                        await sleep(0)
                    now = clock()
                    on_data(kind, payload, perf(), name)
                    errors.add_ns(int((now - target) * 1e9))
                    count += 1
            self.dispatched = count
        self.handler.on_source_state(name, f"{name}: end of replay ({self.dispatched} records)")
        self.done.set()
