"""Renderer fixtures: a small lip-driven mesh and its model.

The GL context fixtures (``gl_session``, ``gl_ctx``) are the project-wide
ones in ``tests/conftest.py``: GL tests skip, with the reason, when no EGL
context can be created (CI installs ``libegl1 libgl1 libgl1-mesa-dri``).
Meshes are small (a few thousand vertices) and images 64-128 px so the suite
stays quick.
"""

from __future__ import annotations

import numpy as np
import pytest
from facestream.calibration.layout import default_layout

LAYOUT = default_layout()
REST = LAYOUT.rest_positions_mm
LOWER_LIP = LAYOUT.index_of_name("LIP_LCN")
UPPER_LIP = LAYOUT.index_of_name("LIP_UC")


@pytest.fixture(scope="session")
def lip_mesh():
    """A mesh whose only driver is the lower-lip marker (C = e_lower_lip)."""
    from facestream.calibration.mesh import mesh_for_model

    c = np.zeros((1, LAYOUT.n_markers))
    c[0, LOWER_LIP] = 1.0
    return mesh_for_model("default", LAYOUT, REST, [LOWER_LIP], c, target_vertices=3000)


@pytest.fixture(scope="session")
def lip_model(lip_mesh):
    from facestream.calibration.model_file import RegionModelFile

    c = np.zeros((1, LAYOUT.n_markers))
    c[0, LOWER_LIP] = 1.0
    return RegionModelFile(
        layout=LAYOUT, rest_positions_mm=REST.copy(), selected_ids=(LAYOUT.ids[LOWER_LIP],),
        coefficients=c, head_marker_ids=(), rate_hz=120.0, method="test", mesh=lip_mesh,
    )
