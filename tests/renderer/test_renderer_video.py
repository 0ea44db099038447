"""Frame sinks and region views."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest
from facestream.renderer.context import RendererError
from facestream.renderer.face import FaceRenderer
from facestream.renderer.video import ArrayWriter, Mp4Writer, PngFolderWriter, open_writer


def _frames(n: int, size=(48, 64)) -> list[np.ndarray]:
    out = []
    for i in range(n):
        f = np.zeros((*size, 3), dtype=np.uint8)
        f[:, : (i + 1) * 4] = (200, 120, 90)
        out.append(f)
    return out


def test_mp4_is_written_and_decodes_to_the_frame_count(tmp_path) -> None:
    path = tmp_path / "clip.mp4"
    with open_writer(path, fps=24) as w:
        assert isinstance(w, Mp4Writer)
        for f in _frames(7):
            w.write(f)
    reader = imageio.get_reader(path)
    decoded = [frame for frame in reader]
    reader.close()
    assert len(decoded) == 7
    assert decoded[0].shape == (48, 64, 3)
    # Lossy, but the moving bar is where it was.
    assert decoded[3][:, :14].mean() > 80 and decoded[3][:, 20:].mean() < 30


def test_rendered_frames_make_an_mp4(tmp_path, gl_ctx, lip_mesh) -> None:
    path = tmp_path / "face.mp4"
    with FaceRenderer(gl_ctx, lip_mesh, size=(64, 64)) as r, open_writer(path, fps=30) as w:
        for t in range(5):
            w.write(r.render(np.array([[0.0, -2.0 * t, 0.0]])))
    reader = imageio.get_reader(path)
    assert reader.count_frames() == 5
    reader.close()


def test_png_folder_gets_one_file_per_frame(tmp_path) -> None:
    out = tmp_path / "frames"
    with open_writer(out, fps=30) as w:
        assert isinstance(w, PngFolderWriter)
        for f in _frames(3):
            w.write(f)
    files = sorted(out.glob("frame_*.png"))
    assert [p.name for p in files] == ["frame_000000.png", "frame_000001.png", "frame_000002.png"]
    np.testing.assert_array_equal(imageio.imread(files[1]), _frames(3)[1])


def test_array_writer_keeps_copies() -> None:
    w = ArrayWriter()
    f = _frames(1)[0]
    w.write(f)
    f[:] = 0
    assert w.frames_written == 1 and w.frames[0].max() == 200


def test_writers_reject_bad_frames_and_rates(tmp_path) -> None:
    w = ArrayWriter()
    with pytest.raises(RendererError, match=r"\(h, w, 3\) uint8"):
        w.write(np.zeros((4, 4), dtype=np.uint8))
    w.write(np.zeros((4, 4, 3), dtype=np.uint8))
    with pytest.raises(RendererError, match="frame size changed"):
        w.write(np.zeros((8, 4, 3), dtype=np.uint8))
    with pytest.raises(RendererError, match="fps must be positive"):
        open_writer(tmp_path / "x.mp4", fps=0)
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(RendererError, match="not an .mp4 path"):
        open_writer(blocker, fps=10)


def test_region_views_are_rendered_per_selected_marker(tmp_path, gl_ctx, lip_model) -> None:
    from facestream.renderer.region_view import render_region_views

    paths = render_region_views(lip_model, tmp_path / "regions", ctx=gl_ctx, size=(128, 128))
    assert [p.name for p in paths] == ["region_01_LIP_LCN.png"]
    img = imageio.imread(paths[0])
    assert img.shape == (128, 256, 3)
    assert ((img[..., 0].astype(int) - img[..., 2]) > 60).sum() > 10  # the red region
