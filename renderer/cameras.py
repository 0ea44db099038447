"""Camera presets for the face renderer.

The presets look at the rest mesh from the front, at three-quarter (40
degrees toward the subject's right) and in profile (the subject's right
side), with a 24 degree perspective fitted to the mesh's bounding sphere.
Head coordinates: x toward the subject's left, y up, z out of the face, so
in the front view the subject's left is on the image's right.

This module needs numpy only (no OpenGL), so the command line can list the
presets without loading moderngl.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from facestream.renderer.errors import RendererError
from numpy.typing import NDArray

__all__ = ["Camera", "CAMERAS", "FOV_DEG", "camera_matrices"]

Camera = Literal["front", "three-quarter", "profile"]
#: Preset name -> yaw toward the subject's right, degrees.
CAMERAS: dict[str, float] = {"front": 0.0, "three-quarter": 40.0, "profile": 90.0}
FOV_DEG = 24.0


def camera_matrices(
    vertices_mm: NDArray[np.floating[Any]],
    camera: str,
    aspect: float,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """View and projection matrices (row-major, float32) for a camera preset.

    Parameters
    ----------
    vertices_mm : ndarray, shape (V, 3)
        The rest mesh; its bounding sphere frames the view.
    camera : {"front", "three-quarter", "profile"}
    aspect : float
        Width over height.

    Returns
    -------
    view, proj : ndarray, shape (4, 4)
    """
    if camera not in CAMERAS:
        raise RendererError(f"unknown camera {camera!r}; choose one of {', '.join(CAMERAS)}")
    lo, hi = vertices_mm.min(axis=0), vertices_mm.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    yaw = math.radians(CAMERAS[camera])
    # Turning toward the subject's right means the camera moves to -x.
    direction = np.array([-math.sin(yaw), 0.0, math.cos(yaw)])
    half_fov = math.radians(FOV_DEG) / 2.0
    distance = 0.92 * radius / math.sin(half_fov) / min(1.0, aspect)
    eye = centre + direction * distance
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = right, up, -forward
    view[:3, 3] = -view[:3, :3] @ eye
    near, far = max(distance - 2.0 * radius, 1.0), distance + 2.0 * radius
    f = 1.0 / math.tan(half_fov)
    proj = np.zeros((4, 4))
    proj[0, 0], proj[1, 1] = f / aspect, f
    proj[2, 2] = (far + near) / (near - far)
    proj[2, 3] = 2.0 * far * near / (near - far)
    proj[3, 2] = -1.0
    return view.astype(np.float32), proj.astype(np.float32)
