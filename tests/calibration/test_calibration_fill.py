"""Model-based gap filling: a missing marker from the others, by the low-rank structure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.calibration.recording_fill import (
    SPLINE_MAX_FRAMES,
    fill_gaps_model,
    fit_fill_model,
)
from facestream.calibration.recordings import load_session
from facestream.calibration.synth import read_truth, write_sessions
from facestream.service.commands import _loader_options

HEADS = ["FH_R", "FH_C", "FH_L", "NBR"]


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fill")
    write_sessions(root, seed=2, sessions=("a",), n_sentences=10, recorded=True)
    return root / "a"


def _speech_gap_error(folder: Path, **kw: object) -> tuple[float, int, int]:
    """RMS error of the filled 5-40 frame gaps against the truth (after the mean offset)."""
    lay = default_layout()
    recs = load_session(folder, lay, head_marker_names=HEADS, head_alignment="auto", **kw)
    truths = read_truth(folder / "truth.npz")
    man = json.loads((folder / "manifest.json").read_text())
    errs, unfilled = [], 0
    for rec, s in zip(recs, man["sentences"], strict=True):
        tr = truths[rec.name]
        lut = {(int(f), int(m)): i for i, (f, m) in enumerate(
            zip(tr.gap_frames, tr.gap_markers, strict=True))}
        for g in s["gaps"]:
            if not 5 <= g["n_frames"] <= 40:
                continue
            m = lay.index_of_name(g["marker"])
            for f in range(g["start_frame"], g["start_frame"] + g["n_frames"]):
                v = rec.positions_mm[f, m]
                if np.isfinite(v).all():
                    errs.append(v - tr.gap_clean_mm[lut[(f, m)]])
                else:
                    unfilled += 1
    e = np.array(errs)
    # The cleaned data's head frame is the layout's, the truth's its own: a
    # constant offset between them is not fill error.
    e -= e.mean(axis=0)
    dropped = sum(r.dropped_frames for r in recs)
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), unfilled, dropped


def test_speech_gaps_are_filled_from_the_other_markers_within_0_6_mm(session: Path) -> None:
    err, unfilled, dropped = _speech_gap_error(session)
    assert unfilled == 0 and dropped == 0
    assert err < 0.6
    err_spline, _, dropped_spline = _speech_gap_error(session, gap_fill="spline")
    assert err_spline > 2 * err  # a spline does not know what the face did
    _, _, dropped_old = _speech_gap_error(session, gap_fill="spline", max_gap_ms=100.0)
    assert dropped_old > 0  # the former limit dropped the longer gaps' frames


def test_the_leave_out_error_is_reported_and_short_gaps_stay_splines(session: Path) -> None:
    lay = default_layout()
    recs = load_session(session, lay, head_marker_names=HEADS, head_alignment="auto")
    rep = recs[0].report
    assert rep.fill_model_rank > 0
    assert 0.0 < rep.fill_error_mm < 1.0
    assert "leave-out fill error" in rep.format_text()
    total = {"spline": 0, "low-rank": 0}
    for r in recs:
        for k, v in r.report.filled_by_method.items():
            total[k] += v
    assert total["low-rank"] > 0 and total["spline"] > 0


def test_fill_by_hand_short_gaps_spline_long_gaps_model_ends_unfilled() -> None:
    rng = np.random.default_rng(0)
    n, n_markers = 600, 8
    t = np.arange(n) / 120.0
    sources = np.stack([np.sin(2 * np.pi * f * t + p) for f, p in ((3.1, 0), (4.7, 1), (1.3, 2))])
    mixing = rng.normal(0, 3.0, size=(3, n_markers * 3))
    clean = (sources.T @ mixing).reshape(n, n_markers, 3)
    noisy = clean + rng.normal(0, 0.05, size=clean.shape)
    pos = noisy.copy()
    pos[100:102, 0] = np.nan  # short: spline
    pos[200:230, 1] = np.nan  # long: model
    pos[:6, 2] = np.nan  # at the start: stays
    model = fit_fill_model([pos])
    assert model is not None and model.rank >= 3
    filled, fill = fill_gaps_model(pos, model, 120.0, 400.0)
    assert fill.by_method == {"spline": 2, "low-rank": 30}
    assert fill.filled_per_marker[:3] == [2, 30, 0]
    assert np.isnan(filled[:6, 2]).all()
    err = filled[200:230, 1] - clean[200:230, 1]
    assert float(np.sqrt(np.mean(np.sum(err**2, axis=1)))) < 0.3
    assert 2 <= SPLINE_MAX_FRAMES < 5
    # Longer than the limit: left for the caller to drop.
    filled, fill = fill_gaps_model(pos, model, 120.0, 200.0)
    assert np.isnan(filled[200:230, 1]).all() and fill.by_method["low-rank"] == 0
    # Without a model every gap is a spline.
    _, fill = fill_gaps_model(pos, None, 120.0, 400.0)
    assert fill.by_method == {"spline": 32, "low-rank": 0}


def test_too_few_complete_frames_give_no_model() -> None:
    pos = np.full((20, 5, 3), 1.0)
    assert fit_fill_model([pos]) is None


def test_the_command_line_default_gap_limit_is_the_loaders() -> None:
    from facestream.calibration.recording_fill import DEFAULT_MAX_GAP_MS

    assert _loader_options.DEFAULT_MAX_GAP_MS == DEFAULT_MAX_GAP_MS
