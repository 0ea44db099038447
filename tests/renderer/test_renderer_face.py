"""FaceRenderer: GPU blending, normals, overlays, cameras, lifetime."""

from __future__ import annotations

import dataclasses

import moderngl
import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.renderer.context import RendererError, RendererUnavailable, create_context
from facestream.renderer.face import FaceRenderer, camera_matrices

SIZE = (96, 96)
LAYOUT = default_layout()
REST = LAYOUT.rest_positions_mm
LOWER_LIP = LAYOUT.index_of_name("LIP_LCN")
UPPER_LIP = LAYOUT.index_of_name("LIP_UC")


def _project_row(mesh, point_mm: np.ndarray, size=SIZE) -> float:
    """Image row (0 = top) of a head-coordinate point in the front camera."""
    view, proj = camera_matrices(mesh.vertices_mm, "front", size[0] / size[1])
    clip = proj.astype(np.float64) @ view.astype(np.float64) @ np.append(point_mm, 1.0)
    ndc_y = clip[1] / clip[3]
    return (1.0 - ndc_y) / 2.0 * size[1]


def test_zero_displacement_renders_the_rest_face_like_a_static_render(gl_ctx, lip_mesh) -> None:
    no_weights = np.zeros((lip_mesh.vertices_mm.shape[0], 1))
    static_mesh = dataclasses.replace(lip_mesh, weights=no_weights)
    with (
        FaceRenderer(gl_ctx, lip_mesh, size=SIZE) as r,
        FaceRenderer(gl_ctx, static_mesh, size=SIZE) as s,
    ):
        moving = r.render(np.zeros((1, 3)))
        static = s.render(np.array([[0.0, -9.0, 0.0]]))  # no weights: the driver is ignored
    assert moving.shape == (SIZE[1], SIZE[0], 3) and moving.dtype == np.uint8
    np.testing.assert_array_equal(moving, static)
    # It is a face, not an empty frame: skin covers a good part of the image.
    skin = (moving[..., 0].astype(int) - moving[..., 2]) > 40
    assert 0.2 < skin.mean() < 0.9


def test_lower_lip_displacement_moves_pixels_below_the_lip_line_only(gl_ctx, lip_mesh) -> None:
    with FaceRenderer(gl_ctx, lip_mesh, size=SIZE) as r:
        rest = r.render(np.zeros((1, 3)))
        opened = r.render(np.array([[0.0, -8.0, 0.0]]))
    changed = np.abs(rest.astype(int) - opened.astype(int)).max(axis=2) > 12
    lip_line = 0.5 * (REST[UPPER_LIP] + REST[LOWER_LIP])
    row = _project_row(lip_mesh, lip_line)
    assert changed[int(row) + 1:].sum() > 20, "the lower lip should move"
    assert changed[: int(row) - 1].sum() == 0, "nothing above the lip line may move"


def test_gpu_blend_matches_numpy(gl_ctx, lip_mesh) -> None:
    d = np.array([[1.5, -4.0, 2.0]])
    with FaceRenderer(gl_ctx, lip_mesh, size=(32, 32)) as r:
        r.render(d)
        gpu = r.blended_vertices()
    cpu = lip_mesh.vertices_mm + lip_mesh.weights @ d
    np.testing.assert_allclose(gpu, cpu, atol=1e-3)


def test_ground_truth_matches_the_model_when_markers_agree(gl_ctx, lip_mesh) -> None:
    # disp_all = C^T d: every marker where the model puts it, so W_all disp_all = W d.
    d = np.array([[0.0, -6.0, 1.0]])
    disp_all = np.zeros((LAYOUT.n_markers, 3))
    disp_all[LOWER_LIP] = d[0]
    with FaceRenderer(gl_ctx, lip_mesh, size=SIZE) as r:
        model_img = r.render(d)
        truth_img = r.render_all_markers(disp_all)
        heat = r.render(d, reference_disp_all_mm=disp_all)
        wrong = r.render(d, reference_disp_all_mm=np.zeros_like(disp_all))
    assert np.abs(model_img.astype(int) - truth_img.astype(int)).max() <= 2
    # Zero error: the heat map is uniformly cold (blue dominates where the face is).
    face = heat.sum(axis=2) > 80
    assert np.mean(heat[face][:, 2] > heat[face][:, 0]) > 0.95
    # A wrong reference heats the mouth: some pixels turn red.
    red = (wrong[..., 0].astype(int) - wrong[..., 2]) > 80
    assert red.sum() > 10


def test_region_overlay_is_red_on_the_lower_lip(gl_ctx, lip_mesh) -> None:
    with FaceRenderer(gl_ctx, lip_mesh, size=SIZE, region=0) as r:
        img = r.render(np.zeros((1, 3)))
    row = int(_project_row(lip_mesh, REST[LOWER_LIP]))
    col = SIZE[0] // 2
    patch = img[row - 1: row + 2, col - 1: col + 2].reshape(-1, 3).astype(int)
    assert np.all(patch[:, 0] - patch[:, 2] > 60)
    forehead = img[int(_project_row(lip_mesh, REST[LAYOUT.index_of_name("FH_C")])), col].astype(int)
    assert abs(forehead[0] - forehead[2]) < 40  # white-grey: weight ~0 there


def test_marker_dots_are_drawn_only_when_asked(gl_ctx, lip_mesh) -> None:
    with FaceRenderer(gl_ctx, lip_mesh, size=(128, 128), show_markers=True) as r:
        dotted = r.render(np.zeros((1, 3)))
    with FaceRenderer(gl_ctx, lip_mesh, size=(128, 128)) as r:
        plain = r.render(np.zeros((1, 3)))

    def green(img: np.ndarray) -> int:
        return int(((img[..., 1].astype(int) - img[..., 0]) > 60).sum())

    assert green(plain) == 0
    assert green(dotted) > 57


@pytest.mark.parametrize("camera", ["front", "three-quarter", "profile"])
def test_camera_presets_frame_the_face(gl_ctx, lip_mesh, camera) -> None:
    with FaceRenderer(gl_ctx, lip_mesh, size=(64, 48), camera=camera) as r:
        img = r.render(np.zeros((1, 3)))
    assert img.shape == (48, 64, 3)
    lit = img.sum(axis=2) > 100
    assert lit.mean() > 0.05
    # Nothing is cut at the image border.
    assert not lit[0].any() and not lit[-1].any()


def test_occluded_driver_counts_as_rest(gl_ctx, lip_mesh) -> None:
    with FaceRenderer(gl_ctx, lip_mesh, size=(32, 32)) as r:
        np.testing.assert_array_equal(r.render(np.full((1, 3), np.nan)), r.render(np.zeros((1, 3))))


def test_bad_input_raises_renderer_error(gl_ctx, lip_mesh) -> None:
    with (
        FaceRenderer(gl_ctx, lip_mesh, size=(16, 16)) as r,
        pytest.raises(RendererError, match=r"expected \(1, 3\)"),
    ):
        r.render(np.zeros((2, 3)))
    with pytest.raises(RendererError, match="has been released"):
        r.render(np.zeros((1, 3)))
    with pytest.raises(RendererError, match="unknown camera 'top'"):
        FaceRenderer(gl_ctx, lip_mesh, size=(16, 16), camera="top")
    with pytest.raises(RendererError, match="region 3"):
        FaceRenderer(gl_ctx, lip_mesh, size=(16, 16), region=3)


def test_missing_gl_names_the_debian_packages(monkeypatch) -> None:
    def no_gl(**kw):
        raise Exception("libEGL.so.1: cannot open shared object file")

    monkeypatch.setattr(moderngl, "create_context", no_gl)
    with pytest.raises(RendererUnavailable, match="libegl1 libgl1 libgl1-mesa-dri"):
        create_context()


def test_sliced_draw_renders_exactly_like_one_draw(gl_ctx, lip_mesh, monkeypatch) -> None:
    import facestream.renderer.face as face

    d = np.array([[0.5, -5.0, 1.0]])
    with FaceRenderer(gl_ctx, lip_mesh, size=SIZE, show_markers=True) as sliced:
        assert len(sliced._slices) > 1, "the test mesh should be drawn in several slices"
        many = sliced.render(d)
    monkeypatch.setattr(face, "DRAW_SLICES", 1)
    with FaceRenderer(gl_ctx, lip_mesh, size=SIZE, show_markers=True) as whole:
        assert len(whole._slices) == 1
        one = whole.render(d)
    np.testing.assert_array_equal(many, one)


def test_locality_order_is_a_permutation_with_unused_vertices_last() -> None:
    from facestream.renderer.face import locality_order

    rng = np.random.default_rng(3)
    vertices = rng.normal(size=(7, 3))
    faces = np.array([[4, 1, 6], [6, 1, 0], [0, 1, 2]])  # vertices 3 and 5 unused
    tri, vert = locality_order(vertices, faces)
    assert sorted(tri.tolist()) == [0, 1, 2]
    assert sorted(vert.tolist()) == list(range(7))
    assert vert[-2:].tolist() == [3, 5]
    # Numbered by first use: the first drawn triangle's corners come first.
    assert set(vert[:3].tolist()) == set(faces[tri[0]].tolist())
