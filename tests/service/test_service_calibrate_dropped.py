"""``calibrate``'s "N training frames (M dropped)" counts the training sentences' drops only.

The issue's mislabel: the held-out sentences' dropped frames were added to the
training line's count. Here only the held-out sentences lose frames.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
from facestream.calibration.regions import KinematicRegions


def _sentences(n: int, n_frames: int, seed: int) -> list[SimpleNamespace]:
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(4, 8, 3))
    out = []
    for i in range(n):
        w = rng.normal(size=(n_frames, 4))
        pos = np.einsum("tk,knc->tnc", w, basis) + 0.01 * rng.normal(size=(n_frames, 8, 3))
        out.append(SimpleNamespace(name=f"s{i + 1:02d}", positions_mm=pos))
    return out


def test_heldout_drops_are_counted_apart_from_the_training_drops() -> None:
    train = _sentences(4, 50, 0)
    heldout = _sentences(2, 50, 1)
    heldout[0].positions_mm[:7, 3, 0] = np.nan  # 7 frames lost in a held-out sentence only
    train[1].positions_mm[10:12, 5, 2] = np.nan  # and 2 in a training sentence
    est = KinematicRegions(k=3, curve=False).fit(
        train, rest_positions_mm=np.zeros((8, 3)), heldout=heldout
    )
    assert est.n_frames_dropped_train_ == 2
    assert est.n_frames_dropped_heldout_ == 7
    assert est.n_frames_dropped_ == 9
    assert est.n_frames_train_ == 4 * 50 - 2 and est.n_frames_heldout_ == 2 * 50 - 7
    rep = est.metrics()
    assert rep["n_frames_dropped_train"] == 2 and rep["n_frames_dropped_heldout"] == 7


def test_the_summary_line_names_each_part(tmp_path: Path, capsys) -> None:
    from facestream.service.commands.calibrate import print_summary

    train = _sentences(4, 50, 0)
    heldout = _sentences(2, 50, 1)
    heldout[0].positions_mm[:7, 3, 0] = np.nan
    est = KinematicRegions(k=3, curve=False).fit(
        train, rest_positions_mm=np.zeros((8, 3)), heldout=heldout,
        marker_ids=list(range(1, 9)),
    )
    layout = SimpleNamespace(ids=tuple(range(1, 9)), names=tuple(f"M{i}" for i in range(1, 9)))
    print_summary(est, layout, "m0", tmp_path / "m.npz")  # type: ignore[arg-type]
    out = capsys.readouterr().out
    assert "200 training frames (0 dropped), 93 held-out frames (7 dropped)" in out
