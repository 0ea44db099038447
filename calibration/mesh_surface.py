"""The default face surface: a height field through the markers, with holes.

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
:func:`facestream.calibration.mesh_registration.register_mesh`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from facestream.calibration.layout import Layout
from facestream.calibration.mesh_types import (
    FaceSurface,
    FloatArray,
    IntArray,
    MeshError,
    checked_rest_positions,
)
from numpy.typing import NDArray
from scipy.interpolate import RBFInterpolator
from scipy.spatial import ConvexHull, Delaunay, cKDTree

__all__ = ["DEFAULT_TARGET_VERTICES", "boundary_loops", "build_default_surface"]

DEFAULT_TARGET_VERTICES = 10_000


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
    rest = checked_rest_positions(layout, rest_positions_mm)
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
    signed = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (
        p[:, 1, 1] - p[:, 0, 1]
    )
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
    return np.column_stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])])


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
    """Even-odd rule: True for the points inside the closed polygon.

    An edge from a to b flips a point when the point's y lies in the
    half-open band between ay and by and the point is left of the edge's x
    there. The points are sorted by y once, so each edge touches only the
    points in its band (found by bisection): the work is about the number of
    points times the edges a horizontal line crosses, not times all edges.
    The crossing test and its arithmetic are those of the plain loop over
    every point, so the answer is the same to the bit.
    """
    pts = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    order = np.argsort(pts[:, 1], kind="stable")
    ys = pts[order, 1]
    xs = pts[order, 0]
    inside_sorted = np.zeros(len(pts), dtype=bool)
    ax, ay = poly[:, 0], poly[:, 1]
    bx, by = np.roll(ax, -1), np.roll(ay, -1)
    # (ay > y) != (by > y)  <=>  min(ay, by) <= y < max(ay, by).
    starts = np.searchsorted(ys, np.minimum(ay, by), side="left")
    stops = np.searchsorted(ys, np.maximum(ay, by), side="left")
    for e in np.flatnonzero(stops > starts):
        band = slice(int(starts[e]), int(stops[e]))
        y = ys[band]
        x_at = ax[e] + (y - ay[e]) * (bx[e] - ax[e]) / (by[e] - ay[e])
        inside_sorted[band] ^= xs[band] < x_at
    inside = np.empty(len(pts), dtype=bool)
    inside[order] = inside_sorted
    return inside


def _polygon_area(poly: FloatArray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


# --------------------------------------------------------------------------
# topology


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
