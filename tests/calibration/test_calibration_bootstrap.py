"""The bootstrap over sentences (calibration/bootstrap.py).

Sentences are drawn from one fixed low-rank talker plus noise, so the
figures' spread is sampling noise only and must shrink as the sessions grow.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from facestream.calibration.bootstrap import (
    BOOTSTRAP_FIGURES,
    SentenceGrams,
    Spread,
    bootstrap_compare,
    resample_counts,
    sentence_grams,
)
from facestream.calibration.gram import factor_streamed_gram
from facestream.calibration.matrix import CalibrationError, build_displacement_matrix
from facestream.calibration.selection import select
from facestream.calibration.selection_factor import triangular_factor

N_MARKERS = 16


def _talker(seed: int = 7) -> np.ndarray:
    """A fixed 5-mode basis of marker displacements, (5, n, 3) mm."""
    return np.random.default_rng(seed).normal(size=(5, N_MARKERS, 3))


def _session(n_sentences: int, seed: int, n_frames: int = 40) -> list[SimpleNamespace]:
    """Sentences of the talker: random mode weights (decaying), 0.05 mm noise."""
    rng = np.random.default_rng(seed)
    basis = _talker()
    scale = np.array([3.0, 2.0, 1.5, 1.0, 0.7])
    out = []
    for i in range(n_sentences):
        w = rng.normal(size=(n_frames, 5)) * scale
        pos = np.einsum("tk,knc->tnc", w, basis) + 0.05 * rng.normal(size=(n_frames, N_MARKERS, 3))
        out.append(SimpleNamespace(name=f"s{i + 1:02d}", positions_mm=pos))
    return out


def _grams(n_sentences: int, seed: int) -> SentenceGrams:
    return sentence_grams(_session(n_sentences, seed), np.zeros((N_MARKERS, 3)))


POS = np.random.default_rng(3).normal(size=(N_MARKERS, 3)) * 20.0


def test_sentence_grams_add_up_to_the_stacked_matrix_gram() -> None:
    recs = _session(5, 0)
    recs[2].positions_mm[3:9, 4, 1] = np.nan  # dropped frames, as the matrix drops them
    rest = np.random.default_rng(1).normal(size=(N_MARKERS, 3))
    sg = sentence_grams(recs, rest)
    a = build_displacement_matrix(recs, rest).matrix_mm
    np.testing.assert_allclose(sg.total(), a.T @ a, rtol=1e-10, atol=1e-8)
    assert sg.n_frames.tolist() == [40, 40, 34, 40, 40]
    # A resample's Gram is the weighted sum: sentence 2 twice, sentence 0 not at all.
    counts = np.array([0, 1, 2, 1, 1])
    twice = [recs[1], recs[2], recs[2], recs[3], recs[4]]
    b = build_displacement_matrix(twice, rest).matrix_mm
    np.testing.assert_allclose(sg.resampled(counts), b.T @ b, rtol=1e-10, atol=1e-8)


def test_resample_counts_draw_each_session_size_and_follow_the_seed() -> None:
    c1 = resample_counts(30, 200, np.random.default_rng(5))
    c2 = resample_counts(30, 200, np.random.default_rng(5))
    assert c1.shape == (200, 30) and np.all(c1.sum(axis=1) == 30)
    assert np.array_equal(c1, c2)
    assert not np.array_equal(c1, resample_counts(30, 200, np.random.default_rng(6)))
    # With replacement: some sentence is drawn twice or more in nearly every resample.
    assert np.mean(c1.max(axis=1) >= 2) > 0.9


def test_the_same_seed_gives_the_same_draws_and_another_seed_others() -> None:
    ga, gb = _grams(8, 1), _grams(8, 2)
    run = {s: bootstrap_compare(ga, gb, ["cpqr", "forward"], 4, positions_mm=POS,
                                n_resamples=30, seed=s) for s in (11, 12)}
    first = bootstrap_compare(ga, gb, ["cpqr", "forward"], 4, positions_mm=POS,
                              n_resamples=30, seed=11)
    for m in ("cpqr", "forward"):
        for f in BOOTSTRAP_FIGURES:
            assert np.array_equal(first.draws[m][f], run[11].draws[m][f]), (m, f)
    assert not np.array_equal(first.draws["cpqr"]["sigma_k_a"], run[12].draws["cpqr"]["sigma_k_a"])
    assert first.as_dict("cpqr") == run[11].as_dict("cpqr")


def test_identical_sentences_have_no_spread() -> None:
    one = _session(1, 4)[0]
    recs = [SimpleNamespace(name=f"s{i}", positions_mm=one.positions_mm) for i in range(6)]
    g = sentence_grams(recs, np.zeros((N_MARKERS, 3)))
    boot = bootstrap_compare(g, g, ["cpqr", "fssr"], 4, positions_mm=POS, n_resamples=25, seed=0)
    for m in ("cpqr", "fssr"):
        for f in BOOTSTRAP_FIGURES:
            s = boot.spread(m, f)
            assert s.sd == pytest.approx(0.0, abs=1e-9 * max(1.0, abs(s.mean))), (m, f)
            assert s.high - s.low == pytest.approx(0.0, abs=1e-9 * max(1.0, abs(s.mean)))
        # Both sessions are the same sentences: every resample keeps every marker.
        assert np.all(boot.draws[m]["overlap"] == 4)
    # The resamples' figure is the full data's (six copies of one sentence = 6 x its Gram).
    r = triangular_factor(np.concatenate(
        [one.positions_mm.transpose(2, 0, 1).reshape(-1, N_MARKERS)] * 6))
    assert boot.spread("cpqr", "sigma_k_a").mean == pytest.approx(select("cpqr", r, 4).sigma_k)


def test_the_spread_shrinks_as_the_sessions_grow() -> None:
    def rel_sd(n_sentences: int, figure: str) -> float:
        boot = bootstrap_compare(_grams(n_sentences, 20), _grams(n_sentences, 21), ["cpqr"], 4,
                                 positions_mm=POS, n_resamples=60, seed=3)
        s = boot.spread("cpqr", figure)
        return s.sd / s.mean

    for figure in ("sigma_k_a", "residual_b_mm"):
        small, large = rel_sd(6, figure), rel_sd(60, figure)
        # Ten times the sentences: about 1/sqrt(10) of the spread; 0.6 leaves room for noise.
        assert large < 0.6 * small, (figure, small, large)
        assert small > 0


def test_contrasts_are_paired_differences() -> None:
    ga, gb = _grams(8, 30), _grams(8, 31)
    boot = bootstrap_compare(ga, gb, ["cpqr", "forward", "gks"], 4, positions_mm=POS,
                             n_resamples=40, seed=9)
    c = boot.contrast("forward", "cpqr", "transfer_regret")
    diff = boot.draws["forward"]["transfer_regret"] - boot.draws["cpqr"]["transfer_regret"]
    assert c.mean == pytest.approx(float(diff.mean()))
    assert c.sd == pytest.approx(float(diff.std(ddof=1)))
    self_c = boot.contrast("cpqr", "cpqr", "overlap")
    assert self_c.low == self_c.high == 0.0 and self_c.holds_zero
    d = boot.as_dict("cpqr")
    assert set(d["contrasts"]) == {"forward", "gks"}
    assert d["contrasts"]["gks"]["overlap"]["within_noise"] == boot.contrast(
        "gks", "cpqr", "overlap").holds_zero
    # Regret is over the best residual on b among the methods on the same resample.
    best = np.minimum.reduce([boot.draws[m]["residual_b_mm"] for m in boot.methods])
    for m in boot.methods:
        own = boot.draws[m]["residual_b_mm"] / best
        assert np.all(own >= 1.0 - 1e-12)
        assert np.allclose(boot.draws[m]["transfer_regret_same_method"]
                           * boot.draws[m]["residual_b_mm"] / best,
                           boot.draws[m]["transfer_regret"])


def test_spread_summary_of_known_values() -> None:
    s = Spread.of(np.arange(101.0), level=0.95)
    assert (s.low, s.median, s.high, s.mean) == pytest.approx((2.5, 50.0, 97.5, 50.0))
    assert s.n == 101 and s.sd == pytest.approx(float(np.arange(101.0).std(ddof=1)))
    assert not s.holds_zero and Spread.of(np.array([-1.0, 2.0])).holds_zero


def test_bad_requests_are_refused() -> None:
    ga = _grams(4, 40)
    with pytest.raises(CalibrationError, match="optimal cannot be bootstrapped"):
        bootstrap_compare(ga, ga, ["optimal"], 3, positions_mm=POS, n_resamples=5)
    with pytest.raises(CalibrationError, match="at least 2 resamples"):
        bootstrap_compare(ga, ga, ["cpqr"], 3, positions_mm=POS, n_resamples=1)
    other = SentenceGrams(np.zeros((2, 5, 5)), np.zeros(2, dtype=np.int64), ("x", "y"))
    with pytest.raises(CalibrationError, match="session a has 16 markers, session b 5"):
        bootstrap_compare(ga, other, ["cpqr"], 3, positions_mm=POS, n_resamples=5)
    with pytest.raises(CalibrationError, match="session b's held-out sentences have 5 markers"):
        bootstrap_compare(ga, ga, ["cpqr"], 3, positions_mm=POS, n_resamples=5, heldout_b=other)
    with pytest.raises(CalibrationError, match="counts for 3 sentences"):
        ga.resampled(np.ones(3, dtype=np.int64))


def test_a_resample_short_of_rank_k_is_named() -> None:
    # Each sentence moves the markers along its own single mode (rank 3 in A: its x, y and z
    # rows): the four together have rank 12, a resample that misses one 9 (most miss one).
    rng = np.random.default_rng(50)
    recs = []
    for i in range(4):
        mode = rng.normal(size=(N_MARKERS, 3))
        w = rng.normal(size=(30, 1, 1))
        recs.append(SimpleNamespace(name=f"s{i + 1:02d}", positions_mm=w * mode))
    g = sentence_grams(recs, np.zeros((N_MARKERS, 3)))
    assert len(select("cpqr", factor_streamed_gram(g.total()), 12).indices) == 12  # full data: ok
    with pytest.raises(CalibrationError, match=r"bootstrap resample \d+ \(\d distinct sentences: "
                                               r"s0.*--bootstrap 0"):
        bootstrap_compare(g, g, ["cpqr"], 12, positions_mm=POS, n_resamples=20, seed=0)


def test_workers_give_the_same_draws_as_one_process() -> None:
    ga, gb = _grams(8, 60), _grams(8, 61)
    seen: list[int] = []
    one = bootstrap_compare(ga, gb, ["cpqr", "fssr"], 4, positions_mm=POS, n_resamples=13,
                            seed=2)
    two = bootstrap_compare(ga, gb, ["cpqr", "fssr"], 4, positions_mm=POS, n_resamples=13,
                            seed=2, workers=2, progress=lambda done, total: seen.append(done))
    for m in ("cpqr", "fssr"):
        assert np.array_equal(one.draws[m]["overlap"], two.draws[m]["overlap"])
        for f in BOOTSTRAP_FIGURES:
            np.testing.assert_allclose(two.draws[m][f], one.draws[m][f], rtol=1e-12, atol=0)
    assert seen[-1] == 13 and seen == sorted(seen)


def test_a_worker_reports_a_short_resample_too() -> None:
    rng = np.random.default_rng(50)
    recs = [SimpleNamespace(name=f"s{i + 1:02d}", positions_mm=rng.normal(size=(30, 1, 1))
                            * rng.normal(size=(N_MARKERS, 3))) for i in range(4)]
    g = sentence_grams(recs, np.zeros((N_MARKERS, 3)))
    with pytest.raises(CalibrationError, match=r"bootstrap resample \d+ \(\d distinct"):
        bootstrap_compare(g, g, ["cpqr"], 12, positions_mm=POS, n_resamples=20, seed=0, workers=2)


def test_heldout_sentences_add_their_error_and_leave_the_rest_alone() -> None:
    from facestream.calibration.bootstrap import HELDOUT_FIGURES
    from facestream.calibration.regions_coefficients import fit_coefficients, rms_errors

    rest = np.zeros((N_MARKERS, 3))
    ga, gb = _grams(10, 70), _grams(10, 71)
    ha, hb = sentence_grams(_session(6, 72), rest), sentence_grams(_session(6, 73), rest)
    plain = bootstrap_compare(ga, gb, ["cpqr", "forward"], 4, positions_mm=POS,
                              n_resamples=40, seed=1)
    with_ho = bootstrap_compare(ga, gb, ["cpqr", "forward"], 4, positions_mm=POS,
                                n_resamples=40, seed=1, heldout_a=ha, heldout_b=hb)
    assert with_ho.figures == BOOTSTRAP_FIGURES + HELDOUT_FIGURES
    assert plain.figures == BOOTSTRAP_FIGURES
    for m in ("cpqr", "forward"):
        for f in BOOTSTRAP_FIGURES:  # the training resamples are the same draws
            assert np.array_equal(plain.draws[m][f], with_ho.draws[m][f]), (m, f)
    # Centred on the full data's held-out error (train on all of a, test on all of a's held-out).
    r_tr = factor_streamed_gram(ga.total())
    sel = list(select("cpqr", r_tr, 4).indices)
    full = rms_errors(factor_streamed_gram(ha.total()), int(ha.n_frames.sum()), sel,
                      fit_coefficients(r_tr, sel))[0]
    s = with_ho.spread("cpqr", "heldout_rms_a_mm")
    assert s.low <= full <= s.high and s.sd > 0
    assert "heldout_rms_b_mm" in with_ho.as_dict("cpqr")["contrasts"]["forward"]
    # Identical held-out sentences and identical training sentences: no spread at all.
    one = _session(1, 74)[0]
    same = sentence_grams([one] * 5, rest)
    flat = bootstrap_compare(same, same, ["cpqr"], 4, positions_mm=POS, n_resamples=10,
                             seed=0, heldout_a=same)
    assert flat.spread("cpqr", "heldout_rms_a_mm").sd == pytest.approx(0.0, abs=1e-12)
