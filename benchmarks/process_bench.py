"""What the pipeline's per-frame work costs beside the bare products it is made of.

:meth:`facestream.service.pipeline.FramePipeline.process_batch` on markers
only (no head markers, nothing occluded), per frame, against two baselines
measured in the same run, interleaved:

* **one preallocated product**: ``np.matmul(Ct, disp, out=pos)`` for one
  frame, or for a batch ``np.dot(Ct, disp_t, out=pos_t)`` with
  ``(n, k) @ (k, N·3)`` into a preallocated array: the floor;
* **plain**: ``rest + Ct @ disp``, what a straightforward script writes.

Target (issue 15): process_batch within 2x of the preallocated product.
A live frame (N = 1) pays a fixed cost per call (the marker-set check, the
finiteness and plausibility test, the flags), so the ratio is printed for
N = 1 and for batches (a replay at speed 0 hands over hundreds of frames per
call), where that cost is shared.

Then the dense mesh (``mesh_every_frame``) at 10k and 40k vertices: frames/s
unbatched (N = 1) and batched (N = 64), beside the mesh GEMM alone.

Run: ``.venv/bin/python benchmarks/process_bench.py``. Needs no data files
(a random model on the face57 layout). Prints figures only.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "service"))

from facestream.calibration.model_file import RegionModelFile  # noqa: E402
from facestream.service.pipeline import ArrayRun, FramePipeline  # noqa: E402
from service_helpers import build_model  # noqa: E402


def best_us(
    cases: dict[str, Callable[[], object]], number: int, rounds: int = 25
) -> dict[str, float]:
    """Best time per call (µs) of each case, interleaved round by round (noise hits all alike)."""
    best = {name: float("inf") for name in cases}
    pc = time.perf_counter
    for fn in cases.values():
        fn()
    for _ in range(rounds):
        for name, fn in cases.items():
            t0 = pc()
            for _ in range(number):
                fn()
            best[name] = min(best[name], (pc() - t0) / number * 1e6)
    return best


def markers_run(model: RegionModelFile, n_frames: int) -> ArrayRun:
    rng = np.random.default_rng(0)
    ids = tuple(int(i) for i in model.selected_ids)
    rest = np.array([model.rest_positions_mm[model.layout.index_of_id(i)] for i in ids])
    pos = rest + rng.normal(0.0, 2.0, (n_frames, len(ids), 3))
    frames = np.arange(n_frames, dtype=np.int64)
    return ArrayRun(ids, frames, frames * 8333, pos)


def _markers_size(pipe: FramePipeline, model: RegionModelFile, n_frames: int) -> dict[str, float]:
    ct = pipe._ct  # the pipeline's own (n, k) factor: the same product
    rest = pipe.rest_all_mm
    n, k = ct.shape
    run = markers_run(model, n_frames)
    disp = run.positions_mm - pipe.rest_sel_mm
    floor: Callable[[], object]
    plain: Callable[[], object]
    if n_frames == 1:
        d1 = np.ascontiguousarray(disp[0])
        out = np.empty((n, 3))
        floor = lambda: np.matmul(ct, d1, out=out)  # noqa: E731
        plain = lambda: rest + ct @ d1  # noqa: E731
    else:
        disp_t = np.ascontiguousarray(disp.transpose(1, 0, 2).reshape(k, -1))
        out_t = np.empty((n, n_frames * 3))
        floor = lambda: np.dot(ct, disp_t, out=out_t)  # noqa: E731
        plain = lambda: rest + np.einsum("nk,fkc->fnc", ct, disp)  # noqa: E731
    number = max(20, 4000 // n_frames)
    got = best_us({"pipe": lambda: pipe.process_batch(run), "floor": floor, "plain": plain}, number)
    return {key: v / n_frames for key, v in got.items()}


def markers_only(model: RegionModelFile) -> None:
    pipe = FramePipeline(model, compute_mesh=False)
    n, k = pipe._ct.shape
    print(f"markers only: n = {n}, k = {k}; µs per frame (best of interleaved rounds)")
    print(f"{'N':>6} {'process_batch':>14} {'preallocated':>13} {'plain':>8} {'ratio':>7}")
    for n_frames in (1, 8, 64, 512):
        per = _markers_size(pipe, model, n_frames)
        print(
            f"{n_frames:>6} {per['pipe']:>14.3f} {per['floor']:>13.3f} {per['plain']:>8.3f} "
            f"{per['pipe'] / per['floor']:>6.2f}x"
        )
    print("  (target: process_batch within 2x of the preallocated product)")


def _mesh_size(pipe: FramePipeline, model: RegionModelFile, n_frames: int) -> dict[str, float]:
    w_aug = pipe._w_aug
    run = markers_run(model, n_frames)
    lhs = np.ones((n_frames * 3, model.k + 3))
    out = np.empty((n_frames * 3, w_aug.shape[1]))
    return best_us(
        {
            "pipe": lambda: pipe.process_batch(run),
            "gemm": lambda: np.dot(lhs, w_aug, out=out),
        },
        max(5, 400 // n_frames),
        rounds=9,
    )


def mesh(vertices: int) -> None:
    model = build_model(mesh_vertices=vertices)
    pipe = FramePipeline(model, mesh_every_frame=True)
    for n_frames in (1, 64):
        got = _mesh_size(pipe, model, n_frames)
        fps = n_frames / (got["pipe"] * 1e-6)
        gemm_fps = n_frames / (got["gemm"] * 1e-6)
        print(
            f"mesh {vertices:>6} vertices, N = {n_frames:>3}: {fps:9.0f} frames/s "
            f"(the mesh GEMM alone {gemm_fps:9.0f} frames/s; ratio "
            f"{got['pipe'] / got['gemm']:.2f}x)"
        )


def main() -> int:
    markers_only(build_model())
    print()
    for vertices in (10_000, 40_000):
        mesh(vertices)
    print("  (target: >= 5,000 frames/s with a 40k-vertex mesh; batching shares the GEMM)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
