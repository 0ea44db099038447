"""End-to-end tests of ``facestream calibrate``, ``compare`` and ``regions``.

Small synthetic sessions (6 sentences each, ``calibration.synth``) loaded
through ``calibration.recordings`` keep this fast.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibration.layout import default_layout
from calibration.model_file import load_model
from service.cli import main


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    from calibration.synth import write_sessions

    out = tmp_path_factory.mktemp("synth")
    write_sessions(out, n_sentences=6)
    return out


def test_calibrate_writes_model_and_report(sessions: Path, tmp_path: Path, capsys) -> None:
    model, report = tmp_path / "model.npz", tmp_path / "report.json"
    rc = main(["calibrate", str(sessions / "a"), "--k", "10", "--out", str(model),
               "--json", str(report), "--train", "1-4", "--heldout", "5-6", "--mesh", "none",
               "--max-k", "12", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads(report.read_text())
    for key in ("selected_ids", "coefficients", "sigma_k", "residual_fro_mm", "relative_residual",
                "train_rms_mm", "heldout_rms_mm", "train_rms_per_marker_mm",
                "heldout_rms_per_marker_mm", "k_curve", "timing_s", "model_id"):
        assert key in rep, key
    c = np.array(rep["coefficients"])
    assert c.shape == (10, 57) and len(rep["selected_ids"]) == 10
    lay = default_layout()
    idx = [lay.index_of_id(i) for i in rep["selected_ids"]]
    assert np.array_equal(c[:, idx], np.eye(10))
    m = load_model(model, layout=lay)
    assert m.selected_ids == tuple(rep["selected_ids"]) and m.model_id == rep["model_id"]
    assert m.provenance["train_sentences"] == [1, 2, 3, 4]
    assert all(len(f["sha256"]) == 64 for f in m.provenance["train_files"])
    assert m.head_marker_ids == tuple(lay.ids[lay.index_of_name(n)]
                                      for n in ("FH_R", "FH_C", "FH_L", "NBR"))
    assert len(rep["k_curve"]) == 12
    out = capsys.readouterr().out
    assert "selected (order)" in out and m.model_id in out


def test_calibrate_then_regions_writes_pngs(sessions: Path, tmp_path: Path, capsys) -> None:
    model = tmp_path / "m.npz"
    assert main(["calibrate", str(sessions / "a"), "--k", "4", "--method", "fssr",
                 "--out", str(model), "--mesh", "none", "--quiet", "--max-k", "6"]) == 0
    out_dir = tmp_path / "regions"
    assert main(["regions", str(model), "--out", str(out_dir)]) == 0
    pngs = sorted(p.name for p in out_dir.glob("*.png"))
    assert "error_vs_k.png" in pngs
    assert len([p for p in pngs if p.startswith("region_")]) == 4
    assert (out_dir / pngs[0]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "no dense mesh" in capsys.readouterr().err


def test_compare_reports_every_method(sessions: Path, tmp_path: Path, capsys) -> None:
    js, plots = tmp_path / "compare.json", tmp_path / "plots"
    rc = main(["compare", str(sessions / "a"), str(sessions / "b"), "--k", "4",
               "--train", "1-4", "--json", str(js), "--plots", str(plots), "--quiet",
               "--exhaustive-max-nodes", "3000"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads(js.read_text())
    for m in ("cpqr", "fssr", "forward", "backward", "gks", "srrqr"):
        e = rep["methods"][m]
        for ses in ("a", "b"):
            assert len(e[ses]["selected_ids"]) == 4
            assert e[ses]["sigma_k"] > 0 and e[ses]["residual_fro_mm"] > 0
        assert 0 <= e["stability"]["overlap"] <= 4
        assert e["stability"]["transfer_regret"] > 0
    ex = rep["methods"]["exhaustive"]
    assert "skipped" in ex or ex["a"]["sigma_k"] >= rep["methods"]["cpqr"]["a"]["sigma_k"] - 1e-9
    table = capsys.readouterr().out
    assert "stability between sessions a and b" in table and "Kuncheva" in table
    assert (plots / "selection_cpqr.png").is_file()
    assert list(plots.glob("region_cpqr_a_*.png"))


def test_overlapping_ranges_give_a_clear_error(sessions: Path, tmp_path: Path, capsys) -> None:
    rc = main(["calibrate", str(sessions / "a"), "--train", "1-4", "--heldout", "4-6",
               "--out", str(tmp_path / "x.npz"), "--mesh", "none", "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "overlap at 4" in err and "Traceback" not in err


def test_k_above_marker_count_gives_a_clear_error(sessions: Path, tmp_path: Path, capsys) -> None:
    rc = main(["calibrate", str(sessions / "a"), "--k", "60", "--out", str(tmp_path / "x.npz"),
               "--mesh", "none", "--quiet"])
    assert rc == 1
    assert "larger than the 57 layout markers" in capsys.readouterr().err


def test_regions_on_a_bad_model_file(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"nope")
    assert main(["regions", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert "not a readable .npz" in capsys.readouterr().err
