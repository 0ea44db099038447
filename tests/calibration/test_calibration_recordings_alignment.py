"""Head alignment on real-like sessions: one decision per session, non-rigid head markers, many."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.c3d_io import write_c3d
from facestream.calibration.layout import default_layout
from facestream.calibration.recording_alignment import KABSCH_RMS_WARN_MM, align_head
from facestream.calibration.recordings import load_recording, load_session

RATE = 120.0
HEADS = ["FH_R", "FH_C", "FH_L", "NBR"]


def _rotation(axis: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """Rotations (n, 3, 3) about one axis by angles (n,) (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s, c = np.sin(rad)[:, None, None], np.cos(rad)[:, None, None]
    out: np.ndarray = np.eye(3) + s * kx + (1 - c) * (kx @ kx)
    return out


def _face(n: int, seed: int, noise_mm: float = 0.15) -> np.ndarray:
    """Head coordinates: the rest face, a 4 Hz mouth motion on the lower face, marker noise."""
    lay = default_layout()
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    rest = lay.rest_positions_mm
    lower = (rest[:, 1] < -20.0).astype(float)
    mouth = 3.0 * np.sin(2 * np.pi * 4.0 * t)[:, None] * lower[None, :]
    face = np.repeat(rest[None], n, axis=0)
    face[:, :, 1] += mouth
    out: np.ndarray = face + rng.normal(0.0, noise_mm, size=face.shape)
    return out


def _to_lab(head: np.ndarray, seed: int) -> np.ndarray:
    """A slow 3-degree nod and sway about the neck, and a lab offset of 1.5 m."""
    n = head.shape[0]
    rng = np.random.default_rng(seed + 100)
    t = np.arange(n) / RATE
    angle = np.deg2rad(3.0) * np.sin(2 * np.pi * rng.uniform(0.2, 0.6) * t + rng.uniform(0, 6))
    rot = _rotation(np.array([1.0, 0.3, 0.1]), angle)
    shift = np.stack([3.0 * np.sin(2 * np.pi * 0.3 * t), np.zeros(n), 2.0 * np.cos(t)], axis=1)
    pivot = np.array([0.0, -120.0, -20.0])
    lab: np.ndarray = (
        np.einsum("fij,fmj->fmi", rot, head - pivot) + pivot + shift[:, None, :]
        + np.array([200.0, 1500.0, -300.0])
    )
    return lab


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    """RMS 3-D distance per sample, mm, after removing the mean offset."""
    d = (a - b).reshape(-1, 3)
    d = d[np.isfinite(d).all(axis=1)]
    d -= d.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def test_a_session_whose_files_disagree_is_aligned_as_one(tmp_path: Path) -> None:
    lay = default_layout()
    still = _face(360, seed=1)  # already in head coordinates
    moving_head = _face(360, seed=2)
    moving = _to_lab(moving_head, seed=2)  # in the lab: needs alignment
    write_c3d(tmp_path / "s1.c3d", lay.names, still, RATE)
    write_c3d(tmp_path / "s2.c3d", lay.names, moving, RATE)
    write_c3d(tmp_path / "s3.c3d", lay.names, _face(360, seed=3), RATE)
    kw = {"head_marker_names": HEADS, "head_alignment": "auto"}
    recs = load_session(tmp_path, lay, **kw)
    # One decision: every file aligned, so the session is in one coordinate frame.
    assert [r.report.head_markers for r in recs] == [tuple(HEADS)] * 3
    note_still = recs[0].report.head_alignment_note
    assert "aligned with the session: 1 of 3 files need it (s2.c3d)" in note_still
    assert "this one does not" in note_still
    assert recs[1].report.head_alignment_note.startswith("aligned (")
    assert "motion >" in recs[1].report.head_alignment_note
    assert "1 of 3 files need it" in recs[0].report.format_text()
    # All three land in the same head frame: the moving file's rest face is the still one's.
    rest_still = np.nanmedian(recs[0].positions_mm, axis=0)
    rest_moving = np.nanmedian(recs[1].positions_mm, axis=0)
    assert float(np.max(np.linalg.norm(rest_still - rest_moving, axis=1))) < 0.5
    assert _rms(recs[1].positions_mm, moving_head) < 0.15
    # Each file alone decides for itself (a session of one).
    alone = load_recording(tmp_path / "s1.c3d", lay, **kw)
    assert alone.report.head_markers == ()
    assert alone.report.head_alignment_note.startswith("not needed")
    # A session where no file needs it is left untouched.
    quiet = tmp_path / "quiet"
    quiet.mkdir()
    write_c3d(quiet / "s1.c3d", lay.names, still, RATE)
    write_c3d(quiet / "s2.c3d", lay.names, _face(360, seed=3), RATE)
    untouched = load_session(quiet, lay, **kw)
    assert all(r.report.head_markers == () for r in untouched)
    np.testing.assert_allclose(untouched[0].positions_mm, still, atol=1e-3)


def _sliding(seed: int, slide_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A face in the lab whose FH_L slides on the skin; the true head coordinates beside it."""
    lay = default_layout()
    head = _face(720, seed=seed)
    t = np.arange(720) / RATE
    fh_l = lay.index_of_name("FH_L")
    slid = head.copy()
    slid[:, fh_l, 0] += slide_mm * np.sin(2 * np.pi * 0.7 * t)
    slid[:, fh_l, 1] += 0.5 * slide_mm * np.cos(2 * np.pi * 1.1 * t)
    return _to_lab(slid, seed=seed), head


def test_a_sliding_head_marker_is_down_weighted_and_warned_about(tmp_path: Path) -> None:
    lay = default_layout()
    lab, truth = _sliding(seed=4, slide_mm=5.0)
    write_c3d(tmp_path / "slide.c3d", lay.names, lab, RATE)
    rec = load_recording(tmp_path / "slide.c3d", lay, head_marker_names=HEADS)
    rep = rec.report
    assert rep.head_downweighted == ("FH_L",)
    assert rep.head_alignment_rms_mm > KABSCH_RMS_WARN_MM
    warned = [w for w in rep.warnings if "not rigid" in w]
    assert len(warned) == 1 and "slide.c3d" in warned[0] and "FH_L" in warned[0]
    assert any("FH_L move against the others" in w for w in rep.warnings)
    # The drift of its distances to the others points at FH_L.
    assert max(rep.head_drift_mm, key=rep.head_drift_mm.__getitem__) == "FH_L"
    text = rep.format_text()
    assert "down-weighted: FH_L" in text and "not rigid" in text
    # Equal weights on request: still warned about, nothing down-weighted.
    equal = load_recording(tmp_path / "slide.c3d", lay, head_marker_names=HEADS,
                           robust_head=False).report
    assert equal.head_downweighted == () and any("not rigid" in w for w in equal.warnings)
    # Down-weighting it keeps the face where it belongs; equal weights do not.
    face = [i for i, nm in enumerate(lay.names) if nm not in HEADS]
    idx = [lay.index_of_name(h) for h in HEADS]
    robust = align_head(lab, lay, idx, robust=True)
    plain = align_head(lab, lay, idx, robust=False)
    err_robust = _rms(robust.positions_mm[:, face], truth[:, face])
    err_plain = _rms(plain.positions_mm[:, face], truth[:, face])
    assert err_robust < 0.4  # three markers left, 0.15 mm noise
    assert err_plain > 2 * err_robust


def test_rigid_head_markers_give_no_warning_and_equal_weights(tmp_path: Path) -> None:
    lay = default_layout()
    head = _face(720, seed=5, noise_mm=0.3)
    write_c3d(tmp_path / "rigid.c3d", lay.names, _to_lab(head, seed=5), RATE)
    rep = load_recording(tmp_path / "rigid.c3d", lay, head_marker_names=HEADS).report
    assert rep.warnings == ()
    assert rep.head_downweighted == ()
    assert rep.head_alignment_rms_mm < KABSCH_RMS_WARN_MM


def test_six_head_markers_align_better_than_three(tmp_path: Path) -> None:
    lay = default_layout()
    head = _face(720, seed=6, noise_mm=0.25)
    lab = _to_lab(head, seed=6)
    face = [i for i, nm in enumerate(lay.names) if nm.startswith(("JAW", "CHIN", "LIP"))]
    errs = {}
    for names in (["FH_R", "FH_L", "NBR"], ["FH_R", "FH_C", "FH_L", "TMP_R", "TMP_L", "NBR"]):
        out = align_head(lab, lay, [lay.index_of_name(n) for n in names], cutoff_hz=0.0)
        assert out.marker_names == tuple(names)
        assert out.warnings == ()
        errs[len(names)] = _rms(out.positions_mm[:, face], head[:, face])
    assert errs[6] < 0.8 * errs[3]
    smoothed = align_head(lab, lay, [lay.index_of_name(n) for n in HEADS])
    per_frame = align_head(lab, lay, [lay.index_of_name(n) for n in HEADS], cutoff_hz=0.0)
    assert "2 Hz" in smoothed.pose_filter and "none" in per_frame.pose_filter
    # The smoothed pose removes most of the per-frame fit's noise at the jaw.
    assert _rms(smoothed.positions_mm[:, face], head[:, face]) < 0.5 * _rms(
        per_frame.positions_mm[:, face], head[:, face]
    )


def test_inspect_reports_head_motion_rigidity_and_the_session(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from facestream.calibration.recordings import inspect_file
    from facestream.service.cli import main as cli_main

    lay = default_layout()
    lab, _ = _sliding(seed=7, slide_mm=5.0)
    write_c3d(tmp_path / "s1.c3d", lay.names, lab, RATE)
    write_c3d(tmp_path / "s2.c3d", lay.names, _to_lab(_face(360, seed=8), seed=8), RATE)
    _, rep = inspect_file(tmp_path / "s1.c3d", lay, head_marker_names=HEADS)
    assert rep.head_motion_note.startswith("FH_R,FH_C,FH_L,NBR: move up to")
    assert "(motion > 1 mm)" in rep.head_motion_note and "FH_L 3." in rep.head_motion_note
    assert rep.head_alignment_rms_mm > KABSCH_RMS_WARN_MM
    assert any("not rigid" in w for w in rep.warnings)
    _, plain = inspect_file(tmp_path / "s1.c3d", lay)
    assert plain.head_motion_note == "" and not plain.warnings
    assert cli_main(["inspect", str(tmp_path), "--session"]) == 0
    out = capsys.readouterr().out
    assert "head markers FH_R,FH_C,FH_L,NBR: move up to" in out and "rigid-fit RMS median" in out
    assert f"session {tmp_path} (2 files, loaded as calibrate loads it)" in out
    assert "head alignment on FH_R,FH_C,FH_L,NBR: 2 of 2 files" in out
    assert "down-weighted head markers: FH_L (s1.c3d)" in out
    assert "dropped 0 of 1080 frames" in out
    session_part = out[out.index(f"session {tmp_path}"):]
    assert "warnings: 2 in 1 file(s)" in session_part
    assert "warning: " in session_part and "s1.c3d: head markers are not rigid" in session_part
