"""3-D pictures of the independent kinematic regions.

Lucero & Munhall draw each region (Figs. 2-3) as the face coloured by the
weight every point gets on one selected marker: red where the point follows
the marker, blue where it moves against it. :func:`render_region_views`
renders that on the dense mesh, one PNG per selected marker, front and
three-quarter views side by side with the selected marker dotted. A model
without a stored mesh gets the default surface built on the fly (needs
scipy, as calibration does).
"""

from __future__ import annotations

import re
from pathlib import Path

import imageio.v2 as imageio
import moderngl
import numpy as np
from facestream.calibration.mesh import mesh_for_model
from facestream.calibration.model_file import MeshData, RegionModelFile
from facestream.renderer.context import create_context
from facestream.renderer.face import FaceRenderer

__all__ = ["render_region_views", "model_mesh"]


def model_mesh(model: RegionModelFile) -> MeshData:
    """The model's stored mesh, or the default surface built for it."""
    if model.mesh is not None:
        return model.mesh
    selected = model.layout.indices_of_ids(list(model.selected_ids))
    return mesh_for_model(
        "default", model.layout, model.rest_positions_mm, selected, model.coefficients
    )


def render_region_views(
    model: RegionModelFile,
    out_dir: str | Path,
    *,
    ctx: moderngl.Context | None = None,
    size: tuple[int, int] = (384, 384),
) -> list[Path]:
    """Render one PNG per selected marker's region.

    Parameters
    ----------
    model : RegionModelFile
    out_dir : str or Path
        Created when missing. Files are ``region_01_LIP_LCN.png``... in
        selection order.
    ctx : moderngl.Context, optional
        Reused when given; otherwise one is created and released here.
    size : (int, int), optional
        Size of each of the two views, pixels.

    Returns
    -------
    list of Path
        The written files, selection order.

    Raises
    ------
    renderer.context.RendererUnavailable
        When no headless GL context can be created.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mesh = model_mesh(model)
    selected = model.layout.indices_of_ids(list(model.selected_ids))
    own_ctx = ctx is None
    context = create_context() if ctx is None else ctx
    paths: list[Path] = []
    rest = np.zeros((len(selected), 3))
    try:
        for j, column in enumerate(selected):
            views = []
            for camera in ("front", "three-quarter"):
                with FaceRenderer(
                    context, mesh, size=size, camera=camera, region=j,
                    show_markers=True, marker_indices=[column],
                ) as renderer:
                    views.append(renderer.render(rest))
            name = re.sub(r"[^A-Za-z0-9_.-]", "_", model.layout.names[column])
            path = out / f"region_{j + 1:02d}_{name}.png"
            imageio.imwrite(path, np.concatenate(views, axis=1))
            paths.append(path)
    finally:
        if own_ctx:
            context.release()
    return paths
