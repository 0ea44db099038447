"""A user's mesh (OBJ/PLY), brought onto the markers by a similarity fit.

With a sidecar of marker-to-vertex correspondences the fit is closed-form
(Umeyama: the rotation of :func:`facestream.calibration.kabsch.solve_rigid`,
then the scale); without one, a scale search with rigid closest-point
iterations at each scale. See :func:`register_mesh`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from facestream.calibration.kabsch import solve_rigid
from facestream.calibration.layout import Layout
from facestream.calibration.mesh_types import (
    FaceSurface,
    FloatArray,
    IntArray,
    MeshError,
    checked_rest_positions,
)
from scipy.spatial import cKDTree

__all__ = ["SIDECAR_SUFFIX", "register_mesh"]

SIDECAR_SUFFIX = ".markers.json"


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
    rest = checked_rest_positions(layout, rest_positions_mm)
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
    """Umeyama: scale s, rotation R, translation t minimising |s R src + t - dst|.

    The rotation does not depend on the scale: it is the rigid fit's
    (:func:`facestream.calibration.kabsch.solve_rigid`, with its degeneracy
    rule); the scale is then ``sum (d_i - d̄) · R (s_i - s̄) / sum |s_i - s̄|^2``.
    """
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    var = float(np.sum(a * a)) / len(src)
    if var <= 1e-12:
        raise MeshError(f"{where}: the corresponding points coincide; cannot fit a similarity")
    fit = solve_rigid(a[None], b)
    if not fit.ok[0]:
        raise MeshError(f"{where}: the corresponding points lie on one line")
    rot = fit.rotation[0]
    scale = float(np.sum(b * (a @ rot.T))) / (len(src) * var)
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
            fit = solve_rigid(scale * vertices[idx][None], rest)
            if fit.ok[0]:  # else the matches lie on a line: keep the last pose
                rot, trans = fit.rotation[0], fit.translation_mm[0]
            moved = scale * vertices[idx] @ rot.T + trans
            err = float(np.mean(np.sum((moved - rest) ** 2, axis=1)))
            if not fit.ok[0] or previous - err <= 1e-10 * max(previous, 1.0):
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
