"""What ``serve --head-filter one-euro`` costs and buys, beside the default head step.

:meth:`facestream.service.pipeline.FramePipeline.process_batch` on live
frames (a run of one) that carry the model's head markers in a lab frame:
a slow 3-degree nod, 0.2 mm noise on every marker. Two pipelines, measured
in the same run, interleaved over ``--repeats`` rounds:

* **default**: each frame mapped into head coordinates by its own rigid fit;
* **one-euro**: the fit through :class:`facestream.calibration.pose_filter.OneEuroPoseFilter`
  first (2 Hz at rest, beta 0.05 per mm/s).

Printed: microseconds per frame of each (median over rounds) and their
ratio; the reconstruction error of the selected markers against the true
head coordinates (RMS, after the first second); and the filter's stated
latency (80 ms for a still head). Timings are noisy on a shared machine: read
the ratio, not the absolute figures.

Run: ``.venv/bin/python benchmarks/serve_bench_head_filter.py [--frames 2400]
[--repeats 5]``, or ``benchmarks/serve_bench.py --parts head-filter``. Needs
no data files (a random model on the face57 layout, as process_bench.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "service"))

from facestream.calibration.pose_filter import OneEuroPoseFilter  # noqa: E402
from facestream.service.pipeline import ArrayRun, FramePipeline  # noqa: E402
from service_helpers import build_model, disp_at  # noqa: E402

RATE_HZ = 120.0
HEAD_IDS = (1, 2, 3, 12)  # FH_R, FH_C, FH_L, NBR


def _frames(model, n: int, seed: int = 0) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """Marker ids, lab positions (n, m, 3) and the true head coordinates of the selected ones."""
    lay = model.layout
    rng = np.random.default_rng(seed)
    ids = tuple(model.selected_ids) + HEAD_IDS
    rest = np.array([lay.rest_positions_mm[lay.index_of_id(i)] for i in ids])
    k = len(model.selected_ids)
    head = np.repeat(rest[None], n, axis=0)
    for i in range(n):
        head[i, :k] += disp_at(i, k)
    t = np.arange(n) / RATE_HZ
    a = np.deg2rad(3.0) * np.sin(2 * np.pi * 0.4 * t)
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0] = 1.0
    rot[:, 1, 1] = rot[:, 2, 2] = np.cos(a)
    rot[:, 1, 2], rot[:, 2, 1] = -np.sin(a), np.sin(a)
    lab = np.einsum("fij,fmj->fmi", rot, head) + np.array([0.0, 1500.0, 200.0])
    lab += rng.normal(0.0, 0.2, size=lab.shape)
    return ids, lab, head[:, :k]


def _run(pipe: FramePipeline, ids: tuple[int, ...], lab: np.ndarray) -> tuple[float, np.ndarray]:
    """Seconds per frame, one frame per call; the selected markers' head coordinates."""
    n = lab.shape[0]
    sel = [pipe.model.layout.index_of_id(i) for i in pipe.model.selected_ids]
    out = np.empty((n, len(sel), 3))
    runs = [
        ArrayRun(ids, np.array([i], dtype=np.int64), np.array([i * 8333], dtype=np.int64),
                 lab[i : i + 1].copy())
        for i in range(n)
    ]
    t0 = time.perf_counter()
    for i, run in enumerate(runs):
        b = pipe.process_batch(run)
        out[i] = b.positions_mm[0, sel]
    return (time.perf_counter() - t0) / n, out


def head_filter_part(frames: int = 2400, repeats: int = 5) -> dict[str, float]:
    """The runs of the module docstring; returns the per-frame figures in us and the ratio."""
    model = build_model(head=HEAD_IDS)
    ids, lab, truth = _frames(model, frames)
    times: dict[str, list[float]] = {"default": [], "one-euro": []}
    errs: dict[str, float] = {}
    for _ in range(repeats):
        for label in times:
            filt = OneEuroPoseFilter(RATE_HZ) if label == "one-euro" else None
            per_frame, got = _run(FramePipeline(model, compute_mesh=False, head_filter=filt),
                                  ids, lab)
            times[label].append(per_frame)
            e = got[int(RATE_HZ):] - truth[int(RATE_HZ):]
            errs[label] = float(np.sqrt(np.mean(np.sum(e**2, axis=2))))
    med = {k: 1e6 * float(np.median(v)) for k, v in times.items()}
    print(f"process_batch, live frames (N = 1), {frames} frames x {repeats} rounds, "
          "interleaved (median us/frame):")
    for label in times:
        print(f"   {label:9s}: {med[label]:7.1f} us/frame; selected markers vs true head "
              f"coordinates {errs[label]:.3f} mm RMS")
    ratio = med["one-euro"] / med["default"]
    print(f"   ratio one-euro / default: {ratio:.2f}; one-euro's latency for a still head "
          f"{1e3 * OneEuroPoseFilter(RATE_HZ).latency_s():.0f} ms")
    return {**{f"{k}_us": v for k, v in med.items()}, "ratio": ratio}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=2400)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    head_filter_part(args.frames, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
