"""Surface interpolation of the markers' displacements: the region weights of the mesh.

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
import weakref

import numpy as np
import scipy.sparse as sp
from facestream.calibration.mesh_types import FloatArray, IntArray, MeshError
from facestream.calibration.model_file import MeshData
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

__all__ = [
    "DEFAULT_TENSION_LENGTH_MM",
    "all_marker_weights",
    "cotangent_laplacian",
    "marker_basis_weights",
    "region_weights",
    "surface_interpolation",
]

DEFAULT_TENSION_LENGTH_MM = 4.0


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


_ALL_WEIGHTS_CACHE: weakref.WeakKeyDictionary[object, FloatArray] = weakref.WeakKeyDictionary()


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
    n_mark = np.asarray(marker_vertex_indices).shape[0]
    return surface_interpolation(
        vertices_mm,
        faces,
        marker_vertex_indices,
        np.eye(n_mark),
        tension_length_mm=tension_length_mm,
    )


def surface_interpolation(
    vertices_mm: FloatArray,
    faces: NDArray[np.integer],
    marker_vertex_indices: NDArray[np.integer],
    values_at_markers: FloatArray,
    *,
    tension_length_mm: float | None = DEFAULT_TENSION_LENGTH_MM,
) -> FloatArray:
    """Interpolate values given at the marker vertices over the surface.

    The interpolant of :func:`marker_basis_weights` applied to any values:
    ``surface_interpolation(v, f, mv, X) == marker_basis_weights(v, f, mv) @ X``
    up to rounding, because the interpolation is linear in the constrained
    values. Solving for X's c columns directly costs c right-hand sides
    instead of n: the region weights (``X = Cᵀ``, c = k) take k = 10 solves,
    not 57.

    Cost. The free-vertex block of the energy is symmetric positive
    definite, so SuperLU runs in its symmetric mode (minimum-degree ordering
    of Aᵀ + A, diagonal pivots): less fill than its default column ordering
    for a general matrix, hence a faster factorisation and faster solves.

    Parameters
    ----------
    vertices_mm : ndarray, shape (V, 3)
    faces : ndarray, shape (F, 3)
    marker_vertex_indices : ndarray, shape (n,)
        Distinct vertex indices.
    values_at_markers : ndarray, shape (n, c)
        Value of each of c functions at each marker's vertex.
    tension_length_mm : float or None, optional
        ``l`` in mm; None for pure biharmonic interpolation.

    Returns
    -------
    ndarray, shape (V, c)
        Equal to ``values_at_markers`` at the marker vertices, 0 on
        components without a marker.

    Raises
    ------
    MeshError
        When two markers share a vertex, an index is out of range, or the
        values' shape does not match the markers.
    """
    mv = np.asarray(marker_vertex_indices, dtype=np.int64)
    n_vert = np.asarray(vertices_mm).shape[0]
    n_mark = mv.shape[0]
    values = np.asarray(values_at_markers, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] != n_mark:
        raise MeshError(f"values at the markers have shape {values.shape}, expected ({n_mark}, c)")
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

    out = np.zeros((n_vert, values.shape[1]))
    out[mv] = values
    # Only components that contain a marker can be solved for; the rest stay 0.
    adjacency = (lap != 0).astype(np.int8)
    _, labels = connected_components(adjacency, directed=False)
    driven = np.isin(labels, np.unique(labels[mv]))
    is_marker = np.zeros(n_vert, dtype=bool)
    is_marker[mv] = True
    free = np.flatnonzero(driven & ~is_marker)
    if free.size and values.shape[1]:
        rows = bilap[free]
        a_ff = rows[:, free].tocsc()
        a_fc = rows[:, mv]
        # A tiny ridge keeps SuperLU happy on meshes with nearly free flaps.
        a_ff = a_ff + sp.identity(free.size, format="csc") * (1e-12 * abs(a_ff).max())
        rhs = -np.asarray(a_fc @ values)
        lu = splu(
            a_ff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
        out[free] = lu.solve(rhs)
    return out
