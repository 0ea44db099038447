"""``facestream rig fit``: a synthesized range-of-motion take gives back the rig that made it."""

from __future__ import annotations

import re

import numpy as np
import pytest
from facestream.calibration.c3d_io import write_c3d
from facestream.calibration.rig import ARKIT_NAMES, UNSEEN_NAMES, Rig
from facestream.calibration.rig_default import default_rig
from facestream.service.cli import main

RATE_HZ = 120.0
NOISE_MM = 0.2
HOLD = 24  # frames a pose is held
GAP = 20  # frames between poses, back at neutral
LEAD = 60  # neutral frames at the start of a take (the rest pose is its first 250 ms)


def _take(rig: Rig, poses: list[tuple[str, dict[str, float]]], rng: np.random.Generator):
    """Positions (T, n, 3) mm and the [[pose]] spans (name, start_s, stop_s, shapes)."""
    n_frames = LEAD + len(poses) * (HOLD + GAP)
    weights = np.zeros((n_frames, len(rig.names)))
    spans = []
    for i, (name, shapes) in enumerate(poses):
        start = LEAD + i * (HOLD + GAP)
        for shape, w in shapes.items():
            weights[start : start + HOLD, rig.names.index(shape)] = w
        spans.append((name, start / RATE_HZ, (start + HOLD) / RATE_HZ, shapes))
    pos = rig.rest_positions_mm + rig.displacements(weights)
    pos += rng.normal(0.0, NOISE_MM, pos.shape)
    return pos, spans


def _toml(spans, take: str | None) -> str:
    out = []
    for name, start_s, stop_s, shapes in spans:
        table = ", ".join(f"{k} = {v!r}" for k, v in shapes.items())
        out.append("[[pose]]")
        out.append(f'name = "{name}"')
        if take is not None:
            out.append(f'take = "{take}"')
        out.append(f"start_s = {start_s!r}\nstop_s = {stop_s!r}\nshapes = {{ {table} }}\n")
    return "\n".join(out)


def test_rom_takes_recover_the_rig_that_made_them(tmp_path, capsys) -> None:
    truth = default_rig()
    seen = [n for n in ARKIT_NAMES if n not in UNSEEN_NAMES]
    rng = np.random.default_rng(3)
    half = len(seen) // 2
    pos1, spans1 = _take(truth, [(n, {n: 1.0}) for n in seen[:half]], rng)
    pos2, spans2 = _take(truth, [(n, {n: 1.0}) for n in seen[half:]]
                         + [("smile, half", {"mouthSmileLeft": 0.5, "mouthSmileRight": 0.5})],
                         rng)
    # A marker lost for 125 ms inside the jawOpen pose, longer than --max-gap-ms 100 fills.
    jaw = next(s for s in spans1 + spans2 if s[0] == "jawOpen")
    jaw_take = pos1 if jaw in spans1 else pos2
    lost = int(round(jaw[1] * RATE_HZ)) + 2
    jaw_take[lost : lost + 15, truth.marker_names.index("LIP_LC")] = np.nan
    write_c3d(tmp_path / "rom1.c3d", truth.marker_names, pos1, RATE_HZ)
    write_c3d(tmp_path / "rom2.c3d", truth.marker_names, pos2, RATE_HZ)
    poses = tmp_path / "poses.toml"
    poses.write_text(_toml(spans1, "rom1.c3d") + "\n" + _toml(spans2, "rom2.c3d"))

    out = tmp_path / "rig.npz"
    rc = main(["rig", "fit", str(tmp_path / "rom1.c3d"), str(tmp_path / "rom2.c3d"),
               "--poses", str(poses), "--out", str(out), "--head-markers", "none",
               "--max-gap-ms", "100"])
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    fitted = Rig.load(out)
    assert fitted.names == ARKIT_NAMES and fitted.marker_names == truth.marker_names
    err = fitted.displacements_mm - truth.displacements_mm
    assert float(np.sqrt(np.mean(err**2))) < 0.1  # mm
    assert not fitted.displacements_mm[[ARKIT_NAMES.index(n) for n in UNSEEN_NAMES]].any()
    # One residual line per pose, each the noise alone (0.2 mm).
    residuals = dict(re.findall(r"^  (\S.*?)\s+(\d+\.\d{3})  \(rom\d\.c3d ", text, re.M))
    assert set(residuals) == {s[0] for s in spans1 + spans2}
    assert all(0.15 < float(r) < 0.25 for r in residuals.values()), text
    assert "(marker gaps)" in text


def test_one_take_needs_no_take_field_and_bad_poses_are_named(tmp_path, capsys) -> None:
    truth = default_rig()
    pos, spans = _take(truth, [("jaw", {"jawOpen": 1.0}), ("puff", {"cheekPuff": 1.0})],
                       np.random.default_rng(4))
    take = tmp_path / "rom.c3d"
    write_c3d(take, truth.marker_names, pos, RATE_HZ)
    poses = tmp_path / "poses.toml"
    argv = ["rig", "fit", str(take), "--poses", str(poses), "--out", str(tmp_path / "r.npz")]

    poses.write_text(_toml(spans, None))
    assert main(argv) == 0, capsys.readouterr().err
    fitted = Rig.load(tmp_path / "r.npz")
    jaw = ARKIT_NAMES.index("jawOpen")
    assert np.sqrt(np.mean((fitted.displacements_mm[jaw] - truth.displacements_mm[jaw]) ** 2)) < 0.1
    capsys.readouterr()

    cases = [
        (_toml(spans, "other.c3d"), r"pose 'jaw': take 'other.c3d' is not among rom\.c3d"),
        (_toml([("jaw", 1.0, 99.0, {"jawOpen": 1.0})], None),
         r"pose 'jaw': ends at 99 s, after the end of .*rom\.c3d"),
        (_toml([("jaw", 0.6, 0.8, {"jawOpn": 1.0})], None), r"unknown shape 'jawOpn'"),
        (_toml([("jaw", 0.6, 0.8, {"jawOpen": 1.5})], None), r"weights must be in \(0, 1\]"),
        (_toml([("a", 0.6, 0.9, {"jawOpen": 1.0}), ("b", 0.8, 1.0, {"cheekPuff": 1.0})], None),
         "overlaps another pose"),
        ('[[pose]]\nname = "x"\nstart_s = "one"\n', r"pose 'x': 'start_s' must be a number"),
        ("[[pose]\n", "not a readable TOML file"),
        ("title = 1\n", r"no \[\[pose\]\] tables"),
    ]
    for text, message in cases:
        poses.write_text(text)
        # --force: r.npz of the good fit above exists; the poses must be what is refused.
        assert main([*argv, "--force"]) == 1, text
        err = capsys.readouterr().err
        assert err.startswith("facestream rig: error: ") and str(poses) in err, err
        assert re.search(message, err), err


@pytest.mark.parametrize("argv_tail", [["--regularization", "0"], []])
def test_usage_errors_are_exit_2(tmp_path, argv_tail, capsys) -> None:
    base = ["rig", "fit", str(tmp_path / "rom.c3d"), "--poses", "p.toml"]
    if not argv_tail:
        assert main(["rig"]) == 2  # the subcommand is required
    else:
        assert main([*base, "--out", "r.npz", *argv_tail]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_takes_are_one_session_for_head_alignment(tmp_path, capsys) -> None:
    # One take moves its head in a lab frame, the other is in head
    # coordinates: with the default head markers (auto) both are aligned,
    # so the rig never mixes the two frames (before, the second was left as
    # it was and the rest pose fell back to the plain median).
    from scipy.spatial.transform import Rotation

    truth = default_rig()
    seen = [n for n in ARKIT_NAMES if n not in UNSEEN_NAMES]
    rng = np.random.default_rng(5)
    pos1, spans1 = _take(truth, [(n, {n: 1.0}) for n in seen[:6]], rng)
    pos2, spans2 = _take(truth, [(n, {n: 1.0}) for n in seen[6:12]], rng)
    t = np.arange(pos1.shape[0]) / RATE_HZ
    rot = Rotation.from_rotvec(np.outer(np.sin(2 * np.pi * 0.3 * t), [0.0, 0.05, 0.02]))
    centre = pos1[0].mean(axis=0)
    pos1 = np.einsum("tij,tmj->tmi", rot.as_matrix(), pos1 - centre) + centre
    pos1 += np.outer(3.0 * np.sin(2 * np.pi * 0.2 * t), [1.0, 0.0, 0.0])[:, None]
    write_c3d(tmp_path / "rom1.c3d", truth.marker_names, pos1, RATE_HZ)
    write_c3d(tmp_path / "rom2.c3d", truth.marker_names, pos2, RATE_HZ)
    poses = tmp_path / "poses.toml"
    poses.write_text(_toml(spans1, "rom1.c3d") + "\n" + _toml(spans2, "rom2.c3d"))
    rc = main(["rig", "fit", str(tmp_path / "rom1.c3d"), str(tmp_path / "rom2.c3d"),
               "--poses", str(poses), "--out", str(tmp_path / "rig.npz")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "head alignment: 2 of 2 takes aligned" in out, out
    assert "rest pose: median of" in out and "registered on all markers" in out, out
