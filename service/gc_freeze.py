"""Keep the start-up heap out of the garbage collector's full passes while serving.

CPython's collector walks every tracked object of the oldest generation in a
full (generation 2) pass, and it holds the loop for all of that time. The
server starts with the model, the layout, numpy, scipy, asyncio and the
optional outputs' libraries in memory: about 70,000 tracked objects, none of
which is garbage once serving starts. Measured here (benchmarks/serve_bench.py
--parts latency, 120 Hz replay), one full pass came 18 s into the run and held
the loop for 57 ms, so seven frames left 8 to 57 ms late.

``frozen_heap`` collects once at start-up, then ``gc.freeze()`` moves what is
left into the permanent generation, which full passes skip; the collector
still runs, on what the stream allocates after that. ``gc.unfreeze()`` at the
end gives the start-up objects back to the collector, so a process that runs
the server more than once (the tests) does not keep their garbage for good.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["frozen_heap"]


@contextmanager
def frozen_heap() -> Iterator[int]:
    """Collect, then freeze the heap for the duration; yields the frozen object count."""
    gc.collect()
    gc.freeze()
    try:
        yield gc.get_freeze_count()
    finally:
        gc.unfreeze()
