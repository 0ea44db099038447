"""Loading recordings: round trips, vendor files, matching, resampling, gaps and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.c3d_io import MarkerFileError, read_c3d, read_trc, write_c3d, write_trc
from facestream.calibration.layout import Layout, default_layout, load_layout
from facestream.calibration.recordings import (
    RecordingError,
    estimate_rest_pose,
    inspect_file,
    load_label_map,
    load_recording,
    load_session,
    match_labels,
)
from facestream.service.cli import main as cli_main

VENDOR_DIR = Path(__file__).resolve().parents[2].parent / "shared/data/c3d"
DATA_DIR = Path(__file__).resolve().parents[1] / "data"
RATE = 120.0


def _vendor(name: str) -> Path:
    p = VENDOR_DIR / f"{name}.c3d"
    if not p.is_file():
        pytest.skip(f"vendor file {p} not found (../shared/data/c3d beside the repo)")
    return p


def _layout(names: list[str], name: str = "t") -> Layout:
    rest = np.arange(3 * len(names), dtype=float).reshape(-1, 3)
    return Layout(
        tuple(range(1, len(names) + 1)), tuple(names), ("r",) * len(names), rest, name=name
    )


def _trajectories(n_frames: int = 240, n_markers: int = 4, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None, None] / RATE
    base = rng.uniform(-200, 200, (1, n_markers, 3))
    return base + 5 * np.sin(2 * np.pi * 2.0 * t + rng.uniform(0, 6, (1, n_markers, 3)))


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("suffix", [".c3d", ".trc"])
def test_round_trip_equal_within_float32(tmp_path: Path, suffix: str) -> None:
    labels = ["A", "B", "C", "D"]
    pos = _trajectories()
    pos[10:15, 2] = np.nan
    path = tmp_path / f"x{suffix}"
    (write_c3d if suffix == ".c3d" else write_trc)(path, labels, pos, RATE)
    raw = read_c3d(path) if suffix == ".c3d" else read_trc(path)
    assert raw.labels == tuple(labels)
    assert raw.rate_hz == RATE
    assert raw.units == "mm"
    np.testing.assert_array_equal(np.isnan(raw.positions), np.isnan(pos))
    ok = ~np.isnan(pos)
    np.testing.assert_allclose(raw.positions[ok], pos[ok], rtol=2e-7, atol=1e-6)


def test_writes_are_atomic_and_leave_no_temp_files(tmp_path: Path) -> None:
    write_c3d(tmp_path / "a.c3d", ["A"], np.zeros((3, 1, 3)), RATE)
    write_trc(tmp_path / "a.trc", ["A"], np.zeros((3, 1, 3)), RATE)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.c3d", "a.trc"]
    with pytest.raises(ValueError, match="positions must be"):
        write_c3d(tmp_path / "b.c3d", ["A", "B"], np.zeros((3, 1, 3)), RATE)
    assert not (tmp_path / "b.c3d").exists()


# ------------------------------------------------------------------ matching, units


def test_vendor_prefix_and_case_matching(tmp_path: Path) -> None:
    path = tmp_path / "p.c3d"
    write_c3d(path, ["Subj:A", "b", "C", "junk"], _trajectories(), RATE)
    rec = load_recording(path, _layout(["A", "B", "C"]))
    assert rec.report.match.how == ("prefix", "case", "exact")
    assert rec.report.match.unmatched == ("junk",)
    np.testing.assert_allclose(rec.positions_mm[:, 1], read_c3d(path).positions[:, 1], atol=1e-4)


def test_label_map_csv_and_json(tmp_path: Path) -> None:
    (tmp_path / "m.csv").write_text("label,name\nSubj:X,A\nY,B\n")
    (tmp_path / "m.json").write_text(json.dumps({"Subj:X": "A", "Y": "B"}))
    assert (
        load_label_map(tmp_path / "m.csv")
        == load_label_map(tmp_path / "m.json")
        == {"Subj:X": "A", "Y": "B"}
    )
    m = match_labels(
        ["Subj:X", "Other:Y", "Z"], _layout(["A", "B", "Z"]), load_label_map(tmp_path / "m.csv")
    )
    assert m.matched == (("A", "Subj:X"), ("B", "Other:Y"), ("Z", "Z"))
    assert m.how == ("map", "map", "exact")


def test_label_map_errors(tmp_path: Path) -> None:
    (tmp_path / "dup.csv").write_text("X,A\nY,A\n")
    with pytest.raises(
        RecordingError, match=r"dup\.csv: several labels map to the same layout name\(s\): A"
    ):
        load_label_map(tmp_path / "dup.csv")
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(RecordingError, match=r"bad\.json: label map JSON must be an object"):
        load_label_map(tmp_path / "bad.json")
    with pytest.raises(
        RecordingError, match=r"f\.c3d: label map names marker\(s\) not in layout 't': NOPE"
    ):
        match_labels(["X"], _layout(["A"]), {"X": "NOPE"}, source="f.c3d")


def test_two_labels_for_one_marker_is_an_error() -> None:
    with pytest.raises(RecordingError, match=r"'S1:A', 'S2:A' all match layout marker 'A'"):
        match_labels(["S1:A", "S2:A"], _layout(["A"]), source="f")


@pytest.mark.parametrize(("units", "scale"), [("m", 1000.0), ("cm", 10.0), ("mm", 1.0)])
def test_units_are_converted_to_mm(tmp_path: Path, units: str, scale: float) -> None:
    pos = _trajectories() / scale
    write_trc(tmp_path / "u.trc", ["A", "B", "C", "D"], pos, RATE, units=units)
    rec = load_recording(tmp_path / "u.trc", _layout(["A", "B", "C", "D"]))
    assert rec.report.unit_scale_to_mm == scale
    np.testing.assert_allclose(rec.positions_mm, _trajectories(), atol=1e-3 * scale / 1000 + 1e-5)


def test_unknown_units_are_refused(tmp_path: Path) -> None:
    write_trc(tmp_path / "u.trc", ["A"], np.zeros((4, 1, 3)), RATE, units="furlong")
    with pytest.raises(RecordingError, match=r"u\.trc: unknown units 'furlong'"):
        load_recording(tmp_path / "u.trc", _layout(["A"]))


# ------------------------------------------------------------------ resampling


def test_resampling_a_smooth_signal_is_accurate_and_keeps_gaps(tmp_path: Path) -> None:
    rate = 100.0
    t = np.arange(300) / rate
    x = 10 * np.sin(2 * np.pi * 1.5 * t)
    pos = np.stack([np.stack([x, 2 * x, -x], axis=1)] * 2, axis=1)
    pos[100:120, 1] = np.nan
    write_c3d(tmp_path / "r.c3d", ["A", "B"], pos, rate)
    rec = load_recording(tmp_path / "r.c3d", _layout(["A", "B"]), max_gap_ms=0.0)
    assert rec.rate_hz == RATE and rec.report.resampled and rec.report.source_rate_hz == rate
    assert rec.n_frames == int(2.99 * RATE) + 1
    t_new = np.arange(rec.n_frames) / RATE
    np.testing.assert_allclose(
        rec.positions_mm[:, 0, 0], 10 * np.sin(2 * np.pi * 1.5 * t_new), atol=2e-3
    )
    gap_new = (t_new >= 0.99) & (t_new <= 1.2)
    assert np.isnan(rec.positions_mm[(t_new > 1.0) & (t_new < 1.2), 1]).all()
    assert np.isfinite(rec.positions_mm[~gap_new, 1]).all()
    assert rec.dropped_frames == int(np.isnan(rec.positions_mm[:, 1, 0]).sum())


def test_other_rate_refused_without_resampling(tmp_path: Path) -> None:
    write_c3d(tmp_path / "r.c3d", ["A"], np.zeros((10, 1, 3)), 100.0)
    with pytest.raises(
        RecordingError,
        match=r"r\.c3d: recorded at 100 Hz, the model rate is 120 Hz; pass resample=True",
    ):
        load_recording(tmp_path / "r.c3d", _layout(["A"]), resample=False)


# ------------------------------------------------------------------ gaps and rest pose


def test_short_gap_filled_long_gap_dropped_and_counted(tmp_path: Path) -> None:
    pos = _trajectories(n_frames=360)
    truth = pos.copy()
    pos[50:56, 0] = np.nan  # 50 ms: filled
    pos[200:260, 1] = np.nan  # 500 ms: kept, frames dropped
    pos[0:3, 2] = np.nan  # at the start: cannot interpolate, dropped
    write_c3d(tmp_path / "g.c3d", ["A", "B", "C", "D"], pos, RATE)
    rec = load_recording(tmp_path / "g.c3d", _layout(["A", "B", "C", "D"]), max_gap_ms=100.0)
    np.testing.assert_allclose(rec.positions_mm[50:56, 0], truth[50:56, 0], atol=0.05)
    assert np.isnan(rec.positions_mm[200:260, 1]).all()
    assert rec.dropped_frames == 60 + 3
    assert rec.report.filled_frames_per_marker == {"A": 6}
    assert rec.report.gaps_per_marker["B"] == (1, 60)
    assert int(rec.valid_frames.sum()) == 360 - 63


def test_rest_pose_from_range_or_quiet_opening(tmp_path: Path) -> None:
    pos = _trajectories(n_frames=200)
    pos[:40] = pos[0]  # still opening segment
    write_c3d(tmp_path / "q.c3d", ["A", "B", "C", "D"], pos, RATE)
    rec = load_recording(tmp_path / "q.c3d", _layout(["A", "B", "C", "D"]))
    np.testing.assert_allclose(estimate_rest_pose(rec), pos[0], atol=1e-4)
    np.testing.assert_allclose(
        estimate_rest_pose([rec], frame_range=(100, 101)), pos[100], atol=1e-4
    )
    with pytest.raises(RecordingError, match="past the end"):
        estimate_rest_pose(rec, frame_range=(500, 600))
    with pytest.raises(RecordingError, match="no recordings"):
        estimate_rest_pose([])


def test_load_session_sorts_naturally(tmp_path: Path) -> None:
    for i in (10, 2, 1):
        write_c3d(tmp_path / f"s{i}.c3d", ["A"], np.full((5, 1, 3), float(i)), RATE)
    (tmp_path / "manifest.json").write_text("{}")
    recs = load_session(tmp_path, _layout(["A"]))
    assert [r.name for r in recs] == ["s1", "s2", "s10"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match="no .c3d or .trc files"):
        load_session(tmp_path / "empty", _layout(["A"]))


# ------------------------------------------------------------------ bad input


def test_unknown_label_names_file_and_markers(tmp_path: Path) -> None:
    write_c3d(tmp_path / "u.c3d", ["A", "B", "XX"], _trajectories(n_markers=3), RATE)
    with pytest.raises(
        RecordingError,
        match=r"u\.c3d: 1 of 3 layout markers have no label in the file \(C\); "
        r"unmatched file labels: 'XX'",
    ):
        load_recording(tmp_path / "u.c3d", _layout(["A", "B", "C"]))


def test_all_nan_marker(tmp_path: Path) -> None:
    pos = _trajectories(n_markers=2)
    pos[:, 1] = np.nan
    write_c3d(tmp_path / "n.c3d", ["A", "B"], pos, RATE)
    with pytest.raises(
        RecordingError, match=r"n\.c3d: marker 'B' \(file label 'B'\) has no valid sample"
    ):
        load_recording(tmp_path / "n.c3d", _layout(["A", "B"]))


def test_zero_frames(tmp_path: Path) -> None:
    write_trc(tmp_path / "z.trc", ["A"], np.zeros((0, 1, 3)), RATE)
    with pytest.raises(RecordingError, match=r"z\.trc: the file holds zero frames"):
        load_recording(tmp_path / "z.trc", _layout(["A"]))


def test_not_a_marker_file(tmp_path: Path) -> None:
    (tmp_path / "x.c3d").write_bytes(b"hello" * 200)
    with pytest.raises(MarkerFileError, match=r"x\.c3d: not a C3D file"):
        load_recording(tmp_path / "x.c3d", _layout(["A"]))
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(RecordingError, match=r"x\.txt: unknown marker file type"):
        load_recording(tmp_path / "x.txt", _layout(["A"]))
    (tmp_path / "x.trc").write_text("hi\n")
    with pytest.raises(RecordingError, match=r"x\.trc: not a TRC file"):
        load_recording(tmp_path / "x.trc", _layout(["A"]))


def _corrupt_variants(good: bytes) -> dict[str, bytes]:
    param = (good[0] - 1) * 512
    variants = {
        f"cut{n}": good[:n] for n in (0, 100, 511, 600, 1100, len(good) // 3, len(good) - 700)
    }
    bad_offset = bytearray(good)
    bad_offset[param + 4 + 2 + good[param + 4] : param + 4 + 4 + good[param + 4]] = b"\xff\x7f"
    variants["param_offset"] = bytes(bad_offset)
    bad_name = bytearray(good)
    bad_name[param + 6 : param + 9] = b"\x00\x01\x02"
    variants["param_name"] = bytes(bad_name)
    bad_magic = bytearray(good)
    bad_magic[1] = 0x51
    variants["magic"] = bytes(bad_magic)
    bad_block = bytearray(good)
    bad_block[0] = 250
    variants["param_block"] = bytes(bad_block)
    return variants


def test_truncated_or_corrupt_c3d_raise_recording_error(tmp_path: Path) -> None:
    write_c3d(tmp_path / "good.c3d", [f"M{i}" for i in range(5)], _trajectories(n_markers=5), RATE)
    good = (tmp_path / "good.c3d").read_bytes()
    for key, data in _corrupt_variants(good).items():
        p = tmp_path / f"{key}.c3d"
        p.write_bytes(data)
        with pytest.raises(MarkerFileError, match=rf"{key}\.c3d: (not a C3D|truncated|corrupt)"):
            load_recording(p, _layout([f"M{i}" for i in range(5)]))


def test_corrupt_files_never_crash_the_interpreter(tmp_path: Path) -> None:
    """Run the loader on every corrupt variant in a child process: it must exit normally."""
    write_c3d(tmp_path / "good.c3d", ["A", "B"], _trajectories(n_markers=2), RATE)
    good = (tmp_path / "good.c3d").read_bytes()
    rng = np.random.default_rng(0)
    variants = _corrupt_variants(good)
    for i in range(6):  # random bytes sprayed over the parameter section
        b = bytearray(good)
        pos = rng.integers(512, 1536, size=20)
        b_arr = rng.integers(0, 256, size=20)
        for p_, v in zip(pos, b_arr, strict=True):
            b[int(p_)] = int(v)
        variants[f"spray{i}"] = bytes(b)
    for key, data in variants.items():
        (tmp_path / f"{key}.c3d").write_bytes(data)
    script = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from facestream.calibration.layout import Layout
        from facestream.calibration.recordings import RecordingError, load_recording
        import numpy as np
        lay = Layout((1, 2), ("A", "B"), ("r", "r"), np.zeros((2, 3)))
        for p in sorted(Path({str(tmp_path)!r}).glob("*.c3d")):
            try:
                load_recording(p, lay)
                print(p.name, "ok")
            except RecordingError as exc:
                print(p.name, "RecordingError")
    """)
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, f"loader crashed (rc {proc.returncode}): {proc.stderr[-2000:]}"
    lines = dict(line.split() for line in proc.stdout.splitlines())
    assert lines["good.c3d"] == "ok"
    for key in _corrupt_variants(good):
        assert lines[f"{key}.c3d"] == "RecordingError", key
    assert len(lines) == len(variants) + 1


# ------------------------------------------------------------------ real vendor files


def test_vicon_with_prefixed_labels_and_gaps() -> None:
    path = _vendor("Vicon")
    names = ["STER", "XIPH", "T1", "T10", "CLAV_SC"]
    rec = load_recording(path, _layout(names, "vicon5"))
    rep = rec.report
    assert len(rep.file_labels) == 51 and rep.source_rate_hz == 100.0 and rep.source_frames == 580
    assert rep.units == "mm" and rep.unit_scale_to_mm == 1.0
    assert rep.match.how == ("prefix",) * 5
    assert dict(rep.match.matched)["STER"] == "Daphnee:STER"
    assert rep.resampled and rec.rate_hz == 120.0 and rec.n_frames == 695
    assert sum(n for n, _ in rep.gaps_per_marker.values()) > 0  # the file has real gaps
    raw = read_c3d(path)
    j = raw.labels.index("Daphnee:T1")
    # Every 6th sample at 120 Hz falls on every 5th at 100 Hz: the spline passes through it.
    ok = np.isfinite(raw.positions[::5, j, 0])
    np.testing.assert_allclose(rec.positions_mm[::6, 2][ok], raw.positions[::5, j][ok], atol=1e-6)


def test_vicon_with_label_map_json() -> None:
    path = _vendor("Vicon")
    lay = _layout(["sternum", "xiphoid", "spine_t1", "spine_t10", "clavicle_sc"], "vicon_map")
    rec = load_recording(path, lay, label_map=DATA_DIR / "vicon_label_map.json")
    assert rec.report.match.how == ("map",) * 5
    assert dict(rec.report.match.matched)["clavicle_sc"] == "Daphnee:CLAV_SC"


def test_qualisys_with_label_map_csv_and_analog_channels() -> None:
    path = _vendor("Qualisys")
    lay = load_layout(DATA_DIR / "body5_layout.csv")
    rec = load_recording(path, lay, label_map=DATA_DIR / "qualisys_label_map.csv")
    rep = rec.report
    assert len(rep.file_labels) == 55 and rep.source_rate_hz == 200.0 and rep.source_frames == 340
    assert rep.units == "mm"
    assert rep.match.how == ("map",) * 5
    assert rec.n_frames == int(339 / 200 * 120) + 1
    assert rec.dropped_frames == 0
    assert read_c3d(path).analog_channels > 0


def test_optotrak_low_rate_all_nan_marker_and_short_header() -> None:
    path = _vendor("Optotrak")
    rec = load_recording(path, _layout(["marker_1", "marker_2", "marker_3"], "opto"))
    rep = rec.report
    assert len(rep.file_labels) == 54 and rep.source_rate_hz == 30.0 and rep.source_frames == 29
    assert rep.match.how == ("case",) * 3
    assert rec.n_frames == int(28 / 30 * 120) + 1
    assert any("announces 1149 frames" in w for w in rep.warnings)
    with pytest.raises(
        RecordingError,
        match=r"Optotrak\.c3d: marker 'Marker_52' \(file label 'Marker_52'\) has no valid sample",
    ):
        load_recording(path, _layout(["Marker_1", "Marker_52"], "opto"))


@pytest.mark.parametrize("name", ["Vicon", "Qualisys", "Optotrak"])
def test_vendor_file_against_face_layout_is_a_clear_unmatched_case(name: str) -> None:
    path = _vendor(name)
    lay = default_layout()
    _, rep = inspect_file(path, lay)
    assert rep.match.matched == ()
    text = rep.format_text(layout_name=lay.name, n_layout=lay.n_markers)
    assert "0 of 57 markers matched" in text and "--label-map" in text
    with pytest.raises(
        RecordingError, match=rf"{name}\.c3d: 57 of 57 layout markers have no label in the file"
    ):
        load_recording(path, lay)


# ------------------------------------------------------------------ the inspect command


def test_inspect_command_reports_and_exit_codes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _vendor("Qualisys")
    code = cli_main(
        [
            "inspect",
            str(path),
            "--layout",
            str(DATA_DIR / "body5_layout.csv"),
            "--label-map",
            str(DATA_DIR / "qualisys_label_map.csv"),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert "55 markers, 200 Hz, 340 frames" in out and "units 'mm'" in out
    assert "5 of 5 markers matched" in out and "by map 5" in out
    code = cli_main(["inspect", str(_vendor("Vicon"))])
    out = capsys.readouterr().out
    assert code == 0 and "0 of 57 markers matched" in out and "Daphnee:SCAP_CP: 4 gap(s)" in out
    (tmp_path / "bad.c3d").write_bytes(b"\x02\x50" + b"\x00" * 100)
    code = cli_main(["inspect", str(path), str(tmp_path / "bad.c3d"), "--brief"])
    out = capsys.readouterr().out
    assert code == 1 and "bad.c3d" in out and "error:" in out and "2 files, 1 unreadable" in out


def test_synth_command_then_inspect_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        cli_main(
            [
                "synth",
                "--out",
                str(tmp_path),
                "--seed",
                "1",
                "--sessions",
                "a",
                "--sentences",
                "2",
                "--occlusions",
            ]
        )
        == 0
    )
    assert "session a: 2 sentence files" in capsys.readouterr().out
    assert cli_main(["inspect", str(tmp_path / "a"), "--brief"]) == 0
    out = capsys.readouterr().out
    assert out.count("57/57 layout markers matched") == 2 and "120 Hz" in out


# ------------------------------------------------------------------ automatic head alignment


def _rotation_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_head_alignment_auto_aligns_only_files_that_need_it(tmp_path: Path) -> None:
    from facestream.calibration.recordings import HEAD_MOTION_THRESHOLD_MM, head_alignment_needed

    lay = default_layout()
    heads = ["FH_R", "FH_C", "FH_L", "NBR"]
    idx = [lay.index_of_name(h) for h in heads]
    rng = np.random.default_rng(0)
    t = np.arange(120) / 120.0
    still = lay.rest_positions_mm[None] + rng.normal(0, 0.15, size=(120, lay.n_markers, 3))
    # Known rigid motion: a 3-degree nod and a 400 mm lab offset.
    rot = np.stack([_rotation_x(3.0 * np.sin(2 * np.pi * s)) for s in t])
    moving = np.einsum("tij,tmj->tmi", rot, still) + np.array([0.0, 0.0, 400.0])
    write_c3d(tmp_path / "still.c3d", lay.names, still, 120.0)
    write_c3d(tmp_path / "moving.c3d", lay.names, moving, 120.0)

    need, why = head_alignment_needed(still[:, idx], lay.rest_positions_mm[idx])
    assert not need and why.startswith("not needed")
    need, why = head_alignment_needed(moving[:, idx], lay.rest_positions_mm[idx])
    assert need
    assert f"motion > {HEAD_MOTION_THRESHOLD_MM:g} mm" in why
    # A still head in another frame (lab offset only) needs alignment too.
    need, why = head_alignment_needed(still[:, idx] + 400.0, lay.rest_positions_mm[idx])
    assert need and "offset >" in why

    kw = {"head_marker_names": heads, "head_alignment": "auto"}
    r_still = load_recording(tmp_path / "still.c3d", lay, **kw)
    assert r_still.report.head_markers == ()
    assert "not needed" in r_still.report.head_alignment_note
    np.testing.assert_allclose(r_still.positions_mm, still, atol=1e-3)  # untouched
    r_moving = load_recording(tmp_path / "moving.c3d", lay, **kw)
    assert r_moving.report.head_markers == tuple(heads)
    # Aligned back to head coordinates: within noise of the still recording.
    err = np.sqrt(np.mean((r_moving.positions_mm - still) ** 2))
    assert err < 0.3
    assert "aligned" in r_moving.report.format_text()
    with pytest.raises(RecordingError, match="head_alignment must be"):
        load_recording(tmp_path / "still.c3d", lay, head_marker_names=heads,
                       head_alignment="sometimes")
