"""write_c3d marks a missing sample the C3D way (residual -1), and it reads back as missing."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np
from facestream.calibration.c3d_io import read_c3d, write_c3d
from facestream.calibration.layout import Layout
from facestream.calibration.recordings import load_recording

RATE = 120.0


def _session(n_frames: int = 60) -> tuple[list[str], np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    labels = ["A", "B", "C"]
    pos = rng.uniform(-100.0, 100.0, size=(n_frames, 3, 3))
    missing = np.zeros((n_frames, 3), dtype=bool)
    missing[10:14, 0] = True  # a gap inside the file
    missing[:3, 2] = True  # and one at its start
    missing[-1, 1] = True  # and at its end
    pos[missing] = np.nan
    return labels, pos, missing


def test_missing_samples_are_written_with_residual_minus_one(tmp_path: Path) -> None:
    labels, pos, missing = _session()
    path = tmp_path / "gaps.c3d"
    write_c3d(path, labels, pos, RATE)
    # ezc3d, in-process (the loader reads it in a worker): the raw residuals.
    c = ezc3d.c3d(str(path))
    residual = np.asarray(c["data"]["meta_points"]["residuals"])[0]  # (n_markers, n_frames)
    np.testing.assert_array_equal(residual.T < 0, missing)
    assert (residual.T[missing] == -1.0).all()
    assert (residual.T[~missing] >= 0.0).all()
    points = np.asarray(c["data"]["points"])[:3].transpose(2, 1, 0)  # (n_frames, n_markers, 3)
    # ezc3d hides a negative-residual point as NaN; the valid ones are as written.
    assert np.isnan(points[missing]).all()
    np.testing.assert_allclose(points[~missing], pos[~missing], atol=1e-3)


def test_c3d_round_trip_in_our_reader_and_loader(tmp_path: Path) -> None:
    labels, pos, missing = _session()
    path = tmp_path / "gaps.c3d"
    write_c3d(path, labels, pos, RATE)
    raw = read_c3d(path)
    np.testing.assert_array_equal(~np.isfinite(raw.positions).all(axis=2), missing)
    np.testing.assert_allclose(raw.positions[~missing], pos[~missing], atol=1e-3)
    lay = Layout((1, 2, 3), tuple(labels), ("r",) * 3, np.zeros((3, 3)), name="t")
    rec = load_recording(path, lay, gap_fill="spline")
    # The interior gap is filled, the ones at the ends stay missing (dropped frames).
    assert np.isfinite(rec.positions_mm[10:14, 0]).all()
    assert np.isnan(rec.positions_mm[:3, 2]).all() and np.isnan(rec.positions_mm[-1, 1]).all()
    assert rec.dropped_frames == 4
    # Written back, the result reads the same again.
    again = tmp_path / "again.c3d"
    write_c3d(again, labels, rec.positions_mm, RATE)
    back = read_c3d(again)
    np.testing.assert_array_equal(
        np.isfinite(back.positions), np.isfinite(rec.positions_mm)
    )
    ok = np.isfinite(rec.positions_mm)
    np.testing.assert_allclose(back.positions[ok], rec.positions_mm[ok], atol=1e-3)
