"""Shared pieces of the dense-mesh modules: the error, the surface record, the rest check.

See :mod:`facestream.calibration.mesh` for the overview; everything here is
re-exported there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from facestream.calibration.layout import Layout
from numpy.typing import NDArray

__all__ = ["MeshError", "FaceSurface", "FloatArray", "IntArray", "checked_rest_positions"]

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


def checked_rest_positions(layout: Layout, rest_positions_mm: FloatArray) -> FloatArray:
    """The rest positions as a float64 (n, 3) array, checked against the layout.

    Parameters
    ----------
    layout : Layout
    rest_positions_mm : ndarray, shape (n, 3)

    Returns
    -------
    ndarray, shape (n, 3)

    Raises
    ------
    MeshError
        Wrong shape, or a non-finite position (the message names the markers).
    """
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
