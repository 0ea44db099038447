"""``facestream clean``: the preprocessed files, their report, and the same code as calibrate."""

from __future__ import annotations

import json
from pathlib import Path

import ezc3d
import numpy as np
import pytest
from facestream.calibration.c3d_io import read_c3d, read_trc
from facestream.calibration.layout import default_layout
from facestream.calibration.recordings import load_session
from facestream.calibration.synth import read_truth, write_sessions
from facestream.service.cli import main as cli_main
from facestream.service.commands._loader_options import DEFAULT_HEAD_MARKERS


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two generator-2.0 sessions of four sentences: head motion in a lab frame, gaps."""
    root = tmp_path_factory.mktemp("recorded")
    write_sessions(root, seed=3, sessions=("a", "b"), n_sentences=4, recorded=True)
    return root


def test_clean_writes_head_coordinates_with_gaps_filled_and_a_report(
    recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "clean"
    code = cli_main(["clean", str(recorded / "a"), str(recorded / "b"), "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    assert "head alignment on FH_R,FH_C,FH_L,NBR: 4 of 4 files" in printed
    assert "low-rank gap model rank" in printed and "dropped 0 of" in printed
    report = json.loads((out / "clean_report.json").read_text())
    assert report["format"] == "c3d" and report["loader"]["pose_cutoff_hz"] == 2.0
    assert [s["session"] for s in report["sessions"]] == [str(recorded / "a"), str(recorded / "b")]
    lay = default_layout()
    for ses in report["sessions"]:
        assert ses["head_alignment"]["aligned"] is True
        assert "2 Hz" in ses["head_alignment"]["pose_filter"]
        assert ses["gap_model"]["rank"] > 0
        assert 0.0 < ses["gap_model"]["leave_out_fill_error_mm"] < 1.0
        assert ses["dropped_share"] < 0.02
        assert len(ses["files"]) == 4
        for f in ses["files"]:
            ha = f["head_alignment"]
            assert ha["aligned"] and 0.0 < ha["rigid_fit_rms_mm"] < 0.8
            assert set(ha["drift_mm"]) == set(DEFAULT_HEAD_MARKERS)
            gaps = f["gaps"]
            assert gaps["filled_samples"] == gaps["missing_samples_in_file"]
            assert gaps["filled_by_method"]["low-rank"] > 0
            assert f["dropped_frames"] == 0
            assert f["labels"]["JAW_R"] == "JAW_R"
            # The written file: the layout markers, at the file's rate, nothing missing.
            written = Path(f["output"])
            assert written.parent == out / Path(ses["session"]).name
            raw = read_c3d(written)
            assert raw.labels == lay.names and raw.rate_hz == 120.0
            assert np.isfinite(raw.positions).all()
    # In head coordinates: the cleaned sentence is the true head-coordinate one.
    truth = read_truth(recorded / "a" / "truth.npz")["s02"]
    cleaned = read_c3d(out / "a" / "s02.c3d").positions
    true_head = truth.head_positions_mm(read_c3d(recorded / "a" / "s02.c3d").positions)
    err = cleaned - true_head
    err -= err.reshape(-1, 3).mean(axis=0)
    assert float(np.sqrt(np.mean(np.sum(err**2, axis=2)))) < 1.0
    # Loading a cleaned session again finds nothing to align or fill.
    again = load_session(out / "a", lay, head_marker_names=list(DEFAULT_HEAD_MARKERS),
                         head_alignment="auto")
    assert all(r.report.head_markers == () for r in again)
    assert all(not r.report.filled_frames_per_marker for r in again)


def test_clean_equals_the_loader_calibrate_uses(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "clean"
    assert cli_main(["clean", str(recorded / "b"), "--out", str(out), "--format", "trc",
                     "--pose-cutoff-hz", "3"]) == 0
    lay = default_layout()
    recs = load_session(recorded / "b", lay, head_marker_names=list(DEFAULT_HEAD_MARKERS),
                        head_alignment="auto", pose_cutoff_hz=3.0)
    for rec in recs:
        back = read_trc(out / "b" / f"{rec.name}.trc")
        np.testing.assert_allclose(back.positions, rec.positions_mm, atol=1e-5)
    report = json.loads((out / "clean_report.json").read_text())
    assert "3 Hz" in report["sessions"][0]["head_alignment"]["pose_filter"]


def test_clean_keeps_missing_samples_as_residual_minus_one(
    recorded: Path, tmp_path: Path
) -> None:
    out = tmp_path / "clean"
    # Without gap filling the gaps stay: written with residual -1.
    assert cli_main(["clean", str(recorded / "a" / "s01.c3d"), "--out", str(out),
                     "--max-gap-ms", "0"]) == 0
    path = out / "s01.c3d"
    report = json.loads((out / "clean_report.json").read_text())
    f = report["sessions"][0]["files"][0]
    assert f["dropped_frames"] > 0 and f["gaps"]["filled_samples"] == 0
    c = ezc3d.c3d(str(path))
    residual = np.asarray(c["data"]["meta_points"]["residuals"])[0].T  # (frames, markers)
    missing = ~np.isfinite(read_c3d(path).positions).all(axis=2)
    assert missing.any()
    np.testing.assert_array_equal(residual < 0, missing)


def test_clean_refuses_to_overwrite_and_collisions(
    recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "clean"
    assert cli_main(["clean", str(recorded / "a" / "s01.c3d"), "--out", str(out)]) == 0
    capsys.readouterr()
    assert cli_main(["clean", str(recorded / "a" / "s01.c3d"), "--out", str(out)]) == 1
    assert "already exist" in capsys.readouterr().err
    assert cli_main(["clean", str(recorded / "a" / "s01.c3d"), "--out", str(out),
                     "--force"]) == 0
    capsys.readouterr()
    code = cli_main(["clean", str(recorded / "a" / "s01.c3d"), str(recorded / "b" / "s01.c3d"),
                     "--out", str(tmp_path / "two")])
    assert code == 1 and "would both be written" in capsys.readouterr().err
    assert cli_main(["clean", str(tmp_path / "nope"), "--out", str(out)]) == 1
    assert "no such file" in capsys.readouterr().err


def test_clean_writes_at_the_sessions_own_rate_with_its_labels(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from facestream.calibration.c3d_io import write_c3d

    lay = default_layout()
    rng = np.random.default_rng(0)
    session = tmp_path / "vicon"
    session.mkdir()
    labels = [f"Subj:{n}" for n in lay.names]
    for i in range(2):
        pos = lay.rest_positions_mm[None] + rng.normal(0.0, 0.1, size=(150, lay.n_markers, 3))
        pos[40:48, 20] = np.nan  # a gap inside
        write_c3d(session / f"take{i + 1}.c3d", [*labels, "EXTRA"],
                  np.concatenate([pos, np.zeros((150, 1, 3))], axis=1), 100.0)
    out = tmp_path / "out"
    assert cli_main(["clean", str(session), "--out", str(out), "--format", "trc"]) == 0
    assert "100 Hz" in capsys.readouterr().out
    back = read_trc(out / "vicon" / "take1.trc")
    assert back.rate_hz == 100.0 and back.n_frames == 150
    assert list(back.labels) == labels  # the file's own labels, the extra one left out
    assert np.isfinite(back.positions).all()
    report = json.loads((out / "clean_report.json").read_text())
    ses = report["sessions"][0]
    assert ses["rate_hz"] == 100.0 and not ses["head_alignment"]["aligned"]
    assert ses["files"][0]["labels"]["JAW_R"] == "Subj:JAW_R"
    assert ses["files"][0]["gaps"]["filled_samples"] == 8
