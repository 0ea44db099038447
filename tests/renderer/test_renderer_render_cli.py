"""``facestream render`` end to end: C3D sentence, session folder and replay log."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import save_model
from facestream.service.cli import main

LAYOUT = default_layout()
REST = LAYOUT.rest_positions_mm
LOWER_LIP = LAYOUT.index_of_name("LIP_LCN")
N_FRAMES = 12


def _sentence_positions() -> np.ndarray:
    """Every marker at rest, the lower lip opening 0..6 mm (head coordinates)."""
    pos = np.repeat(REST[None], N_FRAMES, axis=0).copy()
    pos[:, LOWER_LIP, 1] -= np.linspace(0.0, 6.0, N_FRAMES)
    return pos


def _frame_count(path) -> int:
    reader = imageio.get_reader(path)
    try:
        return reader.count_frames()
    finally:
        reader.close()


@pytest.fixture
def model_path(tmp_path, lip_model):
    path = tmp_path / "model.npz"
    save_model(path, lip_model)
    return path


def test_side_by_side_of_one_c3d_sentence(tmp_path, model_path, gl_session, capsys) -> None:
    from facestream.calibration.c3d_io import write_c3d

    sentence = tmp_path / "s01.c3d"
    write_c3d(sentence, LAYOUT.names, _sentence_positions(), 120.0)
    out = tmp_path / "anim.mp4"
    rc = main(["render", "--model", str(model_path), "--input", str(sentence), "--out", str(out),
               "--side-by-side", "--size", "64", "--fps", "120", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    assert _frame_count(out) == N_FRAMES
    frame = imageio.get_reader(out).get_data(0)
    assert frame.shape == (64, 128, 3)  # model | ground truth


def test_folder_renders_the_requested_sentences_as_png(tmp_path, model_path, gl_session) -> None:
    from facestream.calibration.c3d_io import write_c3d

    folder = tmp_path / "session"
    folder.mkdir()
    for i in range(1, 4):
        write_c3d(folder / f"s{i:02d}.c3d", LAYOUT.names, _sentence_positions(), 120.0)
    out = tmp_path / "frames"
    rc = main(["render", "--model", str(model_path), "--input", str(folder), "--out", str(out),
               "--sentences", "2-3", "--size", "32", "--fps", "40", "--quiet"])
    assert rc == 0
    assert len(list(out.glob("frame_*.png"))) == 2 * (N_FRAMES // 3)


def test_replay_log_is_decoded_through_protocol(tmp_path, model_path, gl_session) -> None:
    from facestream.protocol.frames import MarkerFrame
    from facestream.protocol.marker_packet import encode_packet
    from facestream.protocol.replay_log import LogHeader
    from facestream.service.logfile import LogWriter

    log = tmp_path / "b.log"
    header = LogHeader(layout_name=LAYOUT.name, rate_hz=120.0, source="test", framing="udp",
                       start_unix_ns=0)
    with LogWriter(log, header) as writer:
        for t, pos in enumerate(_sentence_positions()):
            frame = MarkerFrame(frame_number=t, device_time_us=t * 8333,
                                marker_ids=(LAYOUT.ids[LOWER_LIP],),
                                positions_mm=(tuple(float(v) for v in pos[LOWER_LIP]),))
            writer.append(t * 8333, encode_packet(frame))
    out = tmp_path / "log.mp4"
    rc = main(["render", "--model", str(model_path), "--input", str(log), "--out", str(out),
               "--size", "32", "--fps", "60", "--quiet"])
    assert rc == 0
    assert _frame_count(out) == N_FRAMES // 2


def test_bad_arguments_give_one_line_errors(tmp_path, model_path, capsys) -> None:
    rc = main(["render", "--model", str(model_path), "--input", str(tmp_path / "nope.c3d"),
               "--out", str(tmp_path / "x.mp4")])
    assert rc == 1
    assert "no such file or folder" in capsys.readouterr().err
    folder = tmp_path / "empty"
    folder.mkdir()
    rc = main(["render", "--model", str(model_path), "--input", str(folder),
               "--out", str(tmp_path / "x.mp4"), "--sentences", "x-y"])
    assert rc == 1
    assert "facestream render:" in capsys.readouterr().err


def test_out_suffix_is_checked(tmp_path, model_path, capsys) -> None:
    from facestream.service.commands.render import RenderCommandError, check_out_path

    assert check_out_path("anim.mp4") == "video"
    assert check_out_path(str(tmp_path / "frames")) == "frames"
    assert check_out_path(str(tmp_path / "frames.d") + "/") == "frames"
    with pytest.raises(RenderCommandError, match=r"unsupported suffix '\.avi'.*\.mp4"):
        check_out_path("x.avi")
    (tmp_path / "afile").write_text("")
    with pytest.raises(RenderCommandError, match="not a folder"):
        check_out_path(str(tmp_path / "afile"))
    out = tmp_path / "x.avi"
    rc = main(["render", "--model", str(model_path), "--input", str(tmp_path),
               "--out", str(out)])
    assert rc == 1
    assert "unsupported suffix" in capsys.readouterr().err
    assert not out.exists()


def test_label_panel_draws_into_the_corner_only() -> None:
    from facestream.service.commands.render import label_panel

    image = np.full((128, 128, 3), 90, dtype=np.uint8)
    out = label_panel(image, "model: 3 selected markers")
    assert out.shape == image.shape and out.dtype == np.uint8
    changed = np.any(out != image, axis=2)
    rows, cols = np.nonzero(changed)
    assert rows.max() < 32 and cols.min() < 8  # a strip along the top
    assert np.any(np.all(out == 255, axis=2))  # white text
    assert not changed[64:].any()
    assert np.all(image == 90)  # the input is not modified


def test_side_by_side_panels_are_labelled(tmp_path, model_path, gl_session) -> None:
    from facestream.calibration.c3d_io import write_c3d

    sentence = tmp_path / "s01.c3d"
    write_c3d(sentence, LAYOUT.names, _sentence_positions(), 120.0)
    out = tmp_path / "frames"
    assert main(["render", "--model", str(model_path), "--input", str(sentence), "--out",
                 str(out), "--side-by-side", "--size", "96", "--fps", "10", "--quiet"]) == 0
    frame = imageio.imread(sorted(out.glob("frame_*.png"))[0])[..., :3]
    for half in (frame[:, :96], frame[:, 96:]):
        corner = half[:12, :60]
        assert np.any(np.all(corner == 255, axis=2)) and np.any(np.all(corner == 0, axis=2))


def test_c3d_input_uses_the_models_head_markers(tmp_path) -> None:
    import argparse
    from types import SimpleNamespace

    from facestream.service.commands._loader_options import add_loader_arguments
    from facestream.service.commands.render import _load_kwargs

    parser = argparse.ArgumentParser()
    add_loader_arguments(parser, rest_frames=False)
    heads = ("FH_R", "FH_C", "FH_L", "NBR")
    model = SimpleNamespace(layout=LAYOUT, head_marker_ids=tuple(
        LAYOUT.ids[LAYOUT.index_of_name(n)] for n in heads))
    kw = _load_kwargs(parser.parse_args([]), model)
    assert kw["head_marker_names"] == list(heads) and kw["head_alignment"] == "auto"
    assert "head_marker_names" not in _load_kwargs(
        parser.parse_args(["--head-markers", "none"]), model)
    kw = _load_kwargs(parser.parse_args(["--head-markers", "FH_R,FH_L,NBR"]), model)
    assert kw["head_alignment"] == "always"
    no_heads = SimpleNamespace(layout=LAYOUT, head_marker_ids=())
    assert "head_marker_names" not in _load_kwargs(parser.parse_args([]), no_heads)
