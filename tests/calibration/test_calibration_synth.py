"""The synthetic talker: determinism, physics, files, and the realism targets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from facestream.calibration.layout import default_layout
from facestream.calibration.recordings import estimate_rest_pose, load_recording, load_session
from facestream.calibration.synth import (
    HEAD_FIXED_NAMES,
    SOURCE_NAMES,
    generate_session,
    make_talker,
    write_sessions,
)

UPPER_LIP = ("LIP_UL", "LIP_UC", "LIP_UR", "UL_RO", "SUBN", "UL_LO")  # 35-37 and 28-30
LOWER_LIP = ("LIP_LR", "LIP_LCN", "LIP_LL")  # 39-41


@pytest.fixture(scope="module")
def talker():  # type: ignore[no-untyped-def]
    return make_talker(seed=0)


def _idx(t, names):  # type: ignore[no-untyped-def]
    return [t.layout.index_of_name(n) for n in names]


def test_talker_has_10_to_14_named_sources(talker) -> None:  # type: ignore[no-untyped-def]
    assert 10 <= len(talker.sources) <= 14
    assert talker.source_names == SOURCE_NAMES
    assert {
        "jaw",
        "lip_protrusion",
        "upper_lip_raise",
        "lower_lip_depress",
        "blink_left",
        "blink_right",
        "brow_left",
        "brow_right",
    } <= set(SOURCE_NAMES)


def test_same_seed_gives_identical_arrays_and_other_seeds_differ(talker) -> None:  # type: ignore[no-untyped-def]
    a1 = generate_session(talker, "a", n_sentences=3)
    a2 = generate_session(make_talker(seed=0), "a", n_sentences=3)
    for s1, s2 in zip(a1.sentences, a2.sentences, strict=True):
        np.testing.assert_array_equal(s1.positions_mm, s2.positions_mm)
        np.testing.assert_array_equal(s1.activations, s2.activations)
    other = generate_session(make_talker(seed=1), "a", n_sentences=3)
    assert not np.array_equal(
        other.sentences[0].positions_mm[:10], a1.sentences[0].positions_mm[:10]
    )
    assert not np.allclose(make_talker(seed=1).rest_positions_mm, talker.rest_positions_mm)


def test_sessions_share_anatomy_but_not_time_courses(talker) -> None:  # type: ignore[no-untyped-def]
    a = generate_session(talker, "a", n_sentences=2)
    b = generate_session(talker, "b", n_sentences=2)
    assert a.session_seed != b.session_seed
    assert a.sentences[0].positions_mm.shape != b.sentences[
        0
    ].positions_mm.shape or not np.allclose(
        a.sentences[0].positions_mm, b.sentences[0].positions_mm
    )
    # Same talker: identical rest pose and fields.
    assert a.talker is b.talker


def test_lower_lip_source_moves_no_upper_lip_marker_and_vice_versa(talker) -> None:  # type: ignore[no-untyped-def]
    up, lo = _idx(talker, UPPER_LIP), _idx(talker, LOWER_LIP)
    below = list(np.flatnonzero(talker.lower_mask & ~talker.upper_mask))
    n_src = len(talker.sources)
    for name, quiet, moving in (
        ("lower_lip_depress", up, lo),
        ("upper_lip_raise", lo, up),
        ("mentalis", up, below),
        ("jaw", up, lo),
    ):
        s = talker.source(name)
        assert np.all(s.weights[quiet] == 0), name
        act = np.zeros((5, n_src))
        act[:, SOURCE_NAMES.index(name)] = np.linspace(0, 10 if name == "jaw" else 1, 5)
        disp = talker.displacements_mm(act)
        assert np.all(disp[:, quiet] == 0), f"{name} leaks across the lip line"
        assert np.abs(disp[-1, moving]).max() > 0.5, f"{name} does not move its own side"


def test_jaw_is_a_rotation_about_the_condyle_axis(talker) -> None:  # type: ignore[no-untyped-def]
    n_src = len(talker.sources)
    act = np.zeros((2, n_src))
    act[:, 0] = [6.0, 12.0]
    disp = talker.displacements_mm(act)
    chin = talker.layout.index_of_name("CHIN_C")
    assert disp[0, chin, 1] < -5  # opens downward
    # Not linear: doubling the angle does not double the displacement.
    assert np.abs(disp[1, chin] - 2 * disp[0, chin]).max() > 0.1
    # Distance to the condyle axis is preserved for a fully jaw-borne marker.
    w = talker.source("jaw").weights
    m = int(np.argmax(w))
    p0 = talker.rest_positions_mm[m]
    r0 = np.hypot(p0[1] + 20, p0[2] - 20)
    p1 = p0 + disp[1, m]
    assert np.hypot(p1[1] + 20, p1[2] - 20) == pytest.approx(r0, rel=1e-9)
    assert disp[1, m, 0] == 0


def test_head_fixed_markers_do_not_move_and_noise_is_small(talker) -> None:  # type: ignore[no-untyped-def]
    ses = generate_session(talker, "a", n_sentences=4)
    head = _idx(talker, HEAD_FIXED_NAMES)
    for s in ses.sentences:
        disp = talker.displacements_mm(s.activations)
        assert np.all(disp[:, head] == 0)
        noise = s.positions_mm - talker.rest_positions_mm - disp
        assert 0.1 <= float(np.std(noise)) <= 0.2


def test_sentence_timing_and_blinks(talker) -> None:  # type: ignore[no-untyped-def]
    ses = generate_session(talker, "a", n_sentences=50)
    speech_s = sum(s.speech_s for s in ses.sentences)
    n_blinks = 0
    for s in ses.sentences:
        assert 1.5 <= s.speech_s <= 3.5
        assert 0.3 <= s.rest_s <= 0.5
        rest_n = int(round(s.rest_s * 120))
        assert np.all(s.activations[:rest_n] == 0), "the opening rest must be still"
        rate = s.info["syllable_rate_hz"]
        assert 4.0 <= rate <= 6.0  # type: ignore[operator]
        n_blinks += len(s.info["blinks"])  # type: ignore[arg-type]
    per_eye_per_min = n_blinks / 2 / (speech_s / 60)
    assert 6 <= per_eye_per_min <= 24
    lid = ses.sentences[0].activations[:, SOURCE_NAMES.index("blink_left")]
    assert lid.max() <= 1.0


def test_blinks_are_independent_per_eye(talker) -> None:  # type: ignore[no-untyped-def]
    ses = generate_session(talker, "b", n_sentences=20)
    left = [
        (s.name, b["onset_s"])
        for s in ses.sentences
        for b in s.info["blinks"]
        if b["eye"] == "left"
    ]  # type: ignore[attr-defined]
    right = [
        (s.name, b["onset_s"])
        for s in ses.sentences
        for b in s.info["blinks"]
        if b["eye"] == "right"
    ]  # type: ignore[attr-defined]
    assert left and right and set(left) != set(right)


def _realism(session_folder: Path, layout):  # type: ignore[no-untyped-def]
    recs = load_session(session_folder, layout)[:30]
    rest = estimate_rest_pose(recs)
    d = np.concatenate([r.positions_mm - rest for r in recs])
    a = np.transpose(d, (2, 0, 1)).reshape(-1, d.shape[1])
    _, piv = scipy.linalg.qr(a, pivoting=True, mode="r")
    sel = piv[:10]
    sigma10 = float(np.linalg.svd(a[:, sel], compute_uv=False)[-1])
    coef, *_ = np.linalg.lstsq(a[:, sel], a, rcond=None)
    residual = float(np.linalg.norm(a - a[:, sel] @ coef))
    ll = layout.index_of_name("LIP_LCN")
    peak = float(np.max(np.linalg.norm(d[:, ll], axis=1)))
    rms = np.sqrt(np.mean(np.sum(d**2, axis=2), axis=0))
    lip_over_chin = float(rms[ll] / rms[layout.index_of_name("CHIN_C")])
    return sigma10, residual, peak, lip_over_chin, [layout.ids[i] for i in sel]


@pytest.mark.slow
def test_realism_targets_hold_for_both_sessions(tmp_path: Path) -> None:
    write_sessions(tmp_path, seed=0, n_sentences=30)
    lay = default_layout()
    ids = {}
    for name in ("a", "b"):
        sigma10, residual, peak, lip_over_chin, ids[name] = _realism(tmp_path / name, lay)
        assert 50 <= sigma10 <= 150, f"session {name}: sigma_10 {sigma10:.1f}"
        assert 300 <= residual <= 900, f"session {name}: residual {residual:.1f}"
        assert 10 <= peak <= 20, f"session {name}: peak lower-lip displacement {peak:.1f}"
        assert lip_over_chin > 1.0, f"session {name}: lower-lip/chin rms {lip_over_chin:.2f}"
    assert len(set(ids["a"]) & set(ids["b"])) >= 6


def test_write_sessions_layout_and_manifest(tmp_path: Path) -> None:
    out = write_sessions(tmp_path, seed=3, sessions=("a", "b"), n_sentences=3)
    for name in ("a", "b"):
        files = sorted(p.name for p in (tmp_path / name).iterdir())
        assert files == ["manifest.json", "s01.c3d", "s02.c3d", "s03.c3d"]
        assert out[name][-1].name == "manifest.json"
        man = json.loads((tmp_path / name / "manifest.json").read_text())
        assert man["seed"] == 3 and man["session"] == name
        assert man["generator_version"]
        assert len(man["sentence_durations_s"]) == 3
        assert [s["name"] for s in man["sources"]] == list(SOURCE_NAMES)
        assert man["head_fixed_markers"] == list(HEAD_FIXED_NAMES)
        assert man["lip_line"]["shared"] == ["LIP_LC", "LIP_RC"]
        assert man["coordinates"] == "head"
    rec = load_recording(tmp_path / "a" / "s01.c3d", default_layout(), resample=False)
    assert rec.rate_hz == 120.0
    assert rec.report.units == "mm"
    assert rec.report.match.how == ("exact",) * 57
    assert rec.n_frames == round(
        json.loads((tmp_path / "a" / "manifest.json").read_text())["sentence_durations_s"][0] * 120
    )


def test_written_files_are_deterministic(tmp_path: Path) -> None:
    write_sessions(tmp_path / "x", seed=5, sessions=("a",), n_sentences=2)
    write_sessions(tmp_path / "y", seed=5, sessions=("a",), n_sentences=2)
    for f in ("s01.c3d", "s02.c3d", "manifest.json"):
        assert (tmp_path / "x" / "a" / f).read_bytes() == (tmp_path / "y" / "a" / f).read_bytes()


def test_head_motion_is_undone_by_alignment_on_head_markers(tmp_path: Path) -> None:
    write_sessions(tmp_path / "plain", seed=0, sessions=("a",), n_sentences=1)
    write_sessions(tmp_path / "moving", seed=0, sessions=("a",), n_sentences=1, head_motion=True)
    lay = default_layout()
    man = json.loads((tmp_path / "moving" / "a" / "manifest.json").read_text())
    assert man["coordinates"] == "lab"
    plain = load_recording(tmp_path / "plain" / "a" / "s01.c3d", lay)
    raw = load_recording(tmp_path / "moving" / "a" / "s01.c3d", lay)
    moved = load_recording(
        tmp_path / "moving" / "a" / "s01.c3d", lay, head_marker_names=man["head_fixed_markers"]
    )
    assert np.abs(raw.positions_mm - plain.positions_mm).max() > 100  # lab coordinates
    # Displacements from each file's own rest agree after alignment.
    d_plain = plain.positions_mm - estimate_rest_pose(plain)
    d_moved = moved.positions_mm - estimate_rest_pose(moved)
    err = d_moved - d_plain
    assert float(np.sqrt(np.mean(err**2))) < 0.3
    assert np.abs(err).max() < 2.0
    assert moved.report.head_alignment_rms_mm < 1.5


def test_occlusions_make_gaps_that_loading_fills_or_drops(tmp_path: Path) -> None:
    write_sessions(tmp_path, seed=0, sessions=("a",), n_sentences=12, occlusions=True)
    man = json.loads((tmp_path / "a" / "manifest.json").read_text())
    gaps = [g for s in man["sentences"] for g in s["occlusions"]]
    assert any(g["n_frames"] <= 12 for g in gaps) and any(g["n_frames"] > 12 for g in gaps)
    recs = load_session(tmp_path / "a", default_layout(), max_gap_ms=100.0)
    for s, r in zip(man["sentences"], recs, strict=True):
        long_frames = set()
        for g in s["occlusions"]:
            if g["n_frames"] > 12:
                long_frames |= set(range(g["start_frame"], g["start_frame"] + g["n_frames"]))
        assert r.dropped_frames == len(long_frames)


@pytest.mark.parametrize("session", ["a", "b"])
def test_lower_lip_moves_more_than_the_chin(talker, session: str) -> None:  # type: ignore[no-untyped-def]
    # The lower lip rides the jaw and adds its own depression, elevation and
    # protrusion, while the soft tissue over the chin attenuates the jaw's
    # rotation: in speech the lower lip's displacement exceeds the chin's.
    ses = generate_session(talker, session, n_sentences=6)
    lip, chin = _idx(talker, ("LIP_LCN", "CHIN_C"))
    d = np.concatenate([s.positions_mm - talker.rest_positions_mm for s in ses.sentences])
    norm = np.linalg.norm(d, axis=2)
    rms = np.sqrt(np.mean(norm**2, axis=0))
    assert rms[lip] > 1.15 * rms[chin], f"lower lip {rms[lip]:.2f} mm, chin {rms[chin]:.2f} mm"
    # Jaw opening at the chin skin stays within conversational range.
    assert 5.0 <= float(norm[:, chin].max()) <= 15.0
