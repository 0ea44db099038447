"""Render throughput: GPU-side blending against the naive CPU path, same run.

Both paths draw the default ~10k-vertex face at 512 x 512 with the same
shaders and read every frame back into a numpy array:

* GPU path (``facestream.renderer.face.FaceRenderer``): per frame the CPU writes k x 3
  floats; compute shaders blend the vertices and their normals, the draw
  pass reads them as vertex attributes.
* GPU path, one draw: the same, with the surface drawn in a single call
  (``facestream.renderer.face.DRAW_SLICES = 1``), to show what the sliced draw buys.
* naive path: per frame numpy computes ``rest + W d`` and the area-weighted
  vertex normals (a sparse vertex-face incidence product), and rewrites the
  vertex buffers.

Where the time goes on llvmpipe (2 cores, 512 x 512, each stage timed
alone with glFinish): the two compute passes ~1.0 ms, the
vertex stage and binning ~2.1 ms on the main thread alone, rasterisation
~2.6 ms on the worker threads, the read-back ~0.3 ms. Python glue is
~0.05 ms. So the renderer (a) draws the triangles in a locality order
(``facestream.renderer.face.locality_order``: fewer vertex-shader re-runs, -0.5 ms)
and (b) draws in slices with a ``glFlush`` after each, so the workers
rasterise slice i while the main thread bins slice i + 1. (b) only pays
when the second core is free: under a competing load the rows converge.

The machine is shared, so the paths run interleaved in many short rounds
and each keeps its best round; the load average is printed with the result.

Printed per path: frames per second (wall), wall ms/frame, CPU ms/frame of
the whole process (llvmpipe's raster threads included), CPU ms/frame of the
main thread, and the ms/frame spent in Python/numpy before GL is called.
The target is >= 120 fps for the GPU path at 512 x 512 on a 2-core CPU
with llvmpipe.

Run: ``.venv/bin/python benchmarks/render_bench.py [--frames 300] [--size 512]``
"""

from __future__ import annotations

import argparse
import os
import time

import facestream.renderer.face as face_module
import moderngl
import numpy as np
import scipy.sparse as sp
from facestream.calibration.layout import default_layout
from facestream.calibration.mesh import mesh_for_model
from facestream.renderer.context import create_context
from facestream.renderer.face import (
    BACKGROUND,
    SURFACE_FRAGMENT,
    SURFACE_VERTEX,
    FaceRenderer,
    camera_matrices,
)

PAPER_IDS = (40, 34, 13, 38, 47, 42, 6, 56, 11, 36)  # Table 1, CPQR, S2a


def build_mesh():
    layout = default_layout()
    rest = layout.rest_positions_mm
    sel = layout.indices_of_ids(list(PAPER_IDS))
    c = np.zeros((len(sel), layout.n_markers))
    for i in range(layout.n_markers):
        d = np.linalg.norm(rest[sel] - rest[i], axis=1)
        w = np.exp(-(d**2) / 200.0)
        c[:, i] = w / w.sum()
    c[:, sel] = np.eye(len(sel))
    return mesh_for_model("default", layout, rest, sel, c)


class NaiveRenderer:
    """numpy blend + numpy normals + buffer rewrite each frame (the baseline)."""

    def __init__(self, ctx: moderngl.Context, mesh, size: tuple[int, int]) -> None:
        self.ctx = ctx
        self.size = size
        self.rest = mesh.vertices_mm.astype(np.float32)
        self.w = mesh.weights.astype(np.float32)
        self.faces = mesh.faces.astype(np.int64)
        n_v, n_f = self.rest.shape[0], self.faces.shape[0]
        rows = self.faces.ravel()
        cols = np.repeat(np.arange(n_f), 3)
        ones = np.ones(3 * n_f, np.float32)
        self.incidence = sp.csr_matrix((ones, (rows, cols)), shape=(n_v, n_f))
        self.pos4 = np.zeros((n_v, 4), np.float32)
        self.nrm4 = np.zeros((n_v, 4), np.float32)
        self.pos_buf = ctx.buffer(reserve=n_v * 16)
        self.nrm_buf = ctx.buffer(reserve=n_v * 16)
        self.scalar = ctx.buffer(np.zeros(n_v, np.float32).tobytes())
        self.index = ctx.buffer(mesh.faces.astype(np.int32).tobytes())
        self.prog = ctx.program(vertex_shader=SURFACE_VERTEX, fragment_shader=SURFACE_FRAGMENT)
        view, proj = camera_matrices(mesh.vertices_mm, "front", size[0] / size[1])
        self.prog["view"].write(view.T.tobytes())
        self.prog["proj"].write(proj.T.tobytes())
        self.prog["colour_mode"] = 0
        self.prog["heat_range"] = 5.0
        self.vao = ctx.vertex_array(
            self.prog,
            [
                (self.pos_buf, "4f", "in_pos"),
                (self.nrm_buf, "4f", "in_nrm"),
                (self.scalar, "1f", "in_scalar"),
            ],
            index_buffer=self.index, index_element_size=4,
        )
        self.fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer(size, components=4)],
            depth_attachment=ctx.depth_renderbuffer(size),
        )
        self.python_s = 0.0

    def render(self, disp: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        pos = self.rest + self.w @ disp.astype(np.float32)
        f = self.faces
        fn = np.cross(pos[f[:, 1]] - pos[f[:, 0]], pos[f[:, 2]] - pos[f[:, 0]])
        vn = self.incidence @ fn
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        self.pos4[:, :3] = pos
        self.nrm4[:, :3] = vn
        self.python_s += time.perf_counter() - t0
        self.pos_buf.write(self.pos4)
        self.nrm_buf.write(self.nrm4)
        self.fbo.use()
        self.fbo.clear(*BACKGROUND, 1.0, depth=1.0)
        self.ctx.enable_only(moderngl.DEPTH_TEST)
        self.vao.render(moderngl.TRIANGLES)
        raw = self.fbo.read(components=3, alignment=1)
        return np.frombuffer(raw, np.uint8).reshape(self.size[1], self.size[0], 3)[::-1].copy()


def measure(render, disps: np.ndarray) -> dict[str, float]:
    for d in disps[:2]:  # warm-up: caches, and a quiet start after the other path
        render(d)
    wall0, proc0, thr0 = time.perf_counter(), time.process_time(), time.thread_time()
    for d in disps:
        render(d)
    n = len(disps)
    wall = time.perf_counter() - wall0
    return {
        "fps": n / wall,
        "wall_ms": 1e3 * wall / n,
        "process_cpu_ms": 1e3 * (time.process_time() - proc0) / n,
        "main_thread_cpu_ms": 1e3 * (time.thread_time() - thr0) / n,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="frames per round")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--rounds", type=int, default=12)
    args = parser.parse_args()
    size = (args.size, args.size)
    t0 = time.perf_counter()
    mesh = build_mesh()
    print(f"mesh: {mesh.vertices_mm.shape[0]} vertices, {mesh.faces.shape[0]} faces, "
          f"k = {mesh.weights.shape[1]} (built in {time.perf_counter() - t0:.2f} s)")
    rng = np.random.default_rng(0)
    disps = rng.normal(0.0, 2.0, size=(args.frames, mesh.weights.shape[1], 3))
    ctx = create_context()
    print(f"GL: {ctx.info['GL_RENDERER']}, {size[0]}x{size[1]}, read-back every frame, "
          f"{args.frames} frames")

    gpu = FaceRenderer(ctx, mesh, size=size)
    slices, face_module.DRAW_SLICES = face_module.DRAW_SLICES, 1
    gpu_one = FaceRenderer(ctx, mesh, size=size)
    face_module.DRAW_SLICES = slices
    naive = NaiveRenderer(ctx, mesh, size)
    for r in (gpu.render, gpu_one.render, naive.render):  # shader compilation
        for d in disps[:10]:
            r(d)
    # Other processes share the 2 cores: interleave the paths in short rounds
    # and keep each path's best round, so all see the same background load.
    load_before = os.getloadavg()[0]
    rounds_g, rounds_1, rounds_n = [], [], []
    for _ in range(args.rounds):
        rounds_g.append(measure(gpu.render, disps))
        rounds_1.append(measure(gpu_one.render, disps))
        rounds_n.append(measure(naive.render, disps))
    load_after = os.getloadavg()[0]
    g = max(rounds_g, key=lambda r: r["fps"])
    one = max(rounds_1, key=lambda r: r["fps"])
    n = max(rounds_n, key=lambda r: r["fps"])
    # Python-side cost of the GPU path: the k x 3 staging before GL is called.
    t = time.perf_counter()
    for d in disps:
        gpu._basis._staging[: d.shape[0], :3] = np.nan_to_num(d)
    g["python_ms"] = 1e3 * (time.perf_counter() - t) / len(disps)
    one["python_ms"] = g["python_ms"]  # the same Python work per frame
    gpu.release()
    gpu_one.release()

    n["python_ms"] = 1e3 * naive.python_s / (args.rounds * (len(disps) + 2) + 10)

    header = (f"{'path':<22}{'fps':>8}{'wall ms':>10}{'proc CPU ms':>13}"
              f"{'main CPU ms':>13}{'numpy ms':>10}")
    print(header)
    rows = (("GPU blend, sliced", g), ("GPU blend, one draw", one), ("naive (numpy+rewrite)", n))
    for name, r in rows:
        print(f"{name:<22}{r['fps']:>8.1f}{r['wall_ms']:>10.2f}{r['process_cpu_ms']:>13.2f}"
              f"{r['main_thread_cpu_ms']:>13.2f}{r['python_ms']:>10.3f}")
    print(f"load average (1 min) {load_before:.2f} before, {load_after:.2f} after; "
          f"best of {args.rounds} interleaved rounds of {args.frames} frames")
    print(f"speed-up GPU/naive: {g['fps'] / n['fps']:.2f}x, sliced/one draw: "
          f"{g['fps'] / one['fps']:.2f}x; target >= 120 fps: "
          f"{'met' if g['fps'] >= 120 else 'NOT met'} ({g['fps']:.0f} fps)")
    ctx.release()


if __name__ == "__main__":
    main()
