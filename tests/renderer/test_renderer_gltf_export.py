"""renderer.gltf_export: normals, the document's structure, refusals, and the GPU's mesh."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest
from facestream.calibration.model_file import MeshData
from facestream.renderer.gltf_export import (
    MorphSet,
    face_gltf,
    marker_target_names,
    vertex_normals,
    write_face_glb,
)


def _quad_mesh() -> MeshData:
    """Two triangles in the z = 0 plane, counter-clockwise from +z, and a stray vertex."""
    verts = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [5, 5, 5]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    weights = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0], [0.2, 0.1], [0.0, 0.0]])
    return MeshData(verts, faces, weights, np.arange(2, dtype=np.int64), "test", 0.0)


def test_normals_face_the_front_and_a_stray_vertex_gets_plus_z() -> None:
    mesh = _quad_mesh()
    n = vertex_normals(mesh.vertices_mm, mesh.faces)
    assert n.dtype == np.float32 and n.shape == (5, 3)
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (5, 1)), atol=1e-7)
    flipped = vertex_normals(mesh.vertices_mm, mesh.faces[:, ::-1])
    np.testing.assert_allclose(flipped[:4], np.tile([0.0, 0.0, -1.0], (4, 1)), atol=1e-7)


def test_document_structure_targets_and_animations() -> None:
    mesh = _quad_mesh()
    disp = np.arange(3 * 2 * 3, dtype=float).reshape(3, 2, 3)
    extra = MorphSet("arkit", ("jawOpen",), np.ones((1, 5, 3)), np.array([[0.0], [0.5], [1.0]]))
    gltf = face_gltf(mesh, disp, 60.0, selected_names=["A", "B"], extra=extra)
    (prim,) = gltf.meshes[0].primitives
    assert len(prim.targets) == 7
    assert gltf.meshes[0].extras["targetNames"] == [*marker_target_names(["A", "B"]), "jawOpen"]
    assert [a.name for a in gltf.animations] == ["markers", "arkit"]
    times = gltf.accessors[gltf.animations[0].samplers[0].input]
    assert (times.count, times.min, times.max) == (3, [0.0], [pytest.approx(2 / 60)])
    pos = gltf.accessors[prim.attributes.POSITION]
    assert pos.max == [pytest.approx(0.01), pytest.approx(0.01), pytest.approx(0.005)]  # metres
    assert len(gltf.binary_blob()) % 4 == 0


def test_refusals_name_the_problem() -> None:
    mesh = _quad_mesh()
    good = np.zeros((2, 2, 3))
    with pytest.raises(ValueError, match=r"shape \(T >= 1, 2, 3\)"):
        face_gltf(mesh, np.zeros((0, 2, 3)), 120.0, selected_names=["A", "B"])
    with pytest.raises(ValueError, match="hold gaps first"):
        face_gltf(mesh, np.full((2, 2, 3), np.nan), 120.0, selected_names=["A", "B"])
    with pytest.raises(ValueError, match="1 selected names for 2 mesh drivers"):
        face_gltf(mesh, good, 120.0, selected_names=["A"])
    with pytest.raises(ValueError, match="rate_hz must be positive"):
        face_gltf(mesh, good, 0.0, selected_names=["A", "B"])
    short = MorphSet("arkit", ("jawOpen",), np.ones((1, 5, 3)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="needs 5 vertices and 2 frames, got 5 and 3"):
        face_gltf(mesh, good, 120.0, selected_names=["A", "B"], extra=short)
    with pytest.raises(ValueError, match=r"deltas must have shape \(2, V, 3\)"):
        MorphSet("x", ("a", "b"), np.ones((1, 5, 3)), np.zeros((2, 2)))


def _evaluate_mm(gltf, animation: int = 0) -> np.ndarray:
    """Each keyframe's vertices (T, V, 3), mm, from the document's morph targets and weights."""
    blob = gltf.binary_blob()

    def read(index: int) -> np.ndarray:
        acc = gltf.accessors[index]
        view = gltf.bufferViews[acc.bufferView]
        width = {"SCALAR": 1, "VEC3": 3}[acc.type]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        raw = np.frombuffer(blob, dtype="<f4", count=acc.count * width, offset=start)
        return raw.reshape(acc.count, width).astype(np.float64)

    prim = gltf.meshes[0].primitives[0]
    base = read(prim.attributes.POSITION)
    targets = np.stack([read(t["POSITION"]) for t in prim.targets])
    weights = read(gltf.animations[animation].samplers[0].output).reshape(-1, len(targets))
    return 1000.0 * (base[None] + np.einsum("tm,mvc->tvc", weights, targets))


def test_morph_targets_replay_the_renderers_mesh_at_every_frame(
    gl_ctx, lip_mesh, tmp_path
) -> None:
    """The written GLB, evaluated frame by frame, is the GPU's blended mesh to 1e-4 mm."""
    from facestream.renderer.face import FaceRenderer

    t = np.linspace(0.0, 1.0, 12)
    disp = np.stack([1.5 * np.sin(6 * t), -9.0 * t, 2.0 * np.cos(4 * t)], axis=1)[:, None, :]
    write_face_glb(face_gltf(lip_mesh, disp, 120.0, selected_names=["LIP_LCN"]),
                   tmp_path / "lip.glb")
    got = _evaluate_mm(pygltflib.GLTF2.load(str(tmp_path / "lip.glb")))
    with FaceRenderer(gl_ctx, lip_mesh, size=(32, 32)) as renderer:
        for i in range(len(disp)):
            renderer.render(disp[i])
            gpu = renderer.blended_vertices().astype(np.float64)
            assert np.abs(got[i] - gpu).max() < 1e-4, i
    assert np.abs(got[-1] - lip_mesh.vertices_mm).max() > 5.0  # the lip does move
