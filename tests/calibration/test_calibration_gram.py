"""AᵀA one sentence at a time (calibration/gram.py) against the in-memory A."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from facestream.calibration.gram import (
    MomentSum,
    StreamedGram,
    factor_streamed_gram,
    sentence_moments,
    stream_sentences,
)
from facestream.calibration.layout import default_layout
from facestream.calibration.matrix import CalibrationError, build_displacement_matrix
from facestream.calibration.recordings import (
    RecordingError,
    estimate_rest_pose,
    load_recording,
    sentence_files,
)
from facestream.calibration.regions import KinematicRegions
from facestream.calibration.selection import SelectionError, select, triangular_factor
from facestream.calibration.synth import write_sessions

LAYOUT = default_layout()
# The spline fill keeps these loads fast; the reduction does not depend on how
# the positions were filled.
LOAD = {"gap_fill": "spline", "max_gap_ms": 10.0}  # gaps of 5-40 frames stay NaN


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("gram")
    # Generator 2.0: noise, head motion and gaps, so frames get dropped.
    write_sessions(out, seed=3, sessions=("a",), n_sentences=8, recorded=True)
    return sentence_files(out / "a")


def _streamed(files: list[Path], **kw: object) -> tuple[MomentSum, list]:
    acc = MomentSum(LAYOUT.n_markers)
    heads = []
    for s in stream_sentences(files, LAYOUT, load_kwargs=LOAD, **kw):  # type: ignore[arg-type]
        acc.add(s.moments)
        heads.append(s.head)
    return acc, heads


def test_moment_sum_equals_the_gram_of_the_stacked_matrix() -> None:
    rng = np.random.default_rng(0)
    n = 6
    # Positions far from the origin and small displacements: the centring
    # must keep the rounding at the displacements' scale.
    sentences = []
    for t in (40, 1, 17, 60, 5):
        pos = 800.0 + rng.normal(size=(t, n, 3)) * 3.0
        if t > 10:
            pos[rng.integers(0, t, 3), rng.integers(0, n), 1] = np.nan
        sentences.append(pos)
    rest = 800.0 + rng.normal(size=(n, 3))
    recs = [SimpleNamespace(name=f"s{i}", positions_mm=p) for i, p in enumerate(sentences)]
    dm = build_displacement_matrix(recs, rest)
    acc = MomentSum(n)
    for r in recs:
        acc.add(sentence_moments(r.positions_mm, r.name))
    g = acc.gram(rest)
    ref = dm.matrix_mm.T @ dm.matrix_mm
    assert _rel(g.gram_mm2, ref) <= 1e-9
    assert g.n_frames_used == dm.n_frames_used
    assert g.n_frames_dropped == dm.n_frames_dropped
    assert g.frames_per_sentence == dm.frames_per_sentence
    assert g.fro2_mm2 == pytest.approx(float(np.sum(dm.matrix_mm**2)), rel=1e-12)


def test_streamed_gram_equals_the_in_memory_gram(session: list[Path]) -> None:
    recs = [load_recording(p, LAYOUT, **LOAD) for p in session]  # type: ignore[arg-type]
    rest = estimate_rest_pose(recs)
    dm = build_displacement_matrix(recs, rest)
    assert dm.n_frames_dropped > 0  # the case that needs the per-block check
    acc, heads = _streamed(session, max_workers=2)
    np.testing.assert_array_equal(estimate_rest_pose(heads), rest)
    g = acc.gram(rest)
    assert _rel(g.gram_mm2, dm.matrix_mm.T @ dm.matrix_mm) <= 1e-9
    assert (g.n_frames_used, g.n_frames_dropped) == (dm.n_frames_used, dm.n_frames_dropped)
    assert g.sentence_names == dm.sentence_names
    assert [h.path for h in heads] == session


def test_streaming_is_the_same_to_the_bit_whatever_the_workers(session: list[Path]) -> None:
    rest = np.zeros((LAYOUT.n_markers, 3))
    one, _ = _streamed(session, max_workers=1, window=1)
    two, _ = _streamed(session, max_workers=2, window=3)
    np.testing.assert_array_equal(one.gram(rest).gram_mm2, two.gram(rest).gram_mm2)


def test_a_fit_on_streamed_grams_is_the_in_memory_fit(session: list[Path]) -> None:
    recs = [load_recording(p, LAYOUT, **LOAD) for p in session]  # type: ignore[arg-type]
    rest = estimate_rest_pose(recs[:6])
    ref = KinematicRegions(k=6).fit(recs[:6], rest_positions_mm=rest, heldout=recs[6:])
    train, _ = _streamed(session[:6], max_workers=2)
    held, _ = _streamed(session[6:], max_workers=2)
    est = KinematicRegions(k=6).fit(
        train.gram(rest), rest_positions_mm=rest, heldout=held.gram(rest), marker_ids=LAYOUT.ids
    )
    assert est.selected_indices_ == ref.selected_indices_
    np.testing.assert_allclose(est.coefficients_, ref.coefficients_, rtol=1e-7, atol=1e-9)
    assert est.heldout_rms_mm_ == pytest.approx(ref.heldout_rms_mm_, rel=1e-9)
    assert est.n_frames_train_ == ref.n_frames_train_


def test_cpqr_pivots_from_the_streamed_factor_match_dgeqp3_on_a(session: list[Path]) -> None:
    import scipy.linalg as sla

    recs = [load_recording(p, LAYOUT, **LOAD) for p in session]  # type: ignore[arg-type]
    rest = estimate_rest_pose(recs)
    a = build_displacement_matrix(recs, rest).matrix_mm
    acc, _ = _streamed(session, max_workers=2)
    r = factor_streamed_gram(acc.gram(rest))
    piv = sla.qr(a, mode="r", pivoting=True)[1]
    assert select("cpqr", r, 12).indices == tuple(int(i) for i in piv[:12])


def test_a_bad_file_is_a_recording_error_naming_it(session: list[Path], tmp_path: Path) -> None:
    bad = tmp_path / "s99.c3d"
    bad.write_bytes(b"\x02P" + b"\x00" * 600)
    with pytest.raises(RecordingError, match="s99.c3d"):
        list(stream_sentences([*session[:2], bad], LAYOUT, load_kwargs=LOAD, max_workers=2))


def test_gram_errors() -> None:
    acc = MomentSum(3)
    with pytest.raises(CalibrationError, match="no frame with every marker"):
        acc.gram(np.zeros((3, 3)))
    acc.add(sentence_moments(np.ones((4, 3, 3)), "s"))
    with pytest.raises(CalibrationError, match="rest pose has shape"):
        acc.gram(np.zeros((2, 3)))
    with pytest.raises(CalibrationError, match="has 2 markers"):
        acc.add(sentence_moments(np.ones((4, 2, 3)), "t"))
    with pytest.raises(CalibrationError, match="not finite"):
        factor_streamed_gram(StreamedGram(np.full((2, 2), np.inf), 1, 0, ("s",), (1,)))


def test_the_factor_names_the_first_non_finite_row() -> None:
    a = np.ones((50, 3)) + np.eye(50, 3)
    a[37, 2] = np.inf
    for algorithm in ("auto", "tsqr"):
        with pytest.raises(SelectionError, match="row 37"):
            triangular_factor(a, block_rows=8, algorithm=algorithm)


# ------------------------------------------------------------------ the streamed session


def test_a_streamed_session_equals_the_in_memory_path(session: list[Path]) -> None:
    from facestream.calibration.gram_session import stream_session

    recs = [load_recording(p, LAYOUT, **LOAD) for p in session]  # type: ignore[arg-type]
    rest = estimate_rest_pose(recs[:6])
    s = stream_session(session[:6], session[6:], LAYOUT, load_kwargs=LOAD, max_workers=2)
    np.testing.assert_array_equal(s.rest_positions_mm, rest)
    for got, part in ((s.train, recs[:6]), (s.heldout, recs[6:])):
        dm = build_displacement_matrix(part, rest)
        assert got is not None
        assert _rel(got.gram_mm2, dm.matrix_mm.T @ dm.matrix_mm) <= 1e-9
        assert got.sentence_names == dm.sentence_names
        assert got.frames_per_sentence == dm.frames_per_sentence
    assert [f.path for f in s.train_files] == session[:6]
    assert s.rest_files == tuple(p.stem for p in session[:6])
    assert s.realigned_files == 0


def test_the_streamed_rest_pose_reads_a_bounded_sample_of_files(session: list[Path]) -> None:
    from facestream.calibration.gram_session import rest_sample, stream_session

    picks = rest_sample(len(session), 3)
    assert picks == [0, 4, 7]  # spread evenly, first and last included
    s = stream_session(session, [], LAYOUT, load_kwargs=LOAD, rest_files=3, max_workers=2)
    recs = [load_recording(session[i], LAYOUT, **LOAD) for i in picks]  # type: ignore[arg-type]
    np.testing.assert_array_equal(s.rest_positions_mm, estimate_rest_pose(recs))
    assert s.rest_files == tuple(session[i].stem for i in picks)
    assert s.heldout is None and s.train.n_frames_used > 0


def test_heads_come_back_only_for_the_rest_files(session: list[Path]) -> None:
    loads = list(stream_sentences(session[:4], LAYOUT, load_kwargs=LOAD, rest_from={1},
                                  max_workers=2))
    assert [s.head.n_frames for s in loads].count(0) == 3
    assert loads[1].head.n_frames == 30  # the first 250 ms at 120 Hz


def test_a_streamed_session_keeps_the_sessions_alignment_decision(tmp_path: Path) -> None:
    # Recorded files move their heads (they need alignment), ideal files do not: the
    # session's rule aligns every file once any needs it.
    from facestream.calibration.gram_session import stream_session

    write_sessions(tmp_path / "rec", seed=3, sessions=("a",), n_sentences=2, recorded=True)
    write_sessions(tmp_path / "ideal", seed=3, sessions=("a",), n_sentences=2)
    files = [*sentence_files(tmp_path / "rec" / "a"), *sentence_files(tmp_path / "ideal" / "a")]
    kw = LOAD | {"head_marker_names": ["FH_R", "FH_C", "FH_L", "NBR"], "head_alignment": "auto"}
    per_file = [load_recording(p, LAYOUT, **kw) for p in files]  # type: ignore[arg-type]
    assert [bool(r.report.head_markers) for r in per_file] == [True, True, False, False]
    s = stream_session(files, [], LAYOUT, load_kwargs=kw, max_workers=2)
    assert s.realigned_files == 2
    assert all(f.head_aligned for f in s.train_files)
    always = kw | {"head_alignment": "always"}
    recs = per_file[:2] + [load_recording(p, LAYOUT, **always) for p in files[2:]]  # type: ignore[arg-type]
    rest = estimate_rest_pose(recs)
    np.testing.assert_array_equal(s.rest_positions_mm, rest)
    dm = build_displacement_matrix(recs, rest)
    assert _rel(s.train.gram_mm2, dm.matrix_mm.T @ dm.matrix_mm) <= 1e-9
    assert s.train.sentence_names == dm.sentence_names
