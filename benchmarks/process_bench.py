"""What the pipeline's per-frame work costs beside the bare product it is made of.

:meth:`facestream.service.pipeline.FramePipeline.process_batch`, per frame,
for runs of N = 1 (a live frame), 8, 64 and 512 frames, against baselines
measured in the same run, interleaved round by round:

* **product** (the issue 15 target's floor): one product of the model's
  (n, k) factor with the frames' displacements into a preallocated array,
  the fastest way numpy offers. For one frame ``Cᵀ·d``, (n, k) @ (k, 3) into
  an (n, 3) array: the faster of ``np.dot(..., out=)`` and ``ndarray.dot``.
  For a batch ``Cᵀ·D`` as ``(n, k) @ (k, N·3)``: the fewest flops, though its
  (n, N, 3) result is not the pipeline's (N, n, 3) layout;
* **matmul**: ``np.matmul(Cᵀ, D, out=)`` into the pipeline's (N, n, 3)
  layout, the form the previous version of this bench took as the floor
  (for one frame it pays the ufunc machinery: about twice ``ndarray.dot``);
* **kron** (batches): ``(N, 3k) @ kron(Cᵀ, I3)ᵀ`` into (N, 3n), the one GEMM
  that writes the (N, n, 3) layout (three times the flops of the product;
  the pipeline's own GEMM is this one with the rest pose folded in);
* **before**: ``process_batch`` of the pipeline as of :data:`BASELINE_COMMIT`
  (with that commit's rigid fit), read from git history
  (benchmarks/git_baseline.py), on the same runs; ``--before REV`` compares
  with another commit's (the one before a change, to measure the change).

Two workloads. **Markers only**: the stream carries just the k selected
markers, all observed, no head markers, no mesh (the issue's "markers-only
frame"). **With head markers**: the same plus the model's three head
reference markers, the face moved by a rigid motion, so every frame gets a
rigid fit (scalar QCP for one frame, a stacked eigh for a batch).

Target (issue 15): process_batch within 2x of the product. Each figure is
the median over ``--repeats`` repeats of the best of ``--rounds`` interleaved
rounds (the machine is shared: read the ratios, not the absolute figures).

Then the dense mesh (``mesh_every_frame``) at 10k and 40k vertices: frames/s
unbatched (N = 1) and batched (N = 64), beside the mesh GEMM alone.

Run: ``.venv/bin/python benchmarks/process_bench.py [--repeats 5] [--rounds 60]
[--no-mesh]``. Needs no data files (a random model on the face57 layout).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "service"))
sys.path.insert(0, str(REPO / "benchmarks"))

from facestream.calibration.kabsch import RigidTransform  # noqa: E402
from facestream.calibration.model_file import RegionModelFile  # noqa: E402
from facestream.service.pipeline import ArrayRun, FramePipeline  # noqa: E402
from git_baseline import load_module  # noqa: E402
from service_helpers import build_model  # noqa: E402

BASELINE_COMMIT = "b46736876a0625167010002e0ce76c1a65b0c21e"
"""The last commit of service/pipeline.py, calibration/kabsch.py and rigid_qcp.py
before the plain path and the Budan-Fourier gap test (the "before" column)."""

SIZES = (1, 8, 64, 512)
HEAD_IDS = (1, 2, 3, 12)  # FH_R, FH_C, FH_L, NBR, as serve_bench_head_filter.py


def load_before(rev: str = BASELINE_COMMIT) -> ModuleType | None:
    """The pipeline as of ``rev``, with that commit's rigid fit, or None.

    The old pipeline's ``solve_rigid`` must be the old one (and that one's
    scalar fit the old ``rigid_qcp``), so both are read from git too and
    stand in for the current modules while the old pipeline is imported.
    """
    names = ("facestream.calibration.rigid_qcp", "facestream.calibration.kabsch")
    saved = {name: sys.modules[name] for name in names}
    try:
        for name in names:
            path = f"calibration/{name.rsplit('.', 1)[1]}.py"
            if load_module(rev, path, name, "facestream.calibration") is None:
                return None
        return load_module(
            rev,
            "service/pipeline.py",
            "facestream.service._pipeline_before",
            "facestream.service",
        )
    finally:
        sys.modules.update(saved)


def best_us(cases: dict[str, Callable[[], object]], number: int, rounds: int) -> dict[str, float]:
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


def median_us(
    cases: dict[str, Callable[[], object]], number: int, rounds: int, repeats: int
) -> dict[str, float]:
    """Median over ``repeats`` of :func:`best_us`."""
    runs = [best_us(cases, number, rounds) for _ in range(repeats)]
    return {name: statistics.median(r[name] for r in runs) for name in cases}


def make_run(model: RegionModelFile, n_frames: int, head: bool) -> ArrayRun:
    """N frames of the selected markers near rest (2 mm noise), plus the head markers if asked.

    With head markers (0.2 mm noise) the whole face is moved by one rigid
    motion (8° about an oblique axis, 40 mm), as a head in a lab frame.
    """
    rng = np.random.default_rng(0)
    sel = tuple(int(i) for i in model.selected_ids)
    ids = sel + (tuple(int(i) for i in model.head_marker_ids) if head else ())
    rest = np.array([model.rest_positions_mm[model.layout.index_of_id(i)] for i in ids])
    pos = np.broadcast_to(rest, (n_frames, *rest.shape)).copy()
    pos[:, : len(sel)] += rng.normal(0.0, 2.0, (n_frames, len(sel), 3))
    if head:
        pos[:, len(sel) :] += rng.normal(0.0, 0.2, (n_frames, len(ids) - len(sel), 3))
        axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
        angle = np.deg2rad(8.0)
        skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew
        pos = RigidTransform(rot, np.array([20.0, -30.0, 15.0])).apply(pos)
    frames = np.arange(n_frames, dtype=np.int64)
    return ArrayRun(ids, frames, frames * 8333, np.ascontiguousarray(pos))


def _size(
    model: RegionModelFile,
    pipes: dict[str, FramePipeline],
    n_frames: int,
    head: bool,
    args: argparse.Namespace,
) -> dict[str, float]:
    pipe = pipes["after"]
    ct = np.ascontiguousarray(np.asarray(model.coefficients, dtype=np.float64).T)  # (n, k)
    n, k = ct.shape
    run = make_run(model, n_frames, head)
    disp = run.positions_mm[:, :k] - pipe.rest_sel_mm  # stand-in displacements, same shape
    cases: dict[str, Callable[[], object]] = {
        name: (lambda p=p: p.process_batch(run)) for name, p in pipes.items()
    }
    disp3 = np.ascontiguousarray(disp)
    out3 = np.empty((n_frames, n, 3))
    cases["matmul"] = lambda: np.matmul(ct, disp3, out=out3)  # the same shapes
    if n_frames == 1:
        d1, out = disp3[0], out3[0]
        cases["dot"] = lambda: np.dot(ct, d1, out=out)
        cases["method"] = lambda: ct.dot(d1, out)
        if not head:  # the three numpy calls a live plain frame cannot do without
            cases["calls"] = _plain_calls(pipe, ct, run.positions_mm)
    else:
        disp_t = np.ascontiguousarray(disp.transpose(1, 0, 2).reshape(k, -1))
        out_t = np.empty((n, n_frames * 3))
        kron_t = np.ascontiguousarray(np.kron(ct, np.eye(3)).T)
        flat = np.ascontiguousarray(disp.reshape(n_frames, -1))
        out_flat = np.empty((n_frames, 3 * n))
        cases["dot"] = lambda: np.dot(ct, disp_t, out=out_t)
        cases["method"] = lambda: ct.dot(disp_t, out_t)
        cases["kron"] = lambda: flat.dot(kron_t, out_flat)
    # Short rounds, many of them: on a shared machine a context switch
    # inflates a round, and the minimum over rounds leaves those out.
    number = max(5, 300 // n_frames)
    got = median_us(cases, number, args.rounds, args.repeats)
    per = {key: v / n_frames for key, v in got.items()}
    per["product"] = min(per.pop("dot"), per.pop("method"))
    return per


def _plain_calls(
    pipe: FramePipeline, ct: np.ndarray, positions_mm: np.ndarray
) -> Callable[[], object]:
    """The plain path's numpy calls for one frame, alone: its floor.

    The test (vdot without dispatch), the displacements from rest and the
    GEMM with the rest pose folded in, on buffers of the same shapes.
    """
    vdot = getattr(np.vdot, "_implementation", np.vdot)
    n, k = ct.shape
    rest_sel = pipe.rest_sel_mm[None]
    recon = np.vstack((np.kron(ct, np.eye(3)).T, pipe.rest_all_mm.reshape(1, -1)))
    aug = np.ones((1, 3 * k + 1))
    disp = aug[:, : 3 * k].reshape(1, k, 3)
    out = np.empty((1, 3 * n))

    def calls() -> object:
        vdot(positions_mm, positions_mm)
        np.subtract(positions_mm, rest_sel, disp)
        return aug.dot(recon, out)

    return calls


def markers(
    model: RegionModelFile, before: ModuleType | None, head: bool, args: argparse.Namespace
) -> None:
    pipes: dict[str, FramePipeline] = {"after": FramePipeline(model, compute_mesh=False)}
    if before is not None:
        pipes["before"] = before.FramePipeline(model, compute_mesh=False)
    title = "with head markers" if head else "markers only"
    n, k = len(model.layout.ids), model.k
    print(
        f"{title}: n = {n}, k = {k}, {len(model.head_marker_ids) if head else 0} head "
        "markers; µs per frame"
    )
    print(
        f"{'N':>5} {'process_batch':>14} {'before':>8} {'product':>8} {'matmul':>8} "
        f"{'kron':>7} {'ratio':>7} {'before':>7} {'/matmul':>8}"
    )
    for n_frames in SIZES:
        per = _size(model, pipes, n_frames, head, args)
        old = per.get("before", float("nan"))
        kron = f"{per['kron']:7.3f}" if "kron" in per else f"{'-':>7}"
        print(
            f"{n_frames:>5} {per['after']:>14.3f} {old:>8.3f} {per['product']:>8.3f} "
            f"{per['matmul']:>8.3f} {kron} {per['after'] / per['product']:>6.2f}x "
            f"{old / per['product']:>6.2f}x {per['after'] / per['matmul']:>7.2f}x"
        )
        if "calls" in per:
            calls = per["calls"]
            print(
                f"{'':>5} of it the plain path's three numpy calls alone (test, subtraction,"
                f" GEMM): {calls:.3f} ({calls / per['product']:.2f}x product)"
            )
    print(
        "  ratio: process_batch / product (the target: 2x), 'before' the same for the\n"
        f"  pipeline as of {args.before[:7]}"
        f"{'' if before is not None else ' (not in this checkout)'}, /matmul against np.matmul"
    )


def _mesh_size(pipe: FramePipeline, model: RegionModelFile, n_frames: int) -> dict[str, float]:
    w_aug = pipe._w_aug
    run = make_run(model, n_frames, head=False)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="repeats; the median is printed")
    parser.add_argument("--rounds", type=int, default=60, help="interleaved rounds per repeat")
    parser.add_argument("--no-mesh", action="store_true", help="skip the dense-mesh figures")
    parser.add_argument(
        "--before",
        default=BASELINE_COMMIT,
        metavar="REV",
        help=f"the commit whose pipeline is the 'before' column (default {BASELINE_COMMIT[:7]})",
    )
    args = parser.parse_args(argv)
    before = load_before(args.before)
    model = build_model(head=HEAD_IDS)
    print(f"head markers {HEAD_IDS} (FH_R, FH_C, FH_L, NBR: a real set; the three forehead")
    print("markers alone are nearly collinear, and their fit is always eigh's)\n")
    markers(model, before, False, args)
    print()
    markers(model, before, True, args)
    if not args.no_mesh:
        print()
        for vertices in (10_000, 40_000):
            mesh(vertices)
        print("  (target: >= 5,000 frames/s with a 40k-vertex mesh; batching shares the GEMM)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
