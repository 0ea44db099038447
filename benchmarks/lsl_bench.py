"""LSL output cost: µs per frame of ``LslSink`` (offer_batch + push), beside its predecessor.

The sink now maps device times onto ``local_clock()`` (``DriftClock``) and
publishes a second, frame-info stream; this prints what that costs per frame
against the sink before the change (one 3·n+1 float32 stream stamped at push
time), loaded from git history at :data:`BASELINE_COMMIT`, in the same run.
Both push into outlets nobody consumes (liblsl drops those samples cheaply),
with the local-only LSL config. Frames are live-style batches of one and
replay-style batches of 64 of the 57-marker test model.

Run: ``.venv/bin/python benchmarks/lsl_bench.py``. Prints measured figures
only; nothing here asserts a speed. On a shared machine the figures are noisy.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from facestream.service.lsl_config import use_local_lsl_config
from facestream.service.lsl_output import LslSink

ROOT = Path(__file__).resolve().parents[1]
BASELINE_COMMIT = "f90e894"
"""The commit that moved the unchanged LslSink into service/lsl_output.py."""
sys.path.insert(0, str(ROOT / "tests" / "service"))


def _baseline() -> ModuleType | None:
    try:
        text = subprocess.run(
            ["git", "show", f"{BASELINE_COMMIT}:service/lsl_output.py"],
            cwd=ROOT, capture_output=True, text=True, check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    spec = importlib.util.spec_from_loader("lsl_output_baseline", loader=None)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    exec(compile(text, "lsl_output_baseline.py", "exec"), module.__dict__)  # noqa: S102
    return module


def _per_frame_us(sink: Any, batch: Any, n_frames: int, repeats: int = 5) -> float:
    receive_ns = np.full(batch.count, time.perf_counter_ns(), dtype=np.int64)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n_frames // batch.count):
            sink.offer_batch(batch, receive_ns)
            push = getattr(sink, "_push_queued", None)
            if push is not None:
                push()
            else:  # the baseline drains in its run() task: the same loop, inline
                while sink.queue:
                    sink.outlet.push_sample(sink.queue.popleft())
        best = min(best, (time.perf_counter() - t0) / n_frames * 1e6)
    return best


def main() -> None:
    from facestream.service.pipeline import FramePipeline
    from service_helpers import build_model, make_frame

    use_local_lsl_config()
    model = build_model()
    labels = [f"{n}_{a}" for n in model.layout.names for a in "xyz"]
    pipe = FramePipeline(model)
    one = pipe.process_frame(make_frame(model, 1))
    sinks: dict[str, Any] = {
        "LslSink (MoCap + frame info)": LslSink.for_model(model, labels, 120.0, name="b1"),
        "LslSink (MoCap only)": LslSink.for_model(model, labels, 120.0, name="b2",
                                                  frame_info=False),
    }
    base = _baseline()
    if base is not None:
        sinks[f"baseline {BASELINE_COMMIT} (push-time stamps)"] = base.LslSink(
            labels, 120.0, name="b3"
        )
    # Interleaved rounds, best of each: the machine's noise hits every sink alike.
    best = dict.fromkeys(sinks, float("inf"))
    for _ in range(7):
        for label, sink in sinks.items():
            best[label] = min(best[label], _per_frame_us(sink, one, 500, repeats=1))
    print("LSL sink, µs per frame (57 markers, batches of one; best of 7 interleaved rounds)")
    for label, us in best.items():
        print(f"  {label:42s} {us:7.2f}")
    if base is None:
        print(f"  (baseline skipped: git cannot show {BASELINE_COMMIT})")
    else:
        new = best["LslSink (MoCap + frame info)"]
        old = best[f"baseline {BASELINE_COMMIT} (push-time stamps)"]
        print(f"  ratio new (MoCap + frame info) / baseline: {new / old:5.2f}")
    for sink in sinks.values():
        sink.close()


if __name__ == "__main__":
    main()
