"""The region estimator, the displacement matrix and the sentence split."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from facestream.calibration.matrix import (
    CalibrationError,
    SentenceRangeError,
    build_displacement_matrix,
    parse_sentence_range,
    split_sentences,
)
from facestream.calibration.regions import KinematicRegions, NotFittedError, parse_k_rule
from facestream.calibration.selection import RankDeficientError, SelectionError


def known_recordings(n=15, k=4, n_sent=6, frames=200, noise=0.01, seed=0):
    """Recordings whose displacements are exactly A_S C (+ noise) with known S, C."""
    rng = np.random.default_rng(seed)
    s = sorted(int(i) for i in rng.choice(n, k, replace=False))
    c = np.zeros((k, n))
    for j in range(n):
        par = rng.choice(k, 2, replace=False)
        c[par, j] = rng.uniform(0.2, 0.5, 2) * rng.choice([-1, 1], 2)
    c[:, s] = np.eye(k)
    rest = rng.normal(size=(n, 3)) * 30
    recs = []
    for i in range(n_sent):
        d_sel = rng.normal(size=(frames, k, 3)) * rng.uniform(2, 6, k)[None, :, None]
        disp = np.einsum("kn,tkc->tnc", c, d_sel) + noise * rng.normal(size=(frames, n, 3))
        recs.append(SimpleNamespace(name=f"s{i + 1:02d}", positions_mm=rest + disp, path=None))
    return recs, rest, s, c


# ------------------------------------------------------------------ matrix


def test_matrix_stacks_x_then_y_then_z_over_sentences():
    rest = np.zeros((2, 3))
    p1 = np.arange(12, dtype=float).reshape(2, 2, 3)  # 2 frames
    p2 = 100 + np.arange(6, dtype=float).reshape(1, 2, 3)
    dm = build_displacement_matrix(
        [
            SimpleNamespace(name="s01", positions_mm=p1),
            SimpleNamespace(name="s02", positions_mm=p2),
        ],
        rest,
    )
    a = dm.matrix_mm
    assert a.shape == (9, 2)
    # marker 0: x over frames (0, 6, 100), then y (1, 7, 101), then z (2, 8, 102)
    assert a[:, 0].tolist() == [0, 6, 100, 1, 7, 101, 2, 8, 102]
    assert dm.frames_per_sentence == (2, 1)


def test_matrix_drops_and_counts_frames_with_nan():
    pos = np.ones((5, 3, 3))
    pos[1, 2, 0] = np.nan
    pos[3, 0, :] = np.nan
    rec = SimpleNamespace(name="s01", positions_mm=pos)
    dm = build_displacement_matrix([rec], np.zeros((3, 3)))
    assert dm.n_frames_used == 3 and dm.n_frames_dropped == 2
    assert np.all(np.isfinite(dm.matrix_mm))


def test_matrix_names_the_recording_with_the_wrong_shape():
    rec = SimpleNamespace(name="s07", positions_mm=np.zeros((4, 5, 3)))
    with pytest.raises(CalibrationError, match="recording 's07'.*expected \\(n_frames, 6, 3\\)"):
        build_displacement_matrix([rec], np.zeros((6, 3)))


def test_matrix_refuses_all_frames_incomplete():
    rec = SimpleNamespace(name="s01", positions_mm=np.full((4, 2, 3), np.nan))
    with pytest.raises(CalibrationError, match="no frame with every marker present"):
        build_displacement_matrix([rec], np.zeros((2, 3)))


# ------------------------------------------------------------------ ranges


def test_parse_sentence_range():
    assert parse_sentence_range("1-3, 7,9-10") == (1, 2, 3, 7, 9, 10)
    with pytest.raises(SentenceRangeError, match="descending"):
        parse_sentence_range("5-2")
    with pytest.raises(SentenceRangeError, match="cannot read 'x'"):
        parse_sentence_range("1-3,x")
    with pytest.raises(SentenceRangeError, match="empty"):
        parse_sentence_range(" , ")


def test_split_default_is_the_papers_split():
    items = list(range(1, 51))
    tr, ho, trn, hon = split_sentences(items)
    assert tr == list(range(1, 31)) and ho == list(range(31, 51))


def test_split_refuses_overlap():
    with pytest.raises(SentenceRangeError, match="overlap at 25-30"):
        split_sentences(list(range(50)), "1-30", "25-50")


def test_split_refuses_beyond_session_unless_clipped():
    with pytest.raises(SentenceRangeError, match="held-out sentences 31-50 are beyond"):
        split_sentences(list(range(10)), "1-5", "31-50")
    tr, ho, _, _ = split_sentences(list(range(40)), "1-30", "31-50", clip=True)
    assert len(tr) == 30 and len(ho) == 10


def test_split_refuses_empty_training_range():
    with pytest.raises(SentenceRangeError, match="training range is empty"):
        split_sentences(list(range(5)), "10-20", None, clip=True)


# ------------------------------------------------------------------ estimator


def test_not_fitted_error_before_fit():
    est = KinematicRegions(k=3)
    assert not hasattr(est, "coefficients_")
    with pytest.raises(NotFittedError, match="not fitted yet"):
        est.reconstruct(np.zeros((3, 3)))
    with pytest.raises(NotFittedError, match="not fitted yet"):
        est.metrics()


@pytest.mark.parametrize("method", ["cpqr", "fssr", "backward", "gks", "srrqr"])
def test_fit_recovers_known_subset_and_coefficients(method):
    recs, rest, s, c = known_recordings()
    est = KinematicRegions(k=4, method=method).fit(recs[:4], rest_positions_mm=rest,
                                                   heldout=recs[4:])
    assert sorted(est.selected_indices_) == s
    order = list(est.selected_indices_)
    expected = c[[s.index(i) for i in order]]
    assert np.allclose(est.coefficients_, expected, atol=2e-3)
    assert np.array_equal(est.coefficients_[:, order], np.eye(4))
    assert est.selected_ids_ == tuple(i + 1 for i in order)


def test_metrics_match_direct_computation_on_a():
    recs, rest, s, c = known_recordings(noise=0.2, seed=3)
    est = KinematicRegions(k=4).fit(recs[:4], rest_positions_mm=rest, heldout=recs[4:])
    a = build_displacement_matrix(recs[:4], rest).matrix_mm
    sel = list(est.selected_indices_)
    e = a - a[:, sel] @ est.coefficients_
    t = a.shape[0] // 3
    assert est.residual_fro_mm_ == pytest.approx(np.linalg.norm(e), rel=1e-9)
    assert est.relative_residual_ == pytest.approx(np.linalg.norm(e) / np.linalg.norm(a), rel=1e-9)
    assert est.sigma_k_ == pytest.approx(np.linalg.svd(a[:, sel], compute_uv=False)[-1])
    # Per-marker RMS is the 3-D distance error over frames.
    d = e.reshape(3, t, -1)
    per = np.sqrt(np.mean(np.sum(d**2, axis=0), axis=0))
    assert np.allclose(est.train_rms_per_marker_mm_, per, rtol=1e-9, atol=1e-12)
    assert est.train_rms_mm_ == pytest.approx(np.sqrt(np.mean(np.sum(d**2, axis=0))), rel=1e-9)
    assert np.all(est.train_rms_per_marker_mm_[sel] < 1e-9)
    # Held-out score equals the reconstruction error computed frame by frame.
    pos = np.concatenate([r.positions_mm for r in recs[4:]])
    disp = pos - rest
    rec = est.reconstruct(disp[:, sel, :])
    direct = np.sqrt(np.mean(np.sum((rec - disp) ** 2, axis=2)))
    assert est.heldout_rms_mm_ == pytest.approx(direct, rel=1e-9)
    assert est.heldout_score(recs[4:]) == pytest.approx(direct, rel=1e-9)
    overall, per_ho = est.heldout_score(recs[4:], per_marker=True)
    assert per_ho.shape == (15,)


def test_fit_on_a_bare_matrix():
    recs, rest, s, _ = known_recordings()
    a = build_displacement_matrix(recs, rest).matrix_mm
    est = KinematicRegions(k=4).fit(a)
    assert sorted(est.selected_indices_) == s
    assert est.rest_positions_mm_ is None
    assert est.heldout_rms_mm_ is None


def test_reconstruct_shapes():
    recs, rest, _, _ = known_recordings()
    est = KinematicRegions(k=4).fit(recs, rest_positions_mm=rest)
    assert est.reconstruct(np.zeros((4, 3))).shape == (15, 3)
    assert est.reconstruct(np.zeros((7, 4, 3))).shape == (7, 15, 3)
    with pytest.raises(CalibrationError, match="need \\(\\.\\.\\., 4, 3\\)"):
        est.reconstruct(np.zeros((5, 3)))


def test_k_curve_is_reported_and_decreasing_for_cpqr():
    recs, rest, _, _ = known_recordings()
    est = KinematicRegions(k=4, max_k=8).fit(recs[:4], rest_positions_mm=rest, heldout=recs[4:])
    curve = est.metrics()["k_curve"]
    assert [c["k"] for c in curve] == list(range(1, 9))
    tr = [c["train_rms_mm"] for c in curve]
    assert all(b <= a + 1e-12 for a, b in zip(tr, tr[1:], strict=False))
    assert curve[3]["selected_ids"] == list(est.selected_ids_)


def test_gap_rule_finds_the_true_k():
    recs, rest, s, _ = known_recordings(noise=0.01)
    est = KinematicRegions(k=10, k_rule="gap", max_k=10).fit(recs, rest_positions_mm=rest)
    assert est.k_ == 4 and sorted(est.selected_indices_) == s


def test_tolerance_rule_picks_the_smallest_k_below_tolerance():
    recs, rest, s, _ = known_recordings(noise=0.01)
    est = KinematicRegions(k=10, k_rule="tolerance:0.5", max_k=8).fit(
        recs[:4], rest_positions_mm=rest, heldout=recs[4:]
    )
    curve = est.k_curve_
    assert est.k_ == 4
    assert curve[3]["heldout_rms_mm"] < 0.5 <= curve[2]["heldout_rms_mm"]


def test_tolerance_rule_needs_heldout_and_reports_unreachable():
    recs, rest, _, _ = known_recordings(noise=1.0)
    with pytest.raises(CalibrationError, match="needs held-out sentences"):
        KinematicRegions(k_rule="tolerance:0.5").fit(recs, rest_positions_mm=rest)
    with pytest.raises(CalibrationError, match="no k up to 3 brings the held-out RMS error below"):
        KinematicRegions(k=3, k_rule="tolerance:0.001", max_k=3).fit(
            recs[:4], rest_positions_mm=rest, heldout=recs[4:]
        )


def test_parse_k_rule():
    assert parse_k_rule("fixed").kind == "fixed"
    assert parse_k_rule("tolerance:0.25").tolerance_mm == 0.25
    with pytest.raises(CalibrationError, match="unknown k rule 'best'"):
        parse_k_rule("best")
    with pytest.raises(CalibrationError, match="must be > 0 mm"):
        parse_k_rule("tolerance:-1")


def test_bad_k_and_rank_deficiency_are_reported():
    recs, rest, _, _ = known_recordings(noise=0.0)  # exact rank 4
    with pytest.raises(SelectionError, match="k=16 is larger than the number of markers n=15"):
        KinematicRegions(k=16).fit(recs, rest_positions_mm=rest)
    with pytest.raises(RankDeficientError, match="only 4 linearly independent"):
        KinematicRegions(k=5, curve=False).fit(recs, rest_positions_mm=rest)
    with pytest.raises(SelectionError, match="unknown selection method"):
        KinematicRegions(method="pca").fit(recs, rest_positions_mm=rest)


def test_recordings_need_a_rest_pose_for_heldout_score():
    recs, rest, _, _ = known_recordings()
    a = build_displacement_matrix(recs, rest).matrix_mm
    est = KinematicRegions(k=4).fit(a)
    with pytest.raises(CalibrationError, match="need a rest pose"):
        est.heldout_score(recs)


# ------------------------------------------------------------------ the gap rule


def test_gap_k_skips_the_first_ratio_and_respects_bounds():
    from facestream.calibration.regions import gap_k

    # |r11|/|r22| = 10 is the largest ratio, the real gap is after k = 4 (ratio 5).
    diag = [100.0, 10.0, 8.0, 7.0, 1.4, 1.2, 1.0]
    assert gap_k(diag, 6) == 4
    assert gap_k(diag, 6, k_min=1) == 1
    assert gap_k(diag, 3) == 2  # the gap lies beyond max_k: best ratio within bounds
    assert gap_k(diag, 2) == 2  # max_k <= k_min: max_k
    assert gap_k([5.0, 4.0, 0.0], 2) == 2  # an exact zero after k = 2


def test_gap_rule_with_one_dominant_motion_finds_the_rank_gap():
    # One selected marker moves 100x more (a jaw-like source) and the noise is
    # 0.3 mm: the first ratio of the R diagonal dwarfs the others, yet the rank
    # gap is after k = 4.
    recs, rest, s, c = known_recordings(noise=0.01, seed=3)
    rng = np.random.default_rng(5)
    for r in recs:
        d = r.positions_mm - rest
        d_sel = d[:, s] * 1.0
        d_sel[:, 0] *= 100.0
        r.positions_mm = rest + np.einsum("kn,tkc->tnc", c, d_sel) + 0.3 * rng.normal(
            size=d.shape)
    est = KinematicRegions(k=10, k_rule="gap", max_k=10).fit(recs, rest_positions_mm=rest)
    diag = est.r_diag_
    assert diag[0] / diag[1] > diag[3] / diag[4]  # the old rule would answer k = 1
    assert est.k_ == 4 and sorted(est.selected_indices_) == s
    assert est.k_rule_ == "gap:2"
    assert parse_k_rule("gap:3").k_min == 3
    with pytest.raises(CalibrationError, match="KMIN must be"):
        parse_k_rule("gap:x")


def test_fit_reads_a_generator_of_recordings_once():
    recs, rest, s, _ = known_recordings()
    for r in recs:
        r.rate_hz = 120.0  # the rest pose is taken from each one's first 250 ms
    est = KinematicRegions(k=4).fit(r for r in recs)
    assert sorted(est.selected_indices_) == s
    np.testing.assert_array_equal(
        est.rest_positions_mm_, KinematicRegions(k=4).fit(recs).rest_positions_mm_
    )
