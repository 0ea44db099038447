"""Every command that writes refuses to replace its outputs without ``--force``.

render, export-gltf, rig fit and regions follow calibrate, stream-log, serve,
clean and synth: an existing output is refused with exit code 1 and the one
message of ``_conventions.refuse_overwrite`` (``PATH already exists (use
--force to overwrite)``), and left as it was; with ``--force`` it is
replaced. Each output is first written as a few bytes no command writes, so
a refusal that still wrote, or a --force that did not, shows.
"""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pygltflib
import pytest
from facestream.calibration.c3d_io import write_c3d
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import save_model
from facestream.calibration.rig import Rig
from facestream.calibration.rig_default import default_rig
from facestream.service.cli import main
from facestream.service.commands._conventions import EXIT_BAD_INPUT, CommandError, refuse_overwrite
from service_helpers import build_model

LAYOUT = default_layout()
N_FRAMES = 12
EARLIER = b"an earlier run's output"


def _refused(argv: list[str], path: Path, command: str, capsys: pytest.CaptureFixture[str]) -> None:
    """``argv`` exits 1 naming ``path`` in the one overwrite message, and leaves it alone."""
    before = path.read_bytes()
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err == f"facestream {command}: error: {path} already exists (use --force to overwrite)\n"
    assert path.read_bytes() == before


@pytest.fixture
def model_path(tmp_path: Path) -> Path:
    path = tmp_path / "model.npz"
    save_model(path, build_model(mesh_vertices=600))
    return path


@pytest.fixture
def sentence(tmp_path: Path) -> Path:
    """Every marker at rest, the lower lip opening 0..6 mm."""
    pos = np.repeat(np.asarray(LAYOUT.rest_positions_mm)[None], N_FRAMES, axis=0).copy()
    pos[:, LAYOUT.index_of_name("LIP_LCN"), 1] -= np.linspace(0.0, 6.0, N_FRAMES)
    path = tmp_path / "s01.c3d"
    write_c3d(path, LAYOUT.names, pos, 120.0)
    return path


def test_refuse_overwrite_names_what_exists_and_force_lets_it_pass(tmp_path: Path) -> None:
    paths = [tmp_path / f"f{i}" for i in range(5)]
    refuse_overwrite([*paths, None], force=False)  # nothing exists yet
    for p in paths:
        p.write_bytes(EARLIER)
    with pytest.raises(
        CommandError, match=r"f0, .*f1, .*f2 and 2 more already exist \(use --force"
    ):
        refuse_overwrite(paths, force=False)
    refuse_overwrite(paths, force=True)


@pytest.mark.parametrize("command", [["render"], ["export-gltf"], ["rig", "fit"], ["regions"]])
def test_force_is_in_the_help(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*command, "--help"]) == 0
    assert "--force" in capsys.readouterr().out


def test_render_refuses_a_video_without_force(
    tmp_path: Path, model_path: Path, sentence: Path, gl_session: object, capsys
) -> None:
    out = tmp_path / "anim.mp4"
    out.write_bytes(EARLIER)
    argv = [
        "render",
        "--model",
        str(model_path),
        "--input",
        str(sentence),
        "--out",
        str(out),
        "--size",
        "32",
        "--fps",
        "120",
        "--quiet",
    ]
    _refused(argv, out, "render", capsys)
    assert main([*argv, "--force"]) == 0, capsys.readouterr().err
    reader = imageio.get_reader(out)
    try:
        assert reader.count_frames() == N_FRAMES
    finally:
        reader.close()


def _render_argv(model_path: Path, sentence: Path, folder: Path) -> list[str]:
    return ["render", "--model", str(model_path), "--input", str(sentence), "--out",
            str(folder), "--size", "32", "--fps", "120", "--quiet"]  # fmt: skip


def test_render_replaces_an_earlier_renders_frames_only_with_force(
    tmp_path: Path, model_path: Path, sentence: Path, gl_session: object, capsys
) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    earlier = [folder / f"frame_{i:06d}.png" for i in range(40)]  # a longer earlier render
    for p in earlier:
        p.write_bytes(EARLIER)
    keep = folder / "notes.txt"  # not a frame: never refused, never removed
    keep.write_bytes(b"mine")
    argv = _render_argv(model_path, sentence, folder)
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"{earlier[0]}, {earlier[1]}, {earlier[2]} and 37 more already exist" in err, err
    assert "(use --force to overwrite)" in err
    assert all(p.read_bytes() == EARLIER for p in earlier)

    assert main([*argv, "--force"]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in folder.glob("frame_*.png")) == [
        f"frame_{i:06d}.png" for i in range(N_FRAMES)
    ]
    assert imageio.imread(folder / "frame_000000.png").shape == (32, 32, 3)
    assert keep.read_bytes() == b"mine"


def test_render_into_a_new_or_frameless_folder_needs_no_force(
    tmp_path: Path, model_path: Path, sentence: Path, gl_session: object, capsys
) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "notes.txt").write_bytes(b"mine")
    argv = _render_argv(model_path, sentence, folder)
    assert main(argv) == 0, capsys.readouterr().err
    assert len(list(folder.glob("frame_*.png"))) == N_FRAMES


def test_export_gltf_refuses_without_force(
    tmp_path: Path, model_path: Path, sentence: Path, capsys
) -> None:
    out = tmp_path / "face.glb"
    out.write_bytes(EARLIER)
    argv = ["export-gltf", "--model", str(model_path), "--input", str(sentence), "--out", str(out)]
    _refused(argv, out, "export-gltf", capsys)
    assert main([*argv, "--force"]) == 0, capsys.readouterr().err
    assert len(pygltflib.GLTF2.load(str(out)).meshes[0].primitives[0].targets) == 12


def test_rig_fit_refuses_without_force(tmp_path: Path, capsys) -> None:
    truth = default_rig()
    rate_hz, lead, hold = 120.0, 60, 24
    weights = np.zeros((lead + hold + 20, len(truth.names)))
    weights[lead : lead + hold, truth.names.index("jawOpen")] = 1.0
    pos = truth.rest_positions_mm + truth.displacements(weights)
    take = tmp_path / "rom.c3d"
    write_c3d(take, truth.marker_names, pos, rate_hz)
    poses = tmp_path / "poses.toml"
    poses.write_text(
        f'[[pose]]\nname = "jaw"\nstart_s = {lead / rate_hz!r}\nstop_s = '
        f"{(lead + hold) / rate_hz!r}\nshapes = {{ jawOpen = 1.0 }}\n"
    )
    out = tmp_path / "rig.npz"
    out.write_bytes(EARLIER)
    argv = [
        "rig",
        "fit",
        str(take),
        "--poses",
        str(poses),
        "--out",
        str(out),
        "--head-markers",
        "none",
    ]
    _refused(argv, out, "rig", capsys)
    assert main([*argv, "--force"]) == 0, capsys.readouterr().err
    assert Rig.load(out).names == truth.names


def test_regions_refuses_an_earlier_runs_files_and_force_replaces_them(
    tmp_path: Path, model_path: Path, capsys
) -> None:
    out = tmp_path / "regions"
    out.mkdir()
    (out / "notes.txt").write_bytes(b"mine")  # not a regions output: no refusal
    argv = ["regions", str(model_path), "--out", str(out), "--no-3d"]
    assert main(argv) == 0, capsys.readouterr().err
    first = sorted(p.name for p in out.glob("region_*_map.png"))
    assert len(first) == 4
    capsys.readouterr()

    # Another model's map, left by an earlier run: refused, then removed with --force.
    stale = out / "region_09_99_OLD_map.png"
    stale.write_bytes(EARLIER)
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith(f"facestream regions: error: {out / first[0]}, "), err
    assert err.rstrip().endswith("already exist (use --force to overwrite)"), err
    assert stale.read_bytes() == EARLIER

    assert main([*argv, "--force"]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.glob("region_*_map.png")) == first
    assert not stale.exists()
    assert (out / "notes.txt").read_bytes() == b"mine"
