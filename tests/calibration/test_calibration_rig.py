"""The blendshape rig: recovery through the default rig, the file, the solve's contract,
antagonists kept apart, and the synthetic talker's own speech read back."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.rig import (
    ARKIT_ANTAGONISTS,
    ARKIT_NAMES,
    UNSEEN_NAMES,
    Rig,
    RigFileError,
)
from facestream.calibration.rig_default import JAW_OPEN_DEG, default_rig

# Shapes that pull the same markers in opposite directions: a face does not
# hold both, and their sum is not identifiable from markers.
_ANTAGONISTS = ARKIT_ANTAGONISTS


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
    assert back.antagonists == rig.antagonists == ARKIT_ANTAGONISTS
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["metadata"][0]))
    assert meta["format"] == "facestream-blendshape-rig" and meta["format_version"] == 1
    # A file written before the antagonists were kept in it reads with none.
    del meta["antagonists"]
    older = tmp_path / "older.npz"
    np.savez(older, **{**data, "metadata": np.array([json.dumps(meta)])})
    assert Rig.load(older).antagonists == ()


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


def test_antagonists_are_never_driven_together(rig: Rig) -> None:
    # Blink and wide together cancel on the lid and leave a brow raise: a motion
    # neither means, which the plain NNLS reproduces with both of them.
    w = np.zeros((1, 52))
    w[0, ARKIT_NAMES.index("eyeBlinkLeft")] = 0.5
    w[0, ARKIT_NAMES.index("eyeWideLeft")] = 0.8
    rng = np.random.default_rng(7)
    frames = rig.displacements(w) + rng.normal(0.0, 0.2, (50, rig.n_markers, 3))
    plain = dataclasses.replace(rig, antagonists=())
    pairs = [(ARKIT_NAMES.index(a), ARKIT_NAMES.index(b)) for a, b in ARKIT_ANTAGONISTS]
    blink, wide = ARKIT_NAMES.index("eyeBlinkLeft"), ARKIT_NAMES.index("eyeWideLeft")
    assert (plain.solve_displacements(frames)[:, [blink, wide]].min(axis=1) > 0.05).mean() > 0.8
    apart = rig.solve_displacements(frames)
    for a, b in pairs:
        assert not np.any((apart[:, a] > 0) & (apart[:, b] > 0)), (ARKIT_NAMES[a], ARKIT_NAMES[b])
    # Random faces: no pair both active, with or without smoothing.
    many = rig.displacements(rng.random((200, 52)) * (rng.random((200, 52)) < 0.3))
    for out in (rig.solve_displacements(many), rig.solve_displacements(many, smoothing_mm2=30.0)):
        for a, b in pairs:
            assert not np.any((out[:, a] > 0) & (out[:, b] > 0))
    with pytest.raises(RigFileError, match="antagonist pair .* must name two of the shapes"):
        dataclasses.replace(rig, antagonists=(("jawOpen", "jawShut"),))


def test_the_talkers_own_speech_reads_as_its_jaw_and_its_blinks(rig: Rig) -> None:
    """The talker the default rig is authored from, speaking: its true sources read back."""
    from facestream.calibration.synth import SOURCE_NAMES, generate_session, make_talker

    session = generate_session(make_talker(seed=0), "a", n_sentences=4)
    positions = np.concatenate([s.positions_mm for s in session.sentences])
    truth = np.concatenate([s.activations for s in session.sentences])
    opening = np.concatenate([s.positions_mm[: int(s.rest_s * 120)] for s in session.sentences])
    weights = rig.solve(positions, rest_mm=np.median(opening, axis=0))
    jaw = truth[:, SOURCE_NAMES.index("jaw")] / JAW_OPEN_DEG
    assert np.corrcoef(weights[:, ARKIT_NAMES.index("jawOpen")], jaw)[0, 1] > 0.95
    # The jaw's field is taken in the speech range (JAW_LINEAR_DEG): the turn reads
    # back to 0.005 (0.015 from the 20-degree chord) with little jawForward (0.04,
    # 0.16 from the chord) to bring the chin forward again.
    assert np.abs(weights[:, ARKIT_NAMES.index("jawOpen")] - jaw).mean() < 0.01
    assert weights[:, ARKIT_NAMES.index("jawForward")].mean() < 0.08
    # Each source and the shape authored from it (measured here: 0.90, 0.91 / 0.90,
    # 0.94 / 0.82, 0.96, 0.73, 0.74, 0.58 / 0.86).
    for source, shape, floor in (
        ("lip_protrusion", "mouthFunnel", 0.8),
        ("spread_left", "mouthStretchLeft", 0.8),
        ("spread_right", "mouthStretchRight", 0.8),
        ("cheek_left", "cheekSquintLeft", 0.7),
        ("cheek_right", "cheekSquintRight", 0.7),
        ("cheek_puff", "cheekPuff", 0.9),
        ("lower_lip_depress", "mouthLowerDownLeft", 0.6),
        ("mentalis", "mouthShrugLower", 0.6),
        ("brow_left", "browOuterUpLeft", 0.45),
        ("brow_right", "browOuterUpRight", 0.7),
    ):
        w, a = weights[:, ARKIT_NAMES.index(shape)], truth[:, SOURCE_NAMES.index(source)]
        assert np.corrcoef(w, a)[0, 1] > floor, (source, shape, np.corrcoef(w, a)[0, 1])
    for side in ("Left", "Right"):
        blink = truth[:, SOURCE_NAMES.index(f"blink_{side.lower()}")]
        assert (blink > 0.5).any()
        # 0.95 and 0.96 here; 0.25 and 0.21 with the antagonists driven together.
        assert np.corrcoef(weights[:, ARKIT_NAMES.index(f"eyeBlink{side}")], blink)[0, 1] > 0.9
        eyes = [ARKIT_NAMES.index(f"eye{k}{side}") for k in ("Blink", "Wide", "Squint")]
        # Between blinks the eye shapes stay low (p95 0.14 at most; 1.0 when driven together).
        assert np.percentile(weights[blink < 0.01][:, eyes], 95, axis=0).max() < 0.25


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
