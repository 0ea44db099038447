"""The dense face mesh and its region weights.

Lucero & Munhall express every marker's displacement as a linear combination
of the selected markers' displacements (the region coefficients ``C``,
shape ``(k, n)``) and note that the regions "may be extended to arbitrary
facial points by interpolation". This module does that extension for a dense
surface of about ten thousand vertices.

The surface
    The default surface is built from the layout itself: a height field
    ``z(x, y)`` over a face-shaped (super-elliptic) domain in the frontal
    plane, triangulated with a hexagonal lattice (Delaunay), with the markers'
    rest positions inserted as vertices so that the surface passes through
    every marker exactly. The height is a least-squares quadric (the overall
    curvature of the face) plus a thin-plate-spline residual through the
    markers. The mouth (a slot between the lip corners) and the two eyes
    (ellipses below the eyelid markers) are holes, so the lips can part and
    the upper lip is not glued to the lower one. A user's own OBJ/PLY mesh is
    registered to the markers by a similarity fit instead (see
    :func:`register_mesh`).

The weights
    Displacement is interpolated *over the surface*, not through the air:
    each column of ``W_all`` (``V x n``) is the smooth function that is 1
    at one marker's vertex, 0 at every other marker's vertex, with natural
    boundary conditions at the holes and the outer rim. It minimises the
    discrete thin-plate energy with a little tension,
    ``x^T (L M^-1 L + L / l^2) x``, with the cotangent Laplacian ``L``, the
    lumped mass ``M`` and ``l = 4 mm``; the system is factorised once
    (SuperLU) and solved for all markers together. Because the interpolation
    is linear in the constrained values, the region weights follow as
    ``W = W_all @ C.T`` (``V x k``); at a marker's vertex ``W`` equals that
    marker's coefficients exactly. Across the mouth slot the only path from
    an upper-lip vertex to a lower-lip marker runs round the lip corners,
    past markers pinned to other values, so the upper lip hardly follows the
    lower lip. ``docs/dense-mesh.md`` explains why biharmonic and not
    harmonic (harmonic point constraints make spikes) or Euclidean RBFs
    (which leak across the mouth).
"""

from __future__ import annotations

import contextlib
import json
import math
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from facestream.calibration.layout import Layout
from facestream.calibration.model_file import MeshData
from numpy.typing import NDArray
from scipy.interpolate import RBFInterpolator
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu
from scipy.spatial import ConvexHull, Delaunay, cKDTree

__all__ = [
    "MeshError",
    "FaceSurface",
    "mesh_for_model",
    "build_default_surface",
    "register_mesh",
    "cotangent_laplacian",
    "marker_basis_weights",
    "all_marker_weights",
    "region_weights",
    "boundary_loops",
    "DEFAULT_TARGET_VERTICES",
    "DEFAULT_TENSION_LENGTH_MM",
]

DEFAULT_TARGET_VERTICES = 10_000
DEFAULT_TENSION_LENGTH_MM = 4.0
SIDECAR_SUFFIX = ".markers.json"

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class MeshError(ValueError):
    """A mesh cannot be built, read or registered; the message says which and why."""


@dataclass(frozen=True, eq=False)
class FaceSurface:
    """A triangle surface with a vertex at every layout marker.

    Parameters
    ----------
    vertices_mm : ndarray, shape (V, 3)
        Vertex positions in head coordinates, mm.
    faces : ndarray, shape (F, 3), int32
        Counter-clockwise triangles seen from the front (+z).
    marker_vertex_indices : ndarray, shape (n_markers,), int64
        The vertex at each layout marker, layout order.
    source : str
        ``"default"`` or the mesh file name.
    registration_residual_mm : float
        RMS distance between the markers' rest positions and their vertices
        (0 for the default surface, which passes through them).
    """

    vertices_mm: FloatArray
    faces: NDArray[np.int32]
    marker_vertex_indices: IntArray
    source: str
    registration_residual_mm: float


# --------------------------------------------------------------------------
# public entry point


def mesh_for_model(
    spec: str,
    layout: Layout,
    rest_positions_mm: FloatArray,
    selected_indices: list[int] | tuple[int, ...] | NDArray[np.int64],
    coefficients: FloatArray,
    *,
    target_vertices: int = DEFAULT_TARGET_VERTICES,
) -> MeshData:
    """Build the dense mesh and its region weights for a fitted model.

    Parameters
    ----------
    spec : str
        ``"default"`` for the embedded face surface built from the layout, or
        a path to an OBJ/PLY mesh (registered by :func:`register_mesh`).
    layout : Layout
        The marker layout (n markers).
    rest_positions_mm : ndarray, shape (n, 3)
        The session's rest pose in head coordinates, mm.
    selected_indices : sequence of int, length k
        Layout column indices of the selected markers, selection order.
    coefficients : ndarray, shape (k, n)
        Region coefficients: ``disp_all = coefficients.T @ disp_selected``.
    target_vertices : int, optional
        Approximate vertex count of the default surface.

    Returns
    -------
    MeshData
        ``weights`` has shape (V, k): vertex displacement (mm) =
        ``weights @ disp_selected_mm``.

    Raises
    ------
    MeshError
        Bad shapes, a mesh file that cannot be read, or a failed registration.
    """
    rest = _check_rest(layout, rest_positions_mm)
    sel = [int(i) for i in selected_indices]
    coef = np.asarray(coefficients, dtype=np.float64)
    if coef.ndim != 2 or coef.shape != (len(sel), layout.n_markers):
        raise MeshError(
            f"coefficients have shape {coef.shape}, expected ({len(sel)}, {layout.n_markers})"
        )
    if any(i < 0 or i >= layout.n_markers for i in sel):
        raise MeshError(f"selected index out of range 0..{layout.n_markers - 1}: {sel}")
    if spec == "default":
        surface = build_default_surface(layout, rest, target_vertices=target_vertices)
    else:
        surface = register_mesh(spec, layout, rest)
    w_all = marker_basis_weights(
        surface.vertices_mm, surface.faces, surface.marker_vertex_indices
    )
    return MeshData(
        vertices_mm=surface.vertices_mm,
        faces=surface.faces,
        weights=region_weights(w_all, coef),
        marker_vertex_indices=surface.marker_vertex_indices,
        source=surface.source,
        registration_residual_mm=surface.registration_residual_mm,
    )


def region_weights(w_all: FloatArray, coefficients: FloatArray) -> FloatArray:
    """Region weights ``W = W_all @ C.T``.

    Parameters
    ----------
    w_all : ndarray, shape (V, n)
        Surface interpolation basis of the markers (identity at marker vertices).
    coefficients : ndarray, shape (k, n)

    Returns
    -------
    ndarray, shape (V, k)
    """
    return np.ascontiguousarray(w_all @ np.asarray(coefficients, dtype=np.float64).T)


_ALL_WEIGHTS_CACHE: weakref.WeakKeyDictionary[object, FloatArray] = (
    weakref.WeakKeyDictionary()
)


def all_marker_weights(mesh: MeshData) -> FloatArray:
    """The all-marker basis ``W_all`` (V x n) of a mesh, cached per mesh object.

    The ground-truth face is ``vertices_mm + W_all @ disp_all_mm``: the same
    surface interpolation driven by every recorded marker instead of the
    selected ones. It is not stored in the model file (it does not depend on
    the model), so it is recomputed here (about a second for 10k vertices)
    and cached for the life of ``mesh``.

    Parameters
    ----------
    mesh : MeshData

    Returns
    -------
    ndarray, shape (V, n), read-only
    """
    try:
        return _ALL_WEIGHTS_CACHE[mesh]
    except (KeyError, TypeError):
        pass
    w_all = marker_basis_weights(mesh.vertices_mm, mesh.faces, mesh.marker_vertex_indices)
    w_all.setflags(write=False)
    # An object that cannot be weakly referenced is simply not cached.
    with contextlib.suppress(TypeError):
        _ALL_WEIGHTS_CACHE[mesh] = w_all
    return w_all


# --------------------------------------------------------------------------
# surface interpolation


def cotangent_laplacian(
    vertices_mm: FloatArray, faces: NDArray[np.integer]
) -> tuple[sp.csr_matrix, FloatArray]:
    """Cotangent stiffness matrix and lumped vertex areas.

    Parameters
    ----------
    vertices_mm : ndarray, shape (V, 3)
    faces : ndarray, shape (F, 3)

    Returns
    -------
    L : scipy.sparse.csr_matrix, shape (V, V)
        Symmetric positive semi-definite: ``x^T L x`` is the Dirichlet energy,
        rows sum to zero.
    area_mm2 : ndarray, shape (V,)
        A third of the area of the triangles around each vertex (mm^2),
        floored so that isolated vertices keep an invertible mass.
    """
    v = np.asarray(vertices_mm, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = v.shape[0]
    rows: list[IntArray] = []
    cols: list[IntArray] = []
    vals: list[FloatArray] = []
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    double_area = np.maximum(np.linalg.norm(cross, axis=1), 1e-12)
    for a in range(3):
        i, j, o = f[:, (a + 1) % 3], f[:, (a + 2) % 3], f[:, a]
        e1 = v[i] - v[o]
        e2 = v[j] - v[o]
        # cot of the angle at o, opposite edge (i, j); clipped because a
        # near-degenerate triangle in a user's mesh must not blow up the system.
        cot = np.clip(np.einsum("ij,ij->i", e1, e2) / double_area, -1e3, 1e3)
        w = 0.5 * cot
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-w, -w, w, w]
    lap = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    area = np.zeros(n)
    np.add.at(area, f.ravel(), np.repeat(double_area / 6.0, 3))
    floor = max(float(np.mean(area[area > 0])) * 1e-3, 1e-9) if np.any(area > 0) else 1.0
    return lap, np.maximum(area, floor)


def marker_basis_weights(
    vertices_mm: FloatArray,
    faces: NDArray[np.integer],
    marker_vertex_indices: NDArray[np.integer],
    *,
    tension_length_mm: float | None = DEFAULT_TENSION_LENGTH_MM,
) -> FloatArray:
    """Biharmonic interpolation (under tension) of the identity on the marker vertices.

    Column ``i`` is 1 at marker ``i``'s vertex, 0 at the other markers'
    vertices, and minimises ``x^T (L M^-1 L + L / l^2) x`` over the surface
    elsewhere: the thin-plate energy plus a little membrane tension with
    length scale ``l``. Below ``l`` the thin-plate term rules (smooth, no
    spike at a marker); beyond it the tension damps the overshoot of pure
    biharmonic extrapolation (about 35 % of the unit at the rim for the
    default face, 9 % with ``l = 4 mm``). Vertices in a connected component
    without any marker get zero weight (they cannot be driven).

    Parameters
    ----------
    vertices_mm : ndarray, shape (V, 3)
    faces : ndarray, shape (F, 3)
    marker_vertex_indices : ndarray, shape (n,)
        Distinct vertex indices.
    tension_length_mm : float or None, optional
        ``l`` in mm; None for pure biharmonic interpolation.

    Returns
    -------
    ndarray, shape (V, n)
        Rows sum to 1 (a rigid shift of all markers shifts the mesh rigidly).

    Raises
    ------
    MeshError
        When two markers share a vertex.
    """
    mv = np.asarray(marker_vertex_indices, dtype=np.int64)
    n_vert = np.asarray(vertices_mm).shape[0]
    n_mark = mv.shape[0]
    if len(np.unique(mv)) != n_mark:
        raise MeshError("two markers map to the same mesh vertex; the mesh is too coarse")
    if n_mark and (mv.min() < 0 or mv.max() >= n_vert):
        raise MeshError("a marker vertex index is out of range")
    lap, area = cotangent_laplacian(vertices_mm, faces)
    bilap = lap.T @ sp.diags(1.0 / area) @ lap
    if tension_length_mm is not None:
        if tension_length_mm <= 0:
            raise MeshError(f"tension_length_mm must be positive, got {tension_length_mm}")
        bilap = bilap + lap / float(tension_length_mm) ** 2
    bilap = bilap.tocsr()

    out = np.zeros((n_vert, n_mark))
    out[mv, np.arange(n_mark)] = 1.0
    # Only components that contain a marker can be solved for; the rest stay 0.
    adjacency = (lap != 0).astype(np.int8)
    _, labels = connected_components(adjacency, directed=False)
    driven = np.isin(labels, np.unique(labels[mv]))
    free = np.flatnonzero(driven & ~np.isin(np.arange(n_vert), mv))
    if free.size:
        a_ff = bilap[free][:, free].tocsc()
        a_fc = bilap[free][:, mv]
        # A tiny ridge keeps SuperLU happy on meshes with nearly free flaps.
        a_ff = a_ff + sp.identity(free.size, format="csc") * (1e-12 * abs(a_ff).max())
        rhs = -(a_fc @ np.eye(n_mark))
        out[free] = splu(a_ff).solve(np.asarray(rhs))
    return out


# --------------------------------------------------------------------------
# the default surface


def build_default_surface(
    layout: Layout,
    rest_positions_mm: FloatArray,
    *,
    target_vertices: int = DEFAULT_TARGET_VERTICES,
) -> FaceSurface:
    """The embedded face surface through the markers' rest positions.

    Parameters
    ----------
    layout : Layout
        Region labels place the holes: markers of region ``"mouth"`` give the
        mouth slot (between the leftmost and rightmost of them); each marker
        whose region contains ``"eyelid"`` gets an eye opening below it, sized
        from the ``"orbit"`` markers on the same side. A layout without these
        regions gets a surface without those holes.
    rest_positions_mm : ndarray, shape (n, 3)
    target_vertices : int, optional
        Approximate number of vertices (at least 500).

    Returns
    -------
    FaceSurface

    Raises
    ------
    MeshError
        When a marker falls inside a hole or two markers nearly coincide in
        the frontal plane.
    """
    rest = _check_rest(layout, rest_positions_mm)
    if target_vertices < 500:
        raise MeshError(f"target_vertices must be at least 500, got {target_vertices}")
    xy = rest[:, :2]
    holes = _face_holes(layout, rest)
    outer = _outer_boundary(xy)
    area = _polygon_area(outer) - sum(_polygon_area(h) for h in holes)
    spacing = math.sqrt(2.0 * area / (math.sqrt(3.0) * target_vertices))
    for _ in range(3):  # the boundary points shift the count; correct the spacing
        points, marker_rows = _sample_domain(xy, outer, holes, spacing, layout)
        ratio = points.shape[0] / target_vertices
        if abs(ratio - 1.0) < 0.03:
            break
        spacing *= math.sqrt(ratio)
    tri = Delaunay(points)
    faces = tri.simplices.astype(np.int64)
    centroids = points[faces].mean(axis=1)
    keep = np.ones(len(faces), dtype=bool)
    for hole in holes:
        keep &= ~_points_in_polygon(centroids, hole)
    faces = faces[keep]
    # Orient counter-clockwise in (x, y) so the normals point out of the face (+z).
    p = points[faces]
    signed = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (
        p[:, 2, 0] - p[:, 0, 0]
    ) * (p[:, 1, 1] - p[:, 0, 1])
    faces[signed < 0] = faces[signed < 0][:, [0, 2, 1]]
    used = np.unique(faces)
    remap = -np.ones(points.shape[0], dtype=np.int64)
    remap[used] = np.arange(used.size)
    points = points[used]
    faces = remap[faces]
    marker_rows = remap[marker_rows]
    if np.any(marker_rows < 0):
        raise MeshError("a marker ended up outside the triangulated face")

    z = _height_field(rest, points)
    vertices = np.column_stack([points, z])
    vertices[marker_rows] = rest  # exact, not just interpolated to round-off
    return FaceSurface(
        vertices_mm=vertices,
        faces=faces.astype(np.int32),
        marker_vertex_indices=marker_rows.astype(np.int64),
        source="default",
        registration_residual_mm=0.0,
    )


def _height_field(rest: FloatArray, points_xy: FloatArray) -> FloatArray:
    """Quadric plus thin-plate residual through the markers' depths (mm)."""
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    design = np.column_stack([np.ones_like(x), x, y, x * x, y * y, x * y])
    quad, *_ = np.linalg.lstsq(design, z, rcond=None)
    px, py = points_xy[:, 0], points_xy[:, 1]
    base = np.column_stack([np.ones_like(px), px, py, px * px, py * py, px * py]) @ quad
    residual = z - design @ quad
    rbf = RBFInterpolator(rest[:, :2], residual, kernel="thin_plate_spline", degree=1)
    # Far outside the markers the thin-plate residual grows like r^2 log r;
    # fade it out past the rim so the quadric alone bends the face back.
    tree = cKDTree(rest[:, :2])
    dist, _ = tree.query(points_xy)
    fade = np.clip(1.0 - (dist - 8.0) / 20.0, 0.0, 1.0)
    # Beyond the outermost markers the skin turns away toward the ears and
    # under the jaw; a quadratic roll-off keeps the rim from looking like a mask.
    hull = ConvexHull(rest[:, :2])
    outside_mm = np.max(points_xy @ hull.equations[:, :2].T + hull.equations[:, 2], axis=1)
    roll_off = 0.06 * np.maximum(outside_mm, 0.0) ** 2
    out: FloatArray = base + fade * rbf(points_xy) - roll_off
    return out


@dataclass(frozen=True)
class _Hole:
    polygon: FloatArray  # (m, 2), closed implicitly, counter-clockwise
    name: str


def _face_holes(layout: Layout, rest: FloatArray) -> list[FloatArray]:
    holes: list[_Hole] = []
    regions = [r.lower() for r in layout.regions]
    mouth = [i for i, r in enumerate(regions) if r == "mouth"]
    if len(mouth) >= 3:
        m_xy = rest[mouth, :2]
        c_left = m_xy[np.argmax(m_xy[:, 0])]
        c_right = m_xy[np.argmin(m_xy[:, 0])]
        axis = c_left - c_right
        length = float(np.linalg.norm(axis))
        unit = axis / length
        normal = np.array([-unit[1], unit[0]])
        gaps = np.abs((m_xy - c_right) @ normal)
        gap = float(np.min(gaps[gaps > 1e-6])) if np.any(gaps > 1e-6) else 6.0
        half_width = float(np.clip(0.2 * gap, 0.5, 2.0))
        holes.append(_Hole(_slot(c_right, c_left, half_width), "mouth"))
    orbit = [i for i, r in enumerate(regions) if "orbit" in r]
    for i, r in enumerate(regions):
        if "eyelid" not in r:
            continue
        lid = rest[i, :2]
        same_side = [j for j in orbit if np.sign(rest[j, 0]) == np.sign(lid[0])]
        drop = float(lid[1] - np.mean(rest[same_side, 1])) if same_side else 20.0
        drop = float(np.clip(drop, 8.0, 40.0))
        centre = lid - np.array([0.0, 0.33 * drop])
        eye = _ellipse(centre, 0.6 * drop, 0.17 * drop)
        holes.append(_Hole(eye, f"eye below {layout.names[i]}"))
    for hole in holes:
        inside = _points_in_polygon(rest[:, :2], hole.polygon)
        if np.any(inside):
            names = ", ".join(layout.names[j] for j in np.flatnonzero(inside))
            raise MeshError(
                f"marker(s) {names} lie inside the {hole.name} opening of the default face"
            )
    return [h.polygon for h in holes]


def _slot(a: FloatArray, b: FloatArray, half_width: float) -> FloatArray:
    """A stadium from a to b whose round ends pass through a and b (the lip corners)."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    unit = axis / length
    normal = np.array([-unit[1], unit[0]])
    r = half_width
    # The end caps are centred r inside the corners so the corners are on the rim.
    ca, cb = a + unit * r, b - unit * r
    cap = np.linspace(-np.pi / 2, np.pi / 2, 9)
    pts = [cb + r * (np.cos(t) * unit + np.sin(t) * normal) for t in cap]  # round end at b
    pts += [ca + r * (-np.cos(t) * unit - np.sin(t) * normal) for t in cap]  # round end at a
    return _resample_closed(np.array(pts), None)


def _ellipse(centre: FloatArray, rx: float, ry: float) -> FloatArray:
    t = np.linspace(0.0, 2 * np.pi, 400, endpoint=False)
    return np.column_stack([centre[0] + rx * np.cos(t), centre[1] + ry * np.sin(t)])


def _outer_boundary(xy: FloatArray) -> FloatArray:
    """A convex super-ellipse round the markers with a margin (mm)."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = np.maximum(0.5 * (hi - lo), 10.0)
    expo = 2.6
    rel = np.abs((xy - centre) / half)
    radius = float(np.max((rel**expo).sum(axis=1) ** (1.0 / expo)))
    scale = half * radius + 8.0  # 8 mm of skin beyond the outermost marker
    t = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    return np.column_stack(
        [
            centre[0] + scale[0] * np.sign(c) * np.abs(c) ** (2.0 / expo),
            centre[1] + scale[1] * np.sign(s) * np.abs(s) ** (2.0 / expo),
        ]
    )


def _resample_closed(poly: FloatArray, spacing: float | None) -> FloatArray:
    """Resample a closed polyline at about ``spacing`` (or densify to 600 points)."""
    closed = np.vstack([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    count = 600 if spacing is None else max(int(round(total / spacing)), 8)
    s = np.linspace(0.0, total, count, endpoint=False)
    return np.column_stack(
        [np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])]
    )


def _resample_curvature(poly: FloatArray, spacing: float) -> FloatArray:
    """Resample a closed convex curve with spacing shrunk where it bends sharply.

    Sharp ends (the eye corners, the round ends of the mouth slot) need
    points closer than half their radius of curvature, or the Delaunay
    triangulation may bridge the hole instead of following its rim.
    """
    dense = _resample_closed(poly, None)
    nxt, prv = np.roll(dense, -1, axis=0), np.roll(dense, 1, axis=0)
    a = np.linalg.norm(nxt - dense, axis=1)
    b = np.linalg.norm(dense - prv, axis=1)
    c = np.linalg.norm(nxt - prv, axis=1)
    fwd, back = nxt - dense, prv - dense
    cross = np.abs(fwd[:, 0] * back[:, 1] - fwd[:, 1] * back[:, 0])
    radius = np.where(cross > 1e-12, a * b * c / (2.0 * np.maximum(cross, 1e-12)), np.inf)
    local = np.minimum(spacing, 0.5 * radius)
    seg = 0.5 * (a + np.roll(a, 1))
    cum = np.concatenate([[0.0], np.cumsum(seg / local)])
    count = max(int(math.ceil(cum[-1])), 8)
    targets = np.linspace(0.0, cum[-1], count, endpoint=False)
    idx = np.searchsorted(cum, targets, side="right") - 1
    return dense[np.clip(idx, 0, len(dense) - 1)]


def _sample_domain(
    xy: FloatArray,
    outer: FloatArray,
    holes: list[FloatArray],
    spacing: float,
    layout: Layout,
) -> tuple[FloatArray, IntArray]:
    """Points of the triangulation and the row of each marker among them."""
    h = spacing
    outer_pts = _resample_closed(outer, h)
    hole_pts = [_resample_curvature(hole, h) for hole in holes]
    rim = np.vstack([outer_pts, *hole_pts]) if hole_pts else outer_pts
    rim_is_hole = np.concatenate(
        [np.zeros(len(outer_pts), bool)] + [np.ones(len(p), bool) for p in hole_pts]
    )
    lo, hi = outer.min(axis=0), outer.max(axis=0)
    dy = h * math.sqrt(3.0) / 2.0
    rows = np.arange(lo[1], hi[1] + dy, dy)
    lattice = []
    for r, y in enumerate(rows):
        xs = np.arange(lo[0] + (0.5 * h if r % 2 else 0.0), hi[0] + h, h)
        lattice.append(np.column_stack([xs, np.full_like(xs, y)]))
    grid = np.vstack(lattice)
    grid = grid[_points_in_polygon(grid, outer)]
    for hole in holes:
        grid = grid[~_points_in_polygon(grid, hole)]
    # Keep lattice points off the rims: far enough that every rim edge stays
    # a Delaunay edge (its diametral circle is empty), so holes are not bridged.
    d_rim, idx_rim = cKDTree(rim).query(grid)
    grid = grid[d_rim > np.where(rim_is_hole[idx_rim], 0.8 * h, 0.6 * h)]

    rim = rim.copy()
    marker_rows = np.empty(len(xy), dtype=np.int64)
    d_to_rim, nearest_rim = cKDTree(rim).query(xy)
    extra: list[FloatArray] = []
    n_rim = len(rim)
    snapped: dict[int, int] = {}
    for i, (d, j) in enumerate(zip(d_to_rim, nearest_rim, strict=True)):
        if d < 0.35 * h and rim_is_hole[j]:
            # A marker on a hole's rim (a lip corner) becomes that rim point.
            if int(j) in snapped:
                other = layout.names[snapped[int(j)]]
                raise MeshError(f"markers {other} and {layout.names[i]} are too close together")
            snapped[int(j)] = i
            rim[j] = xy[i]
            marker_rows[i] = j
        elif d < 0.6 * h:
            raise MeshError(
                f"marker {layout.names[i]} is {d:.2f} mm from the rim of the default face; "
                "too close to triangulate"
            )
        else:
            marker_rows[i] = -1
    free_markers = np.flatnonzero(marker_rows < 0)
    if free_markers.size:
        tree = cKDTree(xy[free_markers])
        d_grid, _ = tree.query(grid)
        grid = grid[d_grid > 0.6 * h]
        pair = cKDTree(xy).query_pairs(0.3 * h)
        if pair:
            a, b = sorted(next(iter(pair)))
            raise MeshError(
                f"markers {layout.names[a]} and {layout.names[b]} nearly coincide in the frontal "
                "plane; the default face cannot separate them"
            )
        extra.append(xy[free_markers])
        marker_rows[free_markers] = n_rim + np.arange(free_markers.size)
    points = np.vstack([rim, *extra, grid])
    return points, marker_rows


def _points_in_polygon(points: FloatArray, polygon: FloatArray) -> NDArray[np.bool_]:
    """Even-odd rule, vectorised over points (loops over polygon edges)."""
    x, y = points[:, 0], points[:, 1]
    inside = np.zeros(len(points), dtype=bool)
    px, py = polygon[:, 0], polygon[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    for ax, ay, bx, by in zip(px, py, qx, qy, strict=True):
        crosses = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = ax + (y - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (x < x_at)
    return inside


def _polygon_area(poly: FloatArray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


# --------------------------------------------------------------------------
# a user's mesh


def register_mesh(
    path: str | Path, layout: Layout, rest_positions_mm: FloatArray
) -> FaceSurface:
    """Read an OBJ/PLY mesh and bring it onto the markers by a similarity fit.

    Correspondences come from a sidecar file ``<mesh>.markers.json`` beside
    the mesh when there is one: a JSON object mapping marker names to vertex
    indices of the file, at least 3 markers not on one line. The mesh is
    fitted (rotation, uniform scale, translation) to those markers' rest
    positions. Without a sidecar the mesh must already face +z with y up
    (head coordinates, any unit and origin): an initial fit matches the
    bounding boxes, then iterated closest points (each marker's nearest
    vertex, refit, repeat) refine the similarity.

    Each marker's vertex is its sidecar vertex, else the vertex nearest to
    its rest position after the fit; vertices are not moved onto the
    markers, so the mesh keeps its shape and the residual is reported.

    Parameters
    ----------
    path : str or Path
        An OBJ or PLY file readable by trimesh.
    layout : Layout
    rest_positions_mm : ndarray, shape (n, 3)

    Returns
    -------
    FaceSurface
        ``registration_residual_mm`` is the RMS distance between the
        markers' rest positions and their vertices after the fit.

    Raises
    ------
    MeshError
        Unreadable file, a bad sidecar, or two markers on one vertex.
    """
    import trimesh  # deferred: only a user's mesh needs it

    p = Path(path)
    rest = _check_rest(layout, rest_positions_mm)
    if not p.is_file():
        raise MeshError(f"{p}: no such mesh file (expected 'default' or an OBJ/PLY path)")
    try:
        loaded = trimesh.load(str(p), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for a bad file
        raise MeshError(f"{p}: cannot read mesh: {exc}") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[0] < 3 or faces.ndim != 2 or faces.shape[0] < 1:
        raise MeshError(f"{p}: the file holds no triangles")
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"{p}: vertex coordinates must be finite")

    sidecar = p.with_name(p.name + SIDECAR_SUFFIX)
    fixed: dict[int, int] = {}
    if sidecar.is_file():
        fixed = _read_sidecar(sidecar, layout, vertices.shape[0])
        src = vertices[list(fixed.values())]
        dst = rest[list(fixed.keys())]
        scale, rot, trans = _fit_similarity(src, dst, where=str(sidecar))
    else:
        scale, rot, trans = _fit_by_closest_points(vertices, rest, where=str(p))
    moved = scale * vertices @ rot.T + trans

    _, nearest = cKDTree(moved).query(rest)
    marker_rows = np.asarray(nearest, dtype=np.int64)
    for i, v in fixed.items():
        marker_rows[i] = v
    if len(np.unique(marker_rows)) != len(marker_rows):
        counts = np.bincount(marker_rows)
        dup = np.flatnonzero(counts[marker_rows] > 1)
        names = ", ".join(layout.names[i] for i in dup[:6])
        raise MeshError(
            f"{p}: markers {names} map to the same vertex; the mesh is too coarse or "
            f"misregistered (add a sidecar {sidecar.name})"
        )
    residual = float(np.sqrt(np.mean(np.sum((moved[marker_rows] - rest) ** 2, axis=1))))
    return FaceSurface(
        vertices_mm=moved,
        faces=faces.astype(np.int32),
        marker_vertex_indices=marker_rows,
        source=p.name,
        registration_residual_mm=residual,
    )


def _read_sidecar(path: Path, layout: Layout, n_vertices: int) -> dict[int, int]:
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise MeshError(f"{path}: cannot read marker correspondences: {exc}") from None
    if not isinstance(raw, dict):
        raise MeshError(f"{path}: expected a JSON object {{marker name: vertex index}}")
    out: dict[int, int] = {}
    for name, vertex in raw.items():
        if name not in layout.names:
            raise MeshError(f"{path}: marker {name!r} is not in layout {layout.name!r}")
        if not isinstance(vertex, int) or not 0 <= vertex < n_vertices:
            raise MeshError(
                f"{path}: marker {name!r}: vertex {vertex!r} is not in 0..{n_vertices - 1}"
            )
        out[layout.index_of_name(name)] = vertex
    if len(out) < 3:
        raise MeshError(f"{path}: need at least 3 marker correspondences, got {len(out)}")
    return out


def _fit_similarity(
    src: FloatArray, dst: FloatArray, *, where: str
) -> tuple[float, FloatArray, FloatArray]:
    """Umeyama: scale s, rotation R, translation t minimising |s R src + t - dst|."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    var = float(np.sum(a * a)) / len(src)
    if var <= 1e-12:
        raise MeshError(f"{where}: the corresponding points coincide; cannot fit a similarity")
    u, sing, vt = np.linalg.svd(b.T @ a / len(src))
    if sing[1] <= 1e-9 * sing[0]:
        raise MeshError(f"{where}: the corresponding points lie on one line")
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    rot = u @ np.diag(d) @ vt
    scale = float(np.sum(sing * d)) / var
    trans = mu_d - scale * rot @ mu_s
    return scale, rot, trans


def _fit_by_closest_points(
    vertices: FloatArray, rest: FloatArray, *, where: str
) -> tuple[float, FloatArray, FloatArray]:
    """Scale search around the bounding-box ratio, rigid closest points at each scale.

    Closest-point iterations that also fit the scale drift toward a shrunken
    local minimum (a smaller mesh pulls every marker's nearest vertex
    inward), and a mesh usually extends beyond its markers (forehead, ears,
    neck), so the marker-to-mesh box ratio only bounds the scale from below.
    So the scale is searched (a grid over 90-200 % of that ratio, then a bounded 1-D
    minimisation), each candidate refined by rigid closest-point iterations;
    the final similarity is the least-squares fit to the matched vertices.
    """
    from scipy.optimize import minimize_scalar

    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    m_lo, m_hi = rest.min(axis=0), rest.max(axis=0)
    extent = float(np.linalg.norm((hi - lo)[:2]))
    if extent <= 0:
        raise MeshError(f"{where}: the mesh is flat in x and y; cannot place it on the face")
    box_scale = float(np.linalg.norm((m_hi - m_lo)[:2])) / extent
    tree = cKDTree(vertices)
    centre = 0.5 * (lo + hi)

    def rigid_icp(scale: float) -> tuple[float, IntArray]:
        rot = np.eye(3)
        # Centre in x and y; in z put the mesh's front (max z) on the markers' front.
        trans = np.array(
            [
                0.5 * (m_lo[0] + m_hi[0]) - scale * centre[0],
                0.5 * (m_lo[1] + m_hi[1]) - scale * centre[1],
                m_hi[2] - scale * hi[2],
            ]
        )
        previous = np.inf
        idx = np.zeros(len(rest), dtype=np.int64)
        err = np.inf
        for _ in range(60):
            _, found = tree.query((rest - trans) @ rot / scale)
            idx = np.asarray(found, dtype=np.int64)
            rot, trans = _fit_rigid(scale * vertices[idx], rest)
            moved = scale * vertices[idx] @ rot.T + trans
            err = float(np.mean(np.sum((moved - rest) ** 2, axis=1)))
            if previous - err <= 1e-10 * max(previous, 1.0):
                break
            previous = err
        return err, idx

    factors = np.linspace(0.9, 2.0, 45)
    errors = [rigid_icp(box_scale * f)[0] for f in factors]
    i = int(np.argmin(errors))
    lo_f, hi_f = factors[max(i - 1, 0)], factors[min(i + 1, len(factors) - 1)]
    res = minimize_scalar(
        lambda f: rigid_icp(box_scale * f)[0], bounds=(lo_f, hi_f), method="bounded",
        options={"xatol": 1e-5},
    )
    best_f = float(res.x) if res.fun < errors[i] else float(factors[i])
    _, idx = rigid_icp(box_scale * best_f)
    return _fit_similarity(vertices[idx], rest, where=where)


def _fit_rigid(src: FloatArray, dst: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Kabsch: rotation R and translation t minimising |R src + t - dst|."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    rot = u @ np.diag(d) @ vt
    return rot, mu_d - rot @ mu_s


# --------------------------------------------------------------------------
# topology helpers


def boundary_loops(faces: NDArray[np.integer]) -> list[IntArray]:
    """Closed boundary loops of a triangle mesh (vertex indices, in order).

    Parameters
    ----------
    faces : ndarray, shape (F, 3)

    Returns
    -------
    list of ndarray
        One array per loop. A manifold disc with h holes has h + 1 loops.

    Raises
    ------
    MeshError
        When the boundary is not a set of simple loops (non-manifold rim).
    """
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[counts[inverse.ravel()] == 1]
    nxt: dict[int, int] = {}
    for a, b in boundary:
        if int(a) in nxt:
            raise MeshError(f"vertex {int(a)} starts two boundary edges: the rim is not manifold")
        nxt[int(a)] = int(b)
    loops: list[IntArray] = []
    seen: set[int] = set()
    for start in nxt:
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        cur = nxt[start]
        while cur != start:
            if cur in seen or cur not in nxt:
                raise MeshError(f"boundary through vertex {cur} does not close into a loop")
            loop.append(cur)
            seen.add(cur)
            cur = nxt[cur]
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def _check_rest(layout: Layout, rest_positions_mm: FloatArray) -> FloatArray:
    rest = np.asarray(rest_positions_mm, dtype=np.float64)
    if rest.shape != (layout.n_markers, 3):
        raise MeshError(
            f"rest_positions_mm has shape {rest.shape}, expected ({layout.n_markers}, 3) "
            f"for layout {layout.name!r}"
        )
    bad = np.flatnonzero(~np.all(np.isfinite(rest), axis=1))
    if bad.size:
        names = ", ".join(layout.names[i] for i in bad[:6])
        raise MeshError(f"rest position of marker(s) {names} is not finite")
    return rest
