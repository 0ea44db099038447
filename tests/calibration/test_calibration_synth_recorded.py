"""Generator 2.0: sessions recorded as a lab records them, deterministic, with their truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.c3d_io import read_c3d
from facestream.calibration.synth import TRUTH_FILE, read_truth, write_sessions


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rec")
    write_sessions(root, seed=11, n_sentences=3, recorded=True)
    return root


def test_recorded_sessions_are_deterministic(recorded: Path, tmp_path: Path) -> None:
    write_sessions(tmp_path / "again", seed=11, n_sentences=3, recorded=True)
    write_sessions(tmp_path / "other", seed=12, n_sentences=3, recorded=True)
    for ses in ("a", "b"):
        for f in ("s01.c3d", "s03.c3d", "manifest.json", TRUTH_FILE):
            same = (recorded / ses / f).read_bytes() == (tmp_path / "again" / ses / f).read_bytes()
            assert same, f"{ses}/{f} differs between two runs of one seed"
        assert (recorded / ses / "s01.c3d").read_bytes() != (
            tmp_path / "other" / ses / "s01.c3d"
        ).read_bytes()


def test_both_sessions_are_recordings_and_b_is_a_second_one(recorded: Path) -> None:
    man = {s: json.loads((recorded / s / "manifest.json").read_text()) for s in ("a", "b")}
    for m in man.values():
        rec = m["recording"]
        assert m["coordinates"] == "lab" and rec["mode"] == "lab"
        assert 0.1 <= rec["noise_mm"] <= 0.3
        assert 2.0 <= rec["head_max_angle_deg"] <= 4.0 and 2.0 <= rec["head_max_shift_mm"] <= 5.0
        assert rec["occlusions"] and rec["gap_frames_range"] == [5, 40]
        assert len(m["head_fixed_markers"]) >= 4
        assert rec["truth_file"] == TRUTH_FILE
    # Session a: the talker's own placement; b: re-attached, rescaled, another rate.
    assert man["a"]["recording"]["reattached_markers"] == 0
    assert man["a"]["recording"]["scale"] == 1.0
    b = man["b"]["recording"]
    assert b["reattached_markers"] == len(man["b"]["marker_names"])
    assert b["reattach_mm_range"][0] >= 1.0 and b["reattach_mm_range"][1] <= 3.0
    assert 0.95 <= b["scale"] <= 1.05 and 0.7 <= b["speaking_rate_factor"] <= 1.3


def test_the_truth_is_in_head_coordinates(recorded: Path) -> None:
    m = json.loads((recorded / "b" / "manifest.json").read_text())
    names = m["marker_names"]
    heads = [names.index(h) for h in m["head_fixed_markers"]]
    truths = read_truth(recorded / "b" / TRUTH_FILE)
    for s in m["sentences"]:
        name = Path(s["file"]).stem
        lab = read_c3d(recorded / "b" / s["file"]).positions
        head = truths[name].head_positions_mm(lab)
        assert np.isfinite(head).all()  # the blanked samples come from the truth
        # In the lab the head moves by millimetres; in head coordinates the
        # head-fixed markers hold still up to the marker noise.
        lab_spread = np.nanstd(lab[:, heads], axis=0).max()
        head_spread = np.std(head[:, heads], axis=0).max()
        assert lab_spread > 0.5 and head_spread < 0.4
        gaps = truths[name].gap_mask(len(names))
        assert gaps.any() and np.isnan(lab[gaps]).all()
