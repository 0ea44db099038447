"""The blendshape rig: recovery through the default rig, the file, the solve's contract."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.rig import ARKIT_NAMES, UNSEEN_NAMES, Rig, RigFileError
from facestream.calibration.rig_default import default_rig

# Shapes that pull the same markers in opposite directions: a face does not
# hold both, and their sum is not identifiable from markers.
_ANTAGONISTS = (
    ("eyeBlinkLeft", "eyeWideLeft"),
    ("eyeBlinkRight", "eyeWideRight"),
    ("jawLeft", "jawRight"),
    ("mouthLeft", "mouthRight"),
    ("jawLeft", "mouthRight"),
    ("jawRight", "mouthLeft"),
)


@pytest.fixture(scope="module")
def rig() -> Rig:
    return default_rig()


def _random_weights(rng: np.random.Generator, n_frames: int) -> np.ndarray:
    seen = [i for i, n in enumerate(ARKIT_NAMES) if n not in UNSEEN_NAMES]
    w = np.zeros((n_frames, len(ARKIT_NAMES)))
    active = rng.random((n_frames, len(seen))) < 0.3
    w[:, seen] = rng.random((n_frames, len(seen))) * active
    for a, b in _ANTAGONISTS:
        ia, ib = ARKIT_NAMES.index(a), ARKIT_NAMES.index(b)
        w[(w[:, ia] > 0) & (w[:, ib] > 0), ib] = 0.0
    return w


def test_default_rig_has_the_52_arkit_names_and_zero_unseen_fields(rig: Rig) -> None:
    assert rig.names == ARKIT_NAMES and len(ARKIT_NAMES) == 52
    assert len(UNSEEN_NAMES) == 9  # 8 gaze + tongueOut
    for i, name in enumerate(ARKIT_NAMES):
        moved = float(np.abs(rig.displacements_mm[i]).max())
        assert (moved == 0.0) == (name in UNSEEN_NAMES), name


def test_weights_are_recovered_from_noisy_displacements(rig: Rig) -> None:
    rng = np.random.default_rng(14)
    weights = _random_weights(rng, 400)
    disp = rig.displacements(weights) + rng.normal(0.0, 0.2, size=(400, rig.n_markers, 3))
    markers = disp + rig.rest_positions_mm
    est = rig.solve(markers)
    assert est.shape == weights.shape
    assert float(np.abs(est - weights).mean()) < 0.05
    assert est.min() >= 0.0 and est.max() <= 1.0
    unseen = [ARKIT_NAMES.index(n) for n in UNSEEN_NAMES]
    assert not est[:, unseen].any()


def test_solve_of_one_frame_and_a_session_rest_pose(rig: Rig) -> None:
    rest = rig.rest_positions_mm + 1.5
    w = np.zeros(52)
    w[ARKIT_NAMES.index("jawOpen")] = 0.6
    frame = rest + rig.displacements(w[None])[0]
    est = rig.solve(frame, rest_mm=rest)
    assert est.shape == (1, 52)
    assert est[0, ARKIT_NAMES.index("jawOpen")] == pytest.approx(0.6, abs=1e-3)


def test_weights_beyond_full_activation_are_clipped(rig: Rig) -> None:
    w = np.zeros((1, 52))
    w[0, ARKIT_NAMES.index("cheekPuff")] = 1.7
    est = rig.solve_displacements(rig.displacements(w))
    assert est[0, ARKIT_NAMES.index("cheekPuff")] == 1.0


def test_solve_refuses_wrong_shapes_and_non_finite_markers(rig: Rig) -> None:
    with pytest.raises(ValueError, match="markers must have shape"):
        rig.solve(np.zeros((2, 10, 3)))
    bad = np.array(rig.rest_positions_mm)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or infinity"):
        rig.solve(bad)


def test_rig_file_round_trip(rig: Rig, tmp_path: Path) -> None:
    path = tmp_path / "rig.npz"
    rig.save(path)
    back = Rig.load(path)
    assert back.names == rig.names and back.marker_names == rig.marker_names
    np.testing.assert_array_equal(back.displacements_mm, rig.displacements_mm)
    assert back.regularization_mm2 == rig.regularization_mm2
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["metadata"][0]))
    assert meta["format"] == "facestream-blendshape-rig" and meta["format_version"] == 1


def test_rig_file_of_unknown_version_or_wrong_shape_is_refused(rig: Rig, tmp_path: Path) -> None:
    path = tmp_path / "rig.npz"
    rig.save(path)
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["metadata"][0]))
    meta["format_version"] = 99
    bad = tmp_path / "v99.npz"
    np.savez(bad, **{**data, "metadata": np.array([json.dumps(meta)])})
    with pytest.raises(RigFileError, match="unknown rig format version 99"):
        Rig.load(bad)
    short = tmp_path / "short.npz"
    np.savez(short, **{**data, "displacements_mm": data["displacements_mm"][:, :10]})
    with pytest.raises(RigFileError, match=r"short\.npz: displacements have shape"):
        Rig.load(short)
    with pytest.raises(RigFileError, match="no such rig file"):
        Rig.load(tmp_path / "absent.npz")


def test_dependent_shapes_without_regularization_are_refused(rig: Rig) -> None:
    with pytest.raises(RigFileError, match="linearly dependent"):
        Rig(
            names=("a", "b"),
            displacements_mm=np.stack([rig.displacements_mm[17], -rig.displacements_mm[17]]),
            rest_positions_mm=rig.rest_positions_mm,
            marker_names=rig.marker_names,
            layout_name=rig.layout_name,
            regularization_mm2=0.0,
        )


def test_smoothing_damps_noise_flicker_and_settles_on_the_unsmoothed_pose(rig: Rig) -> None:
    rng = np.random.default_rng(21)
    w = np.zeros(52)
    w[ARKIT_NAMES.index("jawOpen")] = 0.6
    w[ARKIT_NAMES.index("mouthSmileLeft")] = 0.4
    disp = rig.displacements(np.tile(w, (300, 1))) + rng.normal(0.0, 0.2, (300, rig.n_markers, 3))
    plain = rig.solve_displacements(disp)
    np.testing.assert_array_equal(rig.solve_displacements(disp, smoothing_mm2=0.0), plain)
    smooth = rig.solve_displacements(disp, smoothing_mm2=50.0)
    flicker = [float(np.abs(np.diff(x[100:], axis=0)).mean()) for x in (plain, smooth)]
    assert flicker[1] < 0.4 * flicker[0]
    assert float(np.abs(smooth[100:] - w).mean()) < float(np.abs(plain[100:] - w).mean())
    # A step from rest lags, then settles where the unsmoothed solve is.
    assert np.abs(smooth[0] - w).max() > 0.1
    assert np.abs(smooth[100:].mean(axis=0) - w).max() < 0.05  # NNLS keeps a noise bias
    assert smooth.min() >= 0.0 and smooth.max() <= 1.0


def test_smoothing_continues_from_the_previous_weights(rig: Rig) -> None:
    w = np.zeros(52)
    w[ARKIT_NAMES.index("browInnerUp")] = 0.7
    disp = rig.displacements(np.tile(w, (4, 1)))
    # Split in two calls, the second told where the first ended: the same as one call.
    whole = rig.solve_displacements(disp, smoothing_mm2=30.0)
    first = rig.solve_displacements(disp[:2], smoothing_mm2=30.0)
    second = rig.solve_displacements(disp[2:], smoothing_mm2=30.0, previous=first[-1])
    np.testing.assert_allclose(np.vstack([first, second]), whole, atol=1e-12)
    # Already at the pose: no lag.
    held = rig.solve_displacements(disp[:1], smoothing_mm2=30.0, previous=w)
    np.testing.assert_allclose(held[0], w, atol=1e-3)  # the ridge alone moves it
    with pytest.raises(ValueError, match="smoothing_mm2 must be >= 0, got -1.0"):
        rig.solve_displacements(disp, smoothing_mm2=-1.0)
