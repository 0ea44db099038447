"""Two causes of late 120 Hz frames, each with its fix held by a test.

1. A full garbage collection of the start-up heap mid-stream (57 ms measured
   in benchmarks/serve_bench.py): the server freezes the heap while it runs
   (service.gc_freeze) and gives it back when it stops.
2. Cold caches at a replay deadline: the replay warms the last frame's work
   so that the warm-up ends just before the deadline, not 1.5 ms before it,
   by when its caches have gone cold again (service.replay_source).
"""

from __future__ import annotations

import asyncio
import bisect
import gc
import statistics
import time

import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.service.gc_freeze import frozen_heap
from facestream.service.replay_source import ReplaySource
from facestream.service.sources import SourceSpec
from service_helpers import make_frame, running_server

TIMEOUT_S = 20.0


def test_frozen_heap_freezes_for_the_block_and_gives_it_back() -> None:
    assert gc.get_freeze_count() == 0
    with frozen_heap() as frozen:
        assert frozen > 1000  # at least the interpreter's and numpy's objects
        assert gc.get_freeze_count() >= frozen - 10
    assert gc.get_freeze_count() == 0


@pytest.mark.asyncio
async def test_the_heap_is_frozen_while_the_server_streams(model) -> None:
    async with asyncio.timeout(TIMEOUT_S), running_server(model) as srv:
        tx = await srv.udp_sender()
        tx.sendto(encode_packet(make_frame(model, 0)))
        await srv.wait_for_frames(1)
        while_running = gc.get_freeze_count()
        await srv.stop()
    assert while_running > 1000
    assert gc.get_freeze_count() == 0  # a second server in this process starts clean


class _TimingHandler:
    """Records when warm() ends and when each record is dispatched (loop clock)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.clock = loop.time
        self.warm_ends: list[float] = []
        self.dispatches: list[float] = []

    def on_data(self, kind: str, payload: bytes, receive_ns: int, source: str) -> None:
        self.dispatches.append(self.clock())

    def on_batch(self, kind, payloads, receive_ns, source) -> None:  # speed 0 only
        raise AssertionError("a timed replay dispatches one record at a time")

    def warm(self) -> None:
        time.sleep(0.0003)  # a warm-up that costs something, like the real one
        self.warm_ends.append(self.clock())

    def on_source_state(self, source: str, state: str) -> None:
        pass


@pytest.mark.asyncio
async def test_the_replay_warms_just_before_each_deadline() -> None:
    loop = asyncio.get_running_loop()
    handler = _TimingHandler(loop)
    packet = encode_packet(MarkerFrame.from_arrays(0, 0, [1], [[0.0, 0.0, 0.0]]))
    period_us = 8333
    records = [(i * period_us, packet) for i in range(60)]
    # A long spin (6 ms): this VM's timers wake 0.5-4 ms late, which with the
    # default 1.5 ms would leave too little time to tell the two rules apart.
    source = ReplaySource(
        SourceSpec("replay", "test.log"), handler, records, kind="udp", spin_s=0.006
    )
    async with asyncio.timeout(TIMEOUT_S):
        await source.run()
    assert len(handler.dispatches) == 60
    # The lead of each record's warm-up: from its end to the dispatch. The
    # warm-up belongs to the record when it ended after the previous one.
    leads_ms = []
    previous = float("-inf")
    for sent in handler.dispatches:
        i = bisect.bisect_right(handler.warm_ends, sent)
        if i and handler.warm_ends[i - 1] > previous:
            leads_ms.append((sent - handler.warm_ends[i - 1]) * 1e3)
        previous = sent
    # A record whose deadline a loaded machine missed gets no warm-up; most do.
    assert len(leads_ms) >= 10
    # Warming as soon as the sleep ends left 2-5.5 ms here; warming at the
    # last moment leaves about 0.2 ms. A late wake-up only shortens the
    # lead, so a slow machine cannot make this pass.
    assert statistics.median(leads_ms) < 1.0, leads_ms
