"""The dense face mesh and its region weights.

Lucero & Munhall express every marker's displacement as a linear combination
of the selected markers' displacements (the region coefficients ``C``,
shape ``(k, n)``) and note that the regions "may be extended to arbitrary
facial points by interpolation". This module and the four beside it do that
extension for a dense surface of about ten thousand vertices.

The surface (:mod:`facestream.calibration.mesh_surface`)
    A height field over a face-shaped domain through the markers' rest
    positions, with the mouth and eyes as holes; a user's own OBJ/PLY mesh is
    registered to the markers by a similarity fit instead
    (:mod:`facestream.calibration.mesh_registration`).

The weights (:mod:`facestream.calibration.mesh_weights`)
    Displacement is interpolated *over the surface*, not through the air:
    biharmonic interpolation under a little tension of the identity on the
    marker vertices gives ``W_all`` (``V x n``), and the region weights
    follow as ``W = W_all @ C.T`` (``V x k``). ``docs/dense-mesh.md``
    explains the choice.

Shared pieces (:class:`MeshError`, :class:`FaceSurface`) live in
:mod:`facestream.calibration.mesh_types`. This module is the public entry:
:func:`mesh_for_model`, and every public name of the four re-exported.
"""

from __future__ import annotations

import numpy as np
from facestream.calibration.layout import Layout
from facestream.calibration.mesh_registration import SIDECAR_SUFFIX, register_mesh
from facestream.calibration.mesh_surface import (
    DEFAULT_TARGET_VERTICES,
    boundary_loops,
    build_default_surface,
)
from facestream.calibration.mesh_types import (
    FaceSurface,
    FloatArray,
    IntArray,
    MeshError,
    checked_rest_positions,
)
from facestream.calibration.mesh_weights import (
    DEFAULT_TENSION_LENGTH_MM,
    all_marker_weights,
    cotangent_laplacian,
    marker_basis_weights,
    region_weights,
    surface_interpolation,
)
from facestream.calibration.model_file import MeshData
from numpy.typing import NDArray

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
    "surface_interpolation",
    "boundary_loops",
    "DEFAULT_TARGET_VERTICES",
    "DEFAULT_TENSION_LENGTH_MM",
    "SIDECAR_SUFFIX",
    "FloatArray",
    "IntArray",
]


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
    rest = checked_rest_positions(layout, rest_positions_mm)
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
    # W = W_all @ C.T, solved for the k columns of C.T directly (k solves, not n).
    weights = surface_interpolation(
        surface.vertices_mm, surface.faces, surface.marker_vertex_indices, coef.T
    )
    return MeshData(
        vertices_mm=surface.vertices_mm,
        faces=surface.faces,
        weights=np.ascontiguousarray(weights),
        marker_vertex_indices=surface.marker_vertex_indices,
        source=surface.source,
        registration_residual_mm=surface.registration_residual_mm,
    )
