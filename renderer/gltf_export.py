"""The animated face as glTF 2.0: a linear morph model that any glTF viewer plays.

The region model's dense mesh is linear in the selected markers' displacements
(``vertex = rest + W · disp_selected``, :class:`facestream.calibration.model_file.MeshData`),
which is exactly what glTF morph targets are (``vertex = base + Σ weight_i ·
target_i``). So a clip exports without approximation:

* one mesh primitive: the rest mesh (``POSITION``), its area-weighted vertex
  normals (``NORMAL``, of the rest pose: glTF morph targets carry normal
  deltas linearly, and a rotated normal is not linear in the displacement,
  so none are sent) and the triangles;
* one morph target per selected marker and axis, ``3k`` in all, named
  ``"LIP_LCN.x"``...: target ``(j, axis)`` moves every vertex by
  ``W[:, j]`` along that axis;
* an animation ``"markers"`` of the morph weights, one keyframe per frame at
  the recording's rate (``LINEAR``): the weight of target ``(j, axis)`` at
  frame ``t`` is ``disp_selected[t, j, axis]``.

Units. glTF positions are metres, so the rest mesh is written in metres
(mm x 0.001) and each target's deltas in metres *per millimetre of marker
displacement* (``W[:, j] x 0.001``); the weights stay in millimetres. Their
product is metres: ``vertex_m = 0.001 (rest_mm + W · disp_mm)``. Weights are
therefore not in [0, 1]: a 12 mm jaw drop is a weight of -12 on the chin
marker's y target. glTF, three.js and Blender's importer take any float
weight (Blender clamps shape-key values to [-10, 10]: a displacement beyond
10 mm from rest on one axis plays clamped there).

Axes need no change: head coordinates (x toward the subject's left, y up, z
out of the face) are glTF's (+y up, the asset's front facing +z,
right-handed).

Optionally a second, ARKit-named morph set (:class:`MorphSet`, e.g. the
rig's 52 shapes carried to the mesh, ``W · field_selected``) follows the
marker targets in the same primitive, with its own animation; each
animation drives its own targets and holds the others at 0. Target names
are in ``mesh.extras.targetNames`` (the convention three.js and Blender
read).

:func:`face_gltf` builds the document with pygltflib; :func:`write_face_glb`
writes it as one binary ``.glb``. No GL context is needed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib
from facestream.calibration.atomic_file import atomic_write_bytes
from facestream.calibration.model_file import MeshData
from numpy.typing import NDArray

__all__ = [
    "AXIS_NAMES",
    "MM_TO_M",
    "MorphSet",
    "face_gltf",
    "marker_target_names",
    "vertex_normals",
    "write_face_glb",
]

MM_TO_M = 1e-3
"""glTF is in metres; the model in millimetres."""
AXIS_NAMES = ("x", "y", "z")

_FLOAT = pygltflib.FLOAT
_UINT32 = pygltflib.UNSIGNED_INT
_ARRAY_BUFFER = pygltflib.ARRAY_BUFFER
_ELEMENT_ARRAY_BUFFER = pygltflib.ELEMENT_ARRAY_BUFFER

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class MorphSet:
    """A named set of mesh morph targets and its animation.

    Parameters
    ----------
    name : str
        The animation's name (``"arkit"``).
    target_names : tuple of str, length S
    deltas_mm : ndarray, shape (S, V, 3)
        Each target's vertex displacement at weight 1, mm.
    weights : ndarray, shape (T, S)
        Per frame, dimensionless (a blendshape weight in [0, 1]).
    """

    name: str
    target_names: tuple[str, ...]
    deltas_mm: FloatArray
    weights: FloatArray

    def __post_init__(self) -> None:
        s = len(self.target_names)
        if self.deltas_mm.ndim != 3 or self.deltas_mm.shape[0] != s or self.deltas_mm.shape[2] != 3:
            raise ValueError(f"morph set {self.name!r}: deltas must have shape ({s}, V, 3)")
        if self.weights.ndim != 2 or self.weights.shape[1] != s:
            raise ValueError(f"morph set {self.name!r}: weights must have shape (T, {s})")


def marker_target_names(marker_names: Sequence[str]) -> tuple[str, ...]:
    """``("LIP_LCN.x", "LIP_LCN.y", "LIP_LCN.z", ...)``: the 3k target names, marker-major."""
    return tuple(f"{m}.{a}" for m in marker_names for a in AXIS_NAMES)


def vertex_normals(vertices: FloatArray, faces: NDArray[np.integer[Any]]) -> NDArray[np.float32]:
    """Area-weighted unit vertex normals, shape (V, 3); +z where no triangle defines one.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3)
    faces : ndarray of int, shape (F, 3)
        Counter-clockwise seen from the front (glTF's winding).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # The cross product's length is twice the triangle's area: the weighting.
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros_like(v)
    for c in range(3):
        np.add.at(acc, f[:, c], face_n)
    length = np.linalg.norm(acc, axis=1)
    out = np.zeros_like(v)
    out[:, 2] = 1.0
    ok = length > 1e-12 * max(1.0, float(length.max(initial=0.0)))
    out[ok] = acc[ok] / length[ok, None]
    return out.astype(np.float32)


class _Blob:
    """The GLB's binary chunk and its buffer views and accessors."""

    def __init__(self, gltf: pygltflib.GLTF2) -> None:
        self.gltf = gltf
        self.parts: list[bytes] = []
        self.size = 0

    def accessor(
        self,
        data: NDArray[Any],
        kind: str,
        *,
        target: int | None,
        bounds: bool = False,
    ) -> int:
        raw = np.ascontiguousarray(data).astype(data.dtype.newbyteorder("<"), copy=False).tobytes()
        pad = (-self.size) % 4  # glTF: accessor offsets are multiples of the component size
        if pad:
            self.parts.append(b"\x00" * pad)
            self.size += pad
        self.gltf.bufferViews.append(
            pygltflib.BufferView(buffer=0, byteOffset=self.size, byteLength=len(raw), target=target)
        )
        self.parts.append(raw)
        self.size += len(raw)
        component = _UINT32 if data.dtype.kind == "u" else _FLOAT
        count = data.shape[0] if data.ndim > 1 or kind == pygltflib.SCALAR else len(data)
        acc = pygltflib.Accessor(
            bufferView=len(self.gltf.bufferViews) - 1,
            componentType=component,
            count=int(count),
            type=kind,
        )
        if bounds:  # required on POSITION (targets included) and animation inputs
            cols = data.reshape(int(count), -1).astype(np.float64)
            acc.min = [float(x) for x in cols.min(axis=0)]
            acc.max = [float(x) for x in cols.max(axis=0)]
        else:
            acc.min, acc.max = None, None
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def finish(self) -> None:
        blob = b"".join(self.parts)
        blob += b"\x00" * ((-len(blob)) % 4)
        self.gltf.buffers.append(pygltflib.Buffer(byteLength=len(blob)))
        self.gltf.set_binary_blob(blob)


def face_gltf(
    mesh: MeshData,
    disp_selected_mm: FloatArray,
    rate_hz: float,
    *,
    selected_names: Sequence[str],
    extra: MorphSet | None = None,
    name: str = "face",
) -> pygltflib.GLTF2:
    """The animated face as a glTF document (binary buffer attached).

    Parameters
    ----------
    mesh : MeshData
        Rest vertices (V, 3) mm, faces (F, 3), weights W (V, k).
    disp_selected_mm : ndarray, shape (T, k, 3)
        The selected markers' displacement from rest per frame, mm, finite
        (gaps already held).
    rate_hz : float
        Frame rate; keyframe ``t`` sits at ``t / rate_hz`` seconds.
    selected_names : sequence of str, length k
        The selected markers' names, selection order (the target names).
    extra : MorphSet, optional
        A second morph set with T frames of weights (the ARKit shapes).
    name : str
        The node's and mesh's name.

    Returns
    -------
    pygltflib.GLTF2
        Save it with :func:`write_face_glb`.

    Raises
    ------
    ValueError
        Inconsistent shapes, a non-finite displacement, a bad rate, no frames.
    """
    verts = np.asarray(mesh.vertices_mm, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    w = np.asarray(mesh.weights, dtype=np.float64)
    disp = np.asarray(disp_selected_mm, dtype=np.float64)
    n_vert, k = w.shape
    n_frames = disp.shape[0] if disp.ndim == 3 else 0
    if disp.ndim != 3 or disp.shape[1:] != (k, 3) or n_frames < 1:
        raise ValueError(f"disp_selected_mm must have shape (T >= 1, {k}, 3), got {disp.shape}")
    if len(selected_names) != k:
        raise ValueError(f"{len(selected_names)} selected names for {k} mesh drivers")
    if not np.all(np.isfinite(disp)):
        raise ValueError("disp_selected_mm contains NaN or infinity (hold gaps first)")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    if extra is not None and (
        extra.deltas_mm.shape[1] != n_vert or extra.weights.shape[0] != n_frames
    ):
        raise ValueError(
            f"morph set {extra.name!r} needs {n_vert} vertices and {n_frames} frames, got "
            f"{extra.deltas_mm.shape[1]} and {extra.weights.shape[0]}"
        )

    gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator="facestream"))
    blob = _Blob(gltf)
    position = blob.accessor(
        (verts * MM_TO_M).astype(np.float32), pygltflib.VEC3, target=_ARRAY_BUFFER, bounds=True
    )
    normal = blob.accessor(vertex_normals(verts, faces), pygltflib.VEC3, target=_ARRAY_BUFFER)
    indices = blob.accessor(
        faces.reshape(-1).astype(np.uint32),
        pygltflib.SCALAR,
        target=_ELEMENT_ARRAY_BUFFER,
    )
    # Target (j, axis): W[:, j] along the axis, in metres per mm of marker displacement.
    deltas: list[NDArray[np.float32]] = []
    for j in range(k):
        for c in range(3):
            d = np.zeros((n_vert, 3), dtype=np.float32)
            d[:, c] = w[:, j] * MM_TO_M
            deltas.append(d)
    names = list(marker_target_names(selected_names))
    if extra is not None:
        deltas += [
            (extra.deltas_mm[s] * MM_TO_M).astype(np.float32)
            for s in range(len(extra.target_names))
        ]
        names += list(extra.target_names)
    targets = [
        pygltflib.Attributes(
            POSITION=blob.accessor(d, pygltflib.VEC3, target=_ARRAY_BUFFER, bounds=True)
        )
        for d in deltas
    ]
    primitive = pygltflib.Primitive(
        attributes=pygltflib.Attributes(POSITION=position, NORMAL=normal),
        indices=indices,
        mode=pygltflib.TRIANGLES,
        targets=targets,
    )
    gltf.meshes.append(
        pygltflib.Mesh(
            name=name,
            primitives=[primitive],
            weights=[0.0] * len(targets),
            extras={"targetNames": names},
        )
    )
    gltf.nodes.append(pygltflib.Node(name=name, mesh=0))
    gltf.scenes.append(pygltflib.Scene(nodes=[0]))
    gltf.scene = 0

    times = blob.accessor(
        (np.arange(n_frames) / rate_hz).astype(np.float32),
        pygltflib.SCALAR,
        target=None,
        bounds=True,
    )
    n_marker_targets = 3 * k
    marker_weights = np.zeros((n_frames, len(targets)), dtype=np.float32)
    marker_weights[:, :n_marker_targets] = disp.reshape(n_frames, n_marker_targets)
    clips = [("markers", marker_weights)]
    if extra is not None:
        extra_weights = np.zeros_like(marker_weights)
        extra_weights[:, n_marker_targets:] = extra.weights
        clips.append((extra.name, extra_weights))
    for clip_name, weights in clips:
        # The output holds all targets' weights of keyframe 0, then keyframe 1...
        out = blob.accessor(weights.reshape(-1), pygltflib.SCALAR, target=None)
        gltf.animations.append(
            pygltflib.Animation(
                name=clip_name,
                samplers=[
                    pygltflib.AnimationSampler(input=times, output=out, interpolation="LINEAR")
                ],
                channels=[
                    pygltflib.AnimationChannel(
                        sampler=0, target=pygltflib.AnimationChannelTarget(node=0, path="weights")
                    )
                ],
            )
        )
    blob.finish()
    return gltf


def write_face_glb(gltf: pygltflib.GLTF2, path: str | Path) -> int:
    """Write ``gltf`` (from :func:`face_gltf`) as a binary ``.glb``; return its size in bytes."""
    data = b"".join(bytes(part) for part in gltf.save_to_bytes())
    atomic_write_bytes(path, data)
    return len(data)
