"""The dense face mesh and its surface-interpolated region weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.calibration.mesh import (
    MeshError,
    all_marker_weights,
    boundary_loops,
    build_default_surface,
    marker_basis_weights,
    mesh_for_model,
    register_mesh,
)
from facestream.calibration.model_file import MeshData

LAYOUT = default_layout()
REST = LAYOUT.rest_positions_mm
LOWER_LIP = LAYOUT.index_of_name("LIP_LCN")  # id 40, the paper's first marker
UPPER_LIP = LAYOUT.index_of_name("LIP_UC")  # id 36
SELECTED = [
    LOWER_LIP,
    LAYOUT.index_of_name("LIP_LC"),
    LAYOUT.index_of_name("LID_L"),
    LAYOUT.index_of_name("LIP_RC"),
    UPPER_LIP,
]


def _coefficients() -> np.ndarray:
    """Identity on the selected markers, a smooth mix elsewhere (known structure).

    As in the paper's regions, nothing above the lip line follows the lower
    lip and nothing below it follows the upper lip.
    """
    k, n = len(SELECTED), LAYOUT.n_markers
    lip_line_y = 0.5 * (REST[UPPER_LIP, 1] + REST[LOWER_LIP, 1])
    c = np.zeros((k, n))
    for j, s in enumerate(SELECTED):
        c[j, s] = 1.0
    for i in range(n):
        if i in SELECTED:
            continue
        d = np.linalg.norm(REST[SELECTED] - REST[i], axis=1)
        w = np.exp(-(d**2) / 300.0) - 0.05
        w[SELECTED.index(LOWER_LIP if REST[i, 1] > lip_line_y else UPPER_LIP)] = 0.0
        c[:, i] = w / np.abs(w).sum()
    return c


@pytest.fixture(scope="module")
def surface():
    return build_default_surface(LAYOUT, REST, target_vertices=6000)


@pytest.fixture(scope="module")
def mesh() -> MeshData:
    return mesh_for_model("default", LAYOUT, REST, SELECTED, _coefficients(), target_vertices=6000)


def test_default_surface_is_dense_and_passes_through_markers(surface) -> None:
    assert surface.vertices_mm.shape[0] >= 5000
    assert surface.faces.dtype == np.int32
    np.testing.assert_allclose(surface.vertices_mm[surface.marker_vertex_indices], REST, atol=1e-9)
    assert len(np.unique(surface.marker_vertex_indices)) == LAYOUT.n_markers
    assert surface.registration_residual_mm == 0.0


def test_default_surface_has_outer_rim_mouth_and_two_eye_holes(surface) -> None:
    loops = boundary_loops(surface.faces)
    assert len(loops) == 4
    centres = sorted(
        (surface.vertices_mm[loop, :2].mean(axis=0) for loop in loops), key=lambda c: c[1]
    )
    # The mouth loop sits between the lip markers, the eyes below the eyelids.
    mouth = centres[0] if abs(centres[0][1] - REST[UPPER_LIP, 1]) < 15 else centres[1]
    assert REST[LOWER_LIP, 1] < mouth[1] < REST[UPPER_LIP, 1]


def test_default_surface_is_manifold(surface) -> None:
    f = surface.faces.astype(np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() <= 2
    # Every face is front-facing (+z normal) and no triangle is degenerate.
    v = surface.vertices_mm
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.linalg.norm(normals, axis=1) > 1e-6)
    assert np.mean(normals[:, 2] > 0) > 0.97


def test_weights_at_marker_vertices_equal_the_coefficients(mesh: MeshData) -> None:
    np.testing.assert_allclose(
        mesh.weights[mesh.marker_vertex_indices], _coefficients().T, atol=1e-9
    )


def test_weights_are_smooth_without_spikes(mesh: MeshData) -> None:
    c = _coefficients()
    span = c.max() - c.min()
    assert mesh.weights.max() <= c.max() + 0.15 * span
    assert mesh.weights.min() >= c.min() - 0.15 * span
    f = mesh.faces.astype(np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(mesh.vertices_mm[edges[:, 0]] - mesh.vertices_mm[edges[:, 1]], axis=1)
    slope = np.abs(mesh.weights[edges[:, 0]] - mesh.weights[edges[:, 1]]).max(axis=1) / length
    # A unit weight falling to zero over ~10 mm between markers: slopes ~0.1/mm;
    # a harmonic (spiky) interpolant reaches several times that next to a marker.
    assert slope.max() < 0.25


def test_weights_are_separated_across_the_mouth(mesh: MeshData) -> None:
    v = mesh.vertices_mm
    lip_line_y = 0.5 * (REST[UPPER_LIP, 1] + REST[LOWER_LIP, 1])
    upper_lip = (np.abs(v[:, 0]) < 18) & (v[:, 1] > lip_line_y) & (v[:, 1] < REST[UPPER_LIP, 1])
    lower_lip = (np.abs(v[:, 0]) < 18) & (v[:, 1] < lip_line_y) & (v[:, 1] > REST[LOWER_LIP, 1])
    assert upper_lip.sum() > 20 and lower_lip.sum() > 20
    j = SELECTED.index(LOWER_LIP)
    assert np.abs(mesh.weights[upper_lip, j]).max() < 0.05
    assert mesh.weights[lower_lip, j].mean() > 0.5


def test_all_marker_weights_are_a_partition_of_unity_and_cached(mesh: MeshData) -> None:
    w_all = all_marker_weights(mesh)
    assert w_all.shape == (mesh.vertices_mm.shape[0], LAYOUT.n_markers)
    np.testing.assert_allclose(w_all.sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(
        w_all[mesh.marker_vertex_indices], np.eye(LAYOUT.n_markers), atol=1e-9
    )
    assert all_marker_weights(mesh) is w_all
    # W = W_all C^T: the region weights are the all-marker basis mixed by C.
    np.testing.assert_allclose(w_all @ _coefficients().T, mesh.weights, atol=1e-8)


def test_markers_sharing_a_vertex_are_rejected() -> None:
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(MeshError, match="same mesh vertex"):
        marker_basis_weights(v, np.array([[0, 1, 2]]), np.array([0, 0]))


def test_bad_coefficient_shape_names_the_expected_shape() -> None:
    with pytest.raises(MeshError, match=r"expected \(5, 57\)"):
        mesh_for_model("default", LAYOUT, REST, SELECTED, np.zeros((5, 3)))


def test_non_finite_rest_position_names_the_marker() -> None:
    rest = REST.copy()
    rest[LOWER_LIP] = np.nan
    with pytest.raises(MeshError, match="LIP_LCN"):
        build_default_surface(LAYOUT, rest)


def _similarity(points: np.ndarray) -> np.ndarray:
    angle = np.radians(8.0)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return 0.001 * points @ rot.T + np.array([0.02, -0.01, 0.3])  # metres, turned, moved


@pytest.mark.parametrize("with_sidecar", [True, False])
def test_user_mesh_is_registered_by_similarity(tmp_path, surface, with_sidecar) -> None:
    trimesh = pytest.importorskip("trimesh")
    path = tmp_path / "face.ply"
    moved = _similarity(surface.vertices_mm)
    trimesh.Trimesh(moved, surface.faces, process=False).export(path)
    if with_sidecar:
        pick = {LAYOUT.names[i]: int(surface.marker_vertex_indices[i]) for i in (0, 20, 39, 52)}
        (tmp_path / "face.ply.markers.json").write_text(json.dumps(pick))
    else:
        # The closest-point fallback needs the mesh roughly facing +z.
        metres = 0.001 * surface.vertices_mm + 0.3
        trimesh.Trimesh(metres, surface.faces, process=False).export(path)
    reg = register_mesh(path, LAYOUT, REST)
    assert reg.source == "face.ply"
    assert reg.registration_residual_mm < 0.05
    np.testing.assert_allclose(reg.vertices_mm, surface.vertices_mm, atol=0.05)
    np.testing.assert_array_equal(reg.marker_vertex_indices, surface.marker_vertex_indices)


def test_user_mesh_errors_name_the_file(tmp_path) -> None:
    with pytest.raises(MeshError, match="no such mesh file"):
        mesh_for_model(str(tmp_path / "missing.obj"), LAYOUT, REST, SELECTED, _coefficients())
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not an OBJ\n")
    with pytest.raises(MeshError, match="bad.obj"):
        register_mesh(bad, LAYOUT, REST)


def test_sidecar_markers_on_one_line_are_rejected(tmp_path) -> None:
    trimesh = pytest.importorskip("trimesh")
    path = tmp_path / "strip.obj"
    vertices = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [0, 10, 0]])
    trimesh.Trimesh(vertices, np.array([[0, 1, 3], [1, 2, 3]]), process=False).export(path)
    pick = {LAYOUT.names[i]: v for i, v in zip((0, 20, 39), (0, 1, 2), strict=True)}
    (tmp_path / "strip.obj.markers.json").write_text(json.dumps(pick))
    with pytest.raises(MeshError, match=r"strip\.obj\.markers\.json: .* lie on one line"):
        register_mesh(path, LAYOUT, REST)


def test_every_name_of_the_mesh_modules_is_importable_from_the_facade() -> None:
    from facestream.calibration import (
        mesh,
        mesh_registration,
        mesh_surface,
        mesh_types,
        mesh_weights,
    )

    for part in (mesh_types, mesh_surface, mesh_weights, mesh_registration):
        for name in part.__all__:
            assert getattr(mesh, name) is getattr(part, name), (part.__name__, name)
    for name in mesh.__all__:
        assert hasattr(mesh, name), name


def test_region_weights_solved_directly_equal_w_all_times_c(mesh: MeshData) -> None:
    # mesh_for_model solves k right-hand sides (Cᵀ) instead of the n of W_all;
    # linearity makes the two equal up to rounding.
    from facestream.calibration.mesh import surface_interpolation

    rng = np.random.default_rng(3)
    n = mesh.marker_vertex_indices.shape[0]
    coef = rng.normal(size=(4, n))
    direct = surface_interpolation(mesh.vertices_mm, mesh.faces, mesh.marker_vertex_indices, coef.T)
    via_basis = all_marker_weights(mesh) @ coef.T
    scale = float(np.abs(via_basis).max())
    assert np.abs(direct - via_basis).max() <= 1e-9 * scale
    np.testing.assert_array_equal(direct[mesh.marker_vertex_indices], coef.T)


def test_points_in_polygon_matches_the_plain_even_odd_loop() -> None:
    from facestream.calibration.mesh_surface import _points_in_polygon

    def plain(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
        x, y = points[:, 0], points[:, 1]
        inside = np.zeros(len(points), dtype=bool)
        for (ax, ay), (bx, by) in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
            with np.errstate(divide="ignore", invalid="ignore"):
                x_at = ax + (y - ay) * (bx - ax) / (by - ay)
            inside ^= ((ay > y) != (by > y)) & (x < x_at)
        return inside

    rng = np.random.default_rng(5)
    for trial in range(40):
        m = int(rng.integers(3, 80))
        ang = np.sort(rng.uniform(0, 2 * np.pi, m))
        poly = np.column_stack([np.cos(ang), np.sin(ang)]) * rng.uniform(0.5, 1.5, (m, 1))
        pts = rng.uniform(-2, 2, (2000, 2))
        if trial % 2:  # coarse grids: points on vertices, edges and horizontal edges
            poly, pts = np.round(poly * 4) / 4, np.round(pts * 4) / 4
        pts = np.vstack([pts, poly])
        np.testing.assert_array_equal(_points_in_polygon(pts, poly), plain(pts, poly))
