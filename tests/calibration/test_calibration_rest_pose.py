"""The rest pose: rigid registration of the rest frames, and its placement by the head markers."""

from __future__ import annotations

import warnings

import hypothesis.strategies as st
import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.calibration.recording_labels import LabelMatch
from facestream.calibration.recording_report import LoadReport
from facestream.calibration.recordings import Recording, estimate_rest_pose
from facestream.calibration.rest_pose import RestPoseWarning, _gauge_markers, _median_over_frames
from hypothesis import given, settings
from scipy.spatial.transform import Rotation

LAYOUT = default_layout()
HEADS = ("FH_R", "FH_C", "FH_L", "NBR")
HEAD_IDX = [LAYOUT.index_of_name(n) for n in HEADS]
RATE_HZ = 120.0
JAW = LAYOUT.rest_positions_mm[:, 1] < -55.0  # lips, jaw and chin
QUIET = 30  # 250 ms at 120 Hz


def _recording(
    name: str, positions_mm: np.ndarray, heads: tuple[str, ...], downweighted: tuple[str, ...] = ()
) -> Recording:
    n = positions_mm.shape[0]
    report = LoadReport(
        path=None,
        format="synthetic",
        file_labels=tuple(LAYOUT.names),
        source_rate_hz=RATE_HZ,
        rate_hz=RATE_HZ,
        source_frames=n,
        n_frames=n,
        units="mm",
        unit_scale_to_mm=1.0,
        match=LabelMatch(
            matched=tuple((m, m) for m in LAYOUT.names),
            how=tuple("exact" for _ in LAYOUT.names),
            missing=(),
            unmatched=(),
        ),
        head_markers=heads,
        head_downweighted=downweighted,
    )
    return Recording(
        name=name,
        path=None,
        rate_hz=RATE_HZ,
        positions_mm=positions_mm,
        layout=LAYOUT,
        dropped_frames=0,
        report=report,
    )


def _session(
    seed: int, heads: tuple[str, ...], n_files: int = 30, onset_files: int = 0
) -> tuple[list[Recording], list[Recording]]:
    """Files whose quiet openings carry one pose error each (the smoothed pose's), as loaded.

    Each file: QUIET frames of the rest face moved by that file's small rigid
    error (0.05 deg, 0.05 mm: the error a 2 Hz pose filter leaves over an
    opening) plus 0.1 mm noise, then 300 speech frames (a random
    deformation of the face below the forehead, the head markers still)
    with independent per-frame pose errors of the same size, which average
    out over the session. Returns the files as loaded and the same files in
    the true head frame (the same noise, no pose error). In the first
    ``onset_files`` files the talker starts speaking inside the opening: its
    last 10 frames open the jaw (1-3 mm at the chin); the true files stay
    at rest.
    """
    rng = np.random.default_rng(seed)
    rest = LAYOUT.rest_positions_mm.astype(np.float64)
    centre = rest[HEAD_IDX].mean(axis=0)
    moving = np.ones(LAYOUT.n_markers, dtype=bool)
    moving[HEAD_IDX] = False

    def posed(frames: np.ndarray, n_poses: int) -> np.ndarray:
        rot = Rotation.from_rotvec(rng.normal(0.0, np.deg2rad(0.05), (n_poses, 3))).as_matrix()
        shift = rng.normal(0.0, 0.05, (n_poses, 3))
        rot = np.broadcast_to(rot, (frames.shape[0], 3, 3)) if n_poses == 1 else rot
        shift = np.broadcast_to(shift, (frames.shape[0], 3)) if n_poses == 1 else shift
        out: np.ndarray = np.einsum("nij,nmj->nmi", rot, frames - centre) + centre + shift[:, None]
        return out

    recs, truths = [], []
    for i in range(n_files):
        true = np.repeat(rest[None], QUIET + 300, axis=0)
        true[QUIET:, moving] += rng.normal(0.0, 2.0, (300, int(moving.sum()), 3))
        true += rng.normal(0.0, 0.1, true.shape)
        seen = true.copy()
        if i < onset_files:
            seen[QUIET - 10 : QUIET, JAW] += np.linspace(0.3, 1.0, 10)[:, None, None] * [
                0.0,
                -3.0,
                -1.0,
            ]
        frames = np.concatenate([posed(seen[:QUIET], 1), posed(seen[QUIET:], 300)])
        recs.append(_recording(f"s{i:02d}", frames, heads))
        truths.append(_recording(f"s{i:02d}", true, heads))
    return recs, truths


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_registered_rest_is_nearer_the_true_rest_than_the_plain_median(seed: int) -> None:
    recs, truths = _session(seed, HEADS)
    # Each estimator against itself on the true head coordinates (the same
    # noise): the plain median keeps the openings' mean pose error (about
    # 0.05 mm / sqrt(30) per axis, more at the chin for the rotation), the
    # registered one only its placement's error.
    plain = _rms(
        estimate_rest_pose(recs, register=False), estimate_rest_pose(truths, register=False)
    )
    registered = _rms(estimate_rest_pose(recs), estimate_rest_pose(truths))
    assert registered < 0.3 * plain, (registered, plain)
    assert registered < 0.005


def test_recordings_not_head_aligned_keep_the_plain_median() -> None:
    recs, _ = _session(0, heads=())
    opening = np.concatenate([r.positions_mm[:QUIET] for r in recs])
    np.testing.assert_array_equal(estimate_rest_pose(recs), np.nanmedian(opening, axis=0))


def test_register_false_is_the_plain_median() -> None:
    recs, _ = _session(0, HEADS)
    opening = np.concatenate([r.positions_mm[:QUIET] for r in recs])
    np.testing.assert_array_equal(
        estimate_rest_pose(recs, register=False), np.nanmedian(opening, axis=0)
    )


def test_the_placement_uses_the_head_markers_every_file_was_aligned_on_and_none_downweighted() -> (
    None
):
    recs, _ = _session(0, HEADS, n_files=3)
    recs[1] = _recording(
        "s01", recs[1].positions_mm, HEADS[:3] + ("TMP_R",), downweighted=("FH_L",)
    )
    assert _gauge_markers(recs) == sorted(LAYOUT.index_of_name(n) for n in ("FH_R", "FH_C"))
    # Under three markers to place it by: the plain median, and a warning.
    opening = np.concatenate([r.positions_mm[:QUIET] for r in recs])
    with pytest.warns(RestPoseWarning, match="fewer than 3 head markers"):
        got = estimate_rest_pose(recs)
    np.testing.assert_array_equal(got, np.nanmedian(opening, axis=0))


def test_missing_samples_and_frames_with_too_few_markers_are_left_out() -> None:
    recs, truths = _session(1, HEADS)
    clean = estimate_rest_pose(recs)
    for r in recs[::3]:
        r.positions_mm[0:20, 7] = np.nan  # one marker gone for a while
        r.positions_mm[5, 2:] = np.nan  # a frame with two markers left
    out = estimate_rest_pose(recs)
    assert np.isfinite(out).all()
    assert _rms(out, estimate_rest_pose(truths)) < 0.01
    assert _rms(out, clean) < 0.005


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 1300),
    st.integers(1, 4),
    st.floats(0.0, 1.0),
    st.integers(0, 2**32 - 1),
)
def test_the_median_over_frames_is_numpys_nanmedian(
    n_frames: int, n_markers: int, missing: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 50.0, (n_frames, n_markers, 3)).round(rng.integers(0, 3))
    x[rng.random(x.shape) < missing] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        expected = np.nanmedian(x, axis=0)
    np.testing.assert_array_equal(_median_over_frames(x), expected)


def test_clean_openings_lose_no_frame() -> None:
    recs, _ = _session(2, HEADS)
    notes: list[str] = []
    estimate_rest_pose(recs, notes=notes)
    assert notes == [
        "rest pose: median of 900 rest frames registered on all markers, placed by "
        "FH_R, FH_C, FH_L, NBR"
    ]


@pytest.mark.parametrize("seed", [0, 1])
def test_frames_that_are_not_at_rest_are_left_out_and_named(seed: int) -> None:
    # The jaw opens in the last 10 frames of 12 openings: fitted rigidly on
    # all markers, those frames would tilt the whole face.
    recs, truths = _session(seed, HEADS, onset_files=12)
    notes: list[str] = []
    got = estimate_rest_pose(recs, notes=notes)
    (line,) = notes
    assert "frames left out, not at rest" in line and "in 12 files: s00, s01," in line, line
    want = estimate_rest_pose(truths, register=False)
    assert _rms(got, want) < 0.02
    assert _rms(got, want) < 0.6 * _rms(estimate_rest_pose(recs, register=False), want)
    with pytest.warns(RestPoseWarning, match="frames left out"):
        estimate_rest_pose(recs)


def test_a_fallback_is_said() -> None:
    recs, _ = _session(0, HEADS, n_files=3)
    recs[1] = _recording("s01", recs[1].positions_mm, HEADS, downweighted=("FH_L", "NBR"))
    with pytest.warns(RestPoseWarning, match="plain median .*fewer than 3 head markers"):
        estimate_rest_pose(recs)
    notes: list[str] = []
    estimate_rest_pose(recs, register=False, notes=notes)
    assert notes == ["rest pose: plain median of 90 rest frames (registration off)"]
