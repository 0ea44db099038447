"""The face renderer: the dense mesh blended and shaded on the GPU.

The mesh is linear in the drivers: vertex ``v`` sits at
``rest[v] + sum_j W[v, j] * d_j`` for the k selected markers' displacements
``d_j`` (mm). So the blend basis ``W`` (V x k) is uploaded once, and a frame
costs the CPU only a k x 3 upload, a few dispatches and the read-back:

1. a compute shader blends every vertex (``pos = rest + W d``) into a
   storage buffer; with a reference (all-marker) basis it also blends the
   ground truth and writes the distance between the two (the error heat map)
   into ``pos.w``;
2. a second compute shader sums the area-weighted normals of each vertex's
   triangles (a CSR list of one-ring triangles, uploaded once), giving
   smooth normals of the *deformed* surface;
3. the draw pass reads both buffers as vertex attributes and shades with
   Blinn-Phong per vertex (two-sided, so the inside of the lips reads dark), optionally
   coloured by one region's weights (red positive, blue negative) or by the
   error (a heat map, 0 to ``heatmap_range_mm``), with marker dots on top.

The GLSL sources are in :mod:`facestream.renderer.shaders`, the camera
presets in :mod:`facestream.renderer.cameras` and the one-ring lists and
locality order in :mod:`facestream.renderer.topology`; this module holds the
GL objects and the per-frame sequence.

On llvmpipe the draw, not the blend, is the cost: vertex processing and
binning run on the calling thread, rasterisation on the worker threads, one
after the other. So the mesh is renumbered once for locality
(:func:`locality_order`: fewer vertex-shader re-runs) and the surface is
drawn in a few slices with a ``glFlush`` between them, which lets the
workers rasterise one slice while the calling thread bins the next. Both
leave the image unchanged (up to 1/255 where float sums reorder).

All GL objects belong to the renderer and are released by
:meth:`FaceRenderer.release` or on leaving a ``with`` block; the context
is the caller's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import moderngl
import numpy as np
from facestream.calibration.mesh import all_marker_weights
from facestream.calibration.model_file import MeshData
from facestream.renderer.cameras import CAMERAS, Camera, camera_matrices
from facestream.renderer.context import gl_flush
from facestream.renderer.errors import RendererError
from facestream.renderer.shaders import (
    BLEND_SHADER,
    MARKER_FRAGMENT,
    MARKER_VERTEX,
    NORMAL_SHADER,
    SURFACE_FRAGMENT,
    SURFACE_VERTEX,
    WORKGROUP,
)
from facestream.renderer.topology import locality_order, vertex_one_rings
from numpy.typing import NDArray

__all__ = [
    "FaceRenderer",
    "BACKGROUND",
    "DRAW_SLICES",
    # Re-exported: importers of renderer.face predate the split into modules.
    "CAMERAS",
    "Camera",
    "camera_matrices",
    "vertex_one_rings",
    "locality_order",
]

BACKGROUND = (0.09, 0.09, 0.11)
# The surface is drawn in this many slices with a glFlush after each but the
# last, so that llvmpipe rasterises slice i on its worker threads while the
# main thread transforms and bins slice i + 1 (default face at 512 px: up to
# ~20 % shorter frames when the second core is free, ~5 % when another
# process keeps it busy; 3-4 slices is the plateau, more only adds tile
# reloads). Slices below MIN_SLICE_TRIANGLES are not worth the reload.
DRAW_SLICES = 4
MIN_SLICE_TRIANGLES = 2000


class _Basis:
    """A blend basis on the GPU: W (V x m) as a float storage buffer."""

    def __init__(self, ctx: moderngl.Context, weights: NDArray[np.floating[Any]]) -> None:
        w = np.ascontiguousarray(weights, dtype=np.float32)
        self.n_drivers = w.shape[1]
        self.buffer = ctx.buffer(w.tobytes() if w.size else b"\0" * 4)
        self.disp = ctx.buffer(reserve=max(self.n_drivers, 1) * 16)
        self._staging = np.zeros((max(self.n_drivers, 1), 4), dtype=np.float32)

    def upload(self, disp_mm: NDArray[np.floating[Any]], what: str) -> None:
        d = np.asarray(disp_mm, dtype=np.float64)
        if d.shape != (self.n_drivers, 3):
            raise RendererError(f"{what} has shape {d.shape}, expected ({self.n_drivers}, 3)")
        # An occluded marker (NaN) must not poison the whole frame: hold it at rest.
        self._staging[: self.n_drivers, :3] = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
        self.disp.write(self._staging)

    def release(self) -> None:
        self.buffer.release()
        self.disp.release()


class FaceRenderer:
    """Offscreen renderer of a :class:`~calibration.model_file.MeshData` face.

    Parameters
    ----------
    ctx : moderngl.Context
        A context from :func:`facestream.renderer.context.create_context` (GL 4.3+).
    mesh : MeshData
        Rest vertices (V, 3) mm, faces (F, 3) and weights (V, k).
    size : (int, int), optional
        Width and height of the image in pixels.
    camera : {"front", "three-quarter", "profile"}, optional
    show_markers : bool, optional
        Draw a dot at each marker in ``marker_indices``.
    marker_indices : sequence of int, optional
        Layout columns whose vertices get dots (default: every marker).
    region : int, optional
        Colour by column ``region`` of ``mesh.weights`` (red positive, blue
        negative, scaled by the column's largest magnitude).
    heatmap_range_mm : float, optional
        The error (mm) that maps to the top of the heat map colours.
    point_size_px : float, optional
        Marker dot diameter in pixels (default scales with the image size).

    Examples
    --------
    >>> with FaceRenderer(ctx, mesh, size=(256, 256)) as r:  # doctest: +SKIP
    ...     image = r.render(np.zeros((mesh.weights.shape[1], 3)))
    >>> image.shape  # doctest: +SKIP
    (256, 256, 3)
    """

    def __init__(
        self,
        ctx: moderngl.Context,
        mesh: MeshData,
        *,
        size: tuple[int, int] = (512, 512),
        camera: str = "front",
        show_markers: bool = False,
        marker_indices: Sequence[int] | None = None,
        region: int | None = None,
        heatmap_range_mm: float = 5.0,
        point_size_px: float | None = None,
    ) -> None:
        width, height = int(size[0]), int(size[1])
        if width < 1 or height < 1 or width > 8192 or height > 8192:
            raise RendererError(f"image size must be 1..8192 pixels a side, got {size}")
        vertices = np.asarray(mesh.vertices_mm, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        weights = np.asarray(mesh.weights, dtype=np.float64)
        n_vert = vertices.shape[0]
        if vertices.ndim != 2 or vertices.shape[1] != 3 or n_vert < 3:
            raise RendererError(f"mesh vertices have shape {vertices.shape}, expected (V, 3)")
        if weights.shape[0] != n_vert or weights.ndim != 2:
            raise RendererError(f"mesh weights have shape {weights.shape}, expected ({n_vert}, k)")
        if faces.size == 0 or faces.min() < 0 or faces.max() >= n_vert:
            raise RendererError("mesh faces index vertices that do not exist")
        if heatmap_range_mm <= 0:
            raise RendererError(f"heatmap_range_mm must be positive, got {heatmap_range_mm}")
        if region is not None and not 0 <= region < weights.shape[1]:
            raise RendererError(f"region {region} is not in 0..{weights.shape[1] - 1}")

        self.ctx = ctx
        self.mesh = mesh
        self.size = (width, height)
        self.camera = camera
        self.n_vertices = n_vert
        self.n_selected = weights.shape[1]
        self.heatmap_range_mm = float(heatmap_range_mm)
        self._objects: list[Any] = []
        self._released = False
        self._all_basis: _Basis | None = None
        self._default_fbo: moderngl.Framebuffer | None = None
        self._groups = (n_vert + WORKGROUP - 1) // WORKGROUP
        # The GPU holds the mesh renumbered for locality (see locality_order);
        # everything that crosses the API stays in the caller's numbering.
        triangle_order, self._vertex_order = locality_order(vertices, faces)
        self._new_index = np.empty(n_vert, dtype=np.int64)
        self._new_index[self._vertex_order] = np.arange(n_vert)
        faces = self._new_index[faces[triangle_order]]
        vertices = vertices[self._vertex_order]
        weights = weights[self._vertex_order]
        n_slices = max(1, min(DRAW_SLICES, faces.shape[0] // MIN_SLICE_TRIANGLES))
        cuts = [faces.shape[0] * i // n_slices * 3 for i in range(n_slices + 1)]
        self._slices = [(a, b - a) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        try:
            self._build(
                vertices, faces, weights, show_markers, marker_indices, region, point_size_px
            )
        except Exception:
            self.release()
            raise

    # -- construction ------------------------------------------------------

    def _keep(self, obj: Any) -> Any:
        self._objects.append(obj)
        return obj

    def _build(
        self,
        vertices: NDArray[np.float64],
        faces: NDArray[np.int64],
        weights: NDArray[np.float64],
        show_markers: bool,
        marker_indices: Sequence[int] | None,
        region: int | None,
        point_size_px: float | None,
    ) -> None:
        ctx = self.ctx
        n_vert = self.n_vertices
        rest = np.zeros((n_vert, 4), dtype=np.float32)
        rest[:, :3] = vertices
        self._rest = self._keep(ctx.buffer(rest.tobytes()))
        self._pos = self._keep(ctx.buffer(reserve=n_vert * 16))
        self._nrm = self._keep(ctx.buffer(reserve=n_vert * 16))
        offsets, ring = vertex_one_rings(faces, n_vert)
        self._offsets = self._keep(ctx.buffer(offsets.tobytes()))
        self._ring = self._keep(ctx.buffer(ring.tobytes()))
        self._dummy = self._keep(ctx.buffer(reserve=16))
        self._basis = _Basis(ctx, weights)
        self._objects.append(self._basis)

        scalar = np.zeros(n_vert, dtype=np.float32)
        if region is not None:
            column = weights[:, region]
            peak = float(np.max(np.abs(column)))
            scalar[:] = column / peak if peak > 0 else 0.0
        self._scalar = self._keep(ctx.buffer(scalar.tobytes()))
        self._index = self._keep(ctx.buffer(faces.astype(np.int32).tobytes()))

        self._blend = self._keep(ctx.compute_shader(BLEND_SHADER))
        self._normals = self._keep(ctx.compute_shader(NORMAL_SHADER))
        self._blend["n_vertices"] = n_vert
        self._normals["n_vertices"] = n_vert
        self._surface = self._keep(
            ctx.program(vertex_shader=SURFACE_VERTEX, fragment_shader=SURFACE_FRAGMENT)
        )
        self._surface_vao = self._keep(
            ctx.vertex_array(
                self._surface,
                [
                    (self._pos, "4f", "in_pos"),
                    (self._nrm, "4f", "in_nrm"),
                    (self._scalar, "1f", "in_scalar"),
                ],
                index_buffer=self._index,
                index_element_size=4,
            )
        )
        self._region_mode = 1 if region is not None else 0
        self._colour_mode = 0
        self._surface["colour_mode"] = 0
        self._surface["heat_range"] = self.heatmap_range_mm

        view, proj = camera_matrices(vertices, self.camera, self.size[0] / self.size[1])
        # Draw upside down so that GL's bottom-up rows read back top row first
        # (no flip copy per frame); the winding flips with it (front_face="cw").
        flipped = proj.copy()
        flipped[1] *= -1.0
        self._marker_vao = None
        if show_markers:
            markers = np.asarray(self.mesh.marker_vertex_indices, dtype=np.int64)
            chosen = markers if marker_indices is None else markers[list(marker_indices)]
            chosen = self._new_index[chosen]
            self._marker_program = self._keep(
                ctx.program(vertex_shader=MARKER_VERTEX, fragment_shader=MARKER_FRAGMENT)
            )
            self._marker_index = self._keep(ctx.buffer(chosen.astype(np.int32).tobytes()))
            self._marker_vao = self._keep(
                ctx.vertex_array(
                    self._marker_program,
                    [(self._pos, "4f", "in_pos")],
                    index_buffer=self._marker_index,
                    index_element_size=4,
                )
            )
            self._marker_program["view"].write(view.T.tobytes())
            self._marker_program["proj"].write(flipped.T.tobytes())
            default_px = max(3.0, 0.012 * min(self.size))
            self._marker_program["point_size"] = float(point_size_px or default_px)
        self._surface["view"].write(view.T.tobytes())
        self._surface["proj"].write(flipped.T.tobytes())

        self._colour_rb = self._keep(ctx.renderbuffer(self.size, components=4))
        self._depth_rb = self._keep(ctx.depth_renderbuffer(self.size))
        self._fbo = self._keep(
            ctx.framebuffer(color_attachments=[self._colour_rb], depth_attachment=self._depth_rb)
        )

    # -- frames ------------------------------------------------------------

    def render(
        self,
        disp_selected_mm: NDArray[np.floating[Any]],
        *,
        reference_disp_all_mm: NDArray[np.floating[Any]] | None = None,
    ) -> NDArray[np.uint8]:
        """Render the face driven by the selected markers.

        Parameters
        ----------
        disp_selected_mm : ndarray, shape (k, 3)
            Displacement of each selected marker from its rest position,
            head coordinates, mm. NaN (occluded) counts as 0.
        reference_disp_all_mm : ndarray, shape (n, 3), optional
            All markers' recorded displacements: colour the face by the
            distance (mm) between this frame's mesh and the ground-truth
            mesh driven by all markers (the error heat map).

        Returns
        -------
        ndarray, shape (height, width, 3), uint8
            RGB, top row first.
        """
        self._check_alive()
        self._basis.upload(disp_selected_mm, "disp_selected_mm")
        ref: _Basis | None = None
        if reference_disp_all_mm is not None:
            ref = self._ground_truth_basis()
            ref.upload(reference_disp_all_mm, "reference_disp_all_mm")
        return self._draw(self._basis, ref, 2 if ref is not None else self._region_mode)

    def render_all_markers(self, disp_all_mm: NDArray[np.floating[Any]]) -> NDArray[np.uint8]:
        """Render the ground truth: the same surface driven by every marker.

        The basis is ``facestream.calibration.mesh.all_marker_weights(mesh)`` (V x n),
        computed on first use and cached.

        Parameters
        ----------
        disp_all_mm : ndarray, shape (n, 3)
            Every layout marker's displacement from rest, mm; NaN counts as 0.

        Returns
        -------
        ndarray, shape (height, width, 3), uint8
        """
        self._check_alive()
        basis = self._ground_truth_basis()
        basis.upload(disp_all_mm, "disp_all_mm")
        return self._draw(basis, None, 0)

    def blended_vertices(self) -> NDArray[np.float32]:
        """The vertex positions (V, 3) mm of the last rendered frame, read back from the GPU."""
        self._check_alive()
        data = np.frombuffer(self._pos.read(), dtype=np.float32).reshape(-1, 4)
        return data[self._new_index, :3]

    def _ground_truth_basis(self) -> _Basis:
        if self._all_basis is None:
            w_all = np.asarray(all_marker_weights(self.mesh))[self._vertex_order]
            self._all_basis = _Basis(self.ctx, w_all)
            self._objects.append(self._all_basis)
        return self._all_basis

    def _draw(self, basis: _Basis, ref: _Basis | None, colour_mode: int) -> NDArray[np.uint8]:
        ctx = self.ctx
        self._rest.bind_to_storage_buffer(0)
        basis.buffer.bind_to_storage_buffer(1)
        basis.disp.bind_to_storage_buffer(2)
        self._pos.bind_to_storage_buffer(3)
        (ref.buffer if ref else self._dummy).bind_to_storage_buffer(4)
        (ref.disp if ref else self._dummy).bind_to_storage_buffer(5)
        self._offsets.bind_to_storage_buffer(6)
        self._ring.bind_to_storage_buffer(7)
        self._nrm.bind_to_storage_buffer(8)
        self._blend["k"] = basis.n_drivers
        self._blend["k_ref"] = ref.n_drivers if ref else 0
        self._blend.run(self._groups)
        ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT)
        self._normals.run(self._groups)
        ctx.memory_barrier(moderngl.VERTEX_ATTRIB_ARRAY_BARRIER_BIT)

        if ctx.fbo is not None:
            previous_fbo = ctx.fbo
        else:
            if self._default_fbo is None:
                self._default_fbo = ctx.detect_framebuffer(0)
            previous_fbo = self._default_fbo
        self._fbo.use()
        ctx.viewport = (0, 0, *self.size)
        self._fbo.clear(*BACKGROUND, 1.0, depth=1.0)
        ctx.enable_only(moderngl.DEPTH_TEST | moderngl.PROGRAM_POINT_SIZE)
        ctx.front_face = "cw"
        if colour_mode != self._colour_mode:
            self._surface["colour_mode"] = colour_mode
            self._colour_mode = colour_mode
        last = len(self._slices) - 1
        for i, (first, count) in enumerate(self._slices):
            self._surface_vao.render(moderngl.TRIANGLES, vertices=count, first=first)
            if i < last:
                gl_flush()  # rasterise this slice while the next one is transformed
        if self._marker_vao is not None:
            self._marker_vao.render(moderngl.POINTS)
        image = np.empty((self.size[1], self.size[0], 3), dtype=np.uint8)
        self._fbo.read_into(image, components=3, alignment=1)
        ctx.front_face = "ccw"
        # Leave the caller's framebuffer bound: binding ours and releasing it
        # later would leave a deleted name bound (GL_INVALID_OPERATION).
        previous_fbo.use()
        return image

    # -- lifetime ----------------------------------------------------------

    def _check_alive(self) -> None:
        if self._released:
            raise RendererError("this FaceRenderer has been released")

    def release(self) -> None:
        """Release every GL object of this renderer (idempotent)."""
        for obj in reversed(self._objects):
            obj.release()
        self._objects.clear()
        self._released = True

    def __enter__(self) -> FaceRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
