"""``facestream calibrate --stream`` against the in-memory calibrate on the same session."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import load_model
from facestream.service.cli import main


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from facestream.calibration.synth import write_sessions

    out = tmp_path_factory.mktemp("synth")
    # Generator 1: head coordinates and no gaps, so per-file and per-session loading agree.
    write_sessions(out, sessions=("a",), n_sentences=6)
    return out / "a"


def _calibrate(session: Path, out: Path, *extra: str) -> dict:
    rc = main(["calibrate", str(session), "--k", "8", "--train", "1-4", "--heldout", "5-6",
               "--mesh", "none", "--quiet", "--max-k", "10", "--out", str(out / "m.npz"),
               "--json", str(out / "r.json"), *extra])
    assert rc == 0
    return json.loads((out / "r.json").read_text())


def test_streamed_calibrate_is_the_in_memory_calibrate(session: Path, tmp_path: Path) -> None:
    (tmp_path / "mem").mkdir()
    (tmp_path / "st").mkdir()
    ref = _calibrate(session, tmp_path / "mem")
    got = _calibrate(session, tmp_path / "st", "--stream")
    assert got["selected_ids"] == ref["selected_ids"]
    np.testing.assert_allclose(got["coefficients"], ref["coefficients"], rtol=1e-7, atol=1e-9)
    assert got["heldout_rms_mm"] == pytest.approx(ref["heldout_rms_mm"], rel=1e-9)
    assert got["train_rms_mm"] == pytest.approx(ref["train_rms_mm"], rel=1e-9)
    assert [c["heldout_rms_mm"] for c in got["k_curve"]] == pytest.approx(
        [c["heldout_rms_mm"] for c in ref["k_curve"]], rel=1e-9)
    m = load_model(tmp_path / "st" / "m.npz", layout=default_layout())
    r = load_model(tmp_path / "mem" / "m.npz", layout=default_layout())
    np.testing.assert_array_equal(m.rest_positions_mm, r.rest_positions_mm)
    assert m.provenance["loader"]["streamed"] is True
    assert [f["sha256"] for f in m.provenance["train_files"]] == [
        f["sha256"] for f in r.provenance["train_files"]]
    assert m.provenance["heldout_sentences"] == [5, 6]


def test_streamed_calibrate_names_a_bad_file(session: Path, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "s99.c3d"
    bad.write_bytes(b"\x02P" + b"\x00" * 600)
    files = [str(p) for p in sorted(session.glob("*.c3d"))[:3]] + [str(bad)]
    rc = main(["calibrate", *files, "--k", "4", "--mesh", "none", "--quiet", "--stream",
               "--heldout", "none", "--out", str(tmp_path / "m.npz")])
    assert rc != 0
    assert "s99.c3d" in capsys.readouterr().err
