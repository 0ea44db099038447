"""``compare`` and ``calibrate`` with the certified selector and the selection constraints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.service.cli import main


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    from facestream.calibration.synth import write_sessions

    out = tmp_path_factory.mktemp("synth")
    write_sessions(out, n_sentences=5)
    return out


def _compare(sessions: Path, tmp_path: Path, *extra: str) -> dict:
    js = tmp_path / "c.json"
    rc = main(["compare", str(sessions / "a"), str(sessions / "b"), "--train", "1-4",
               "--heldout", "5", "--json", str(js), "--quiet", "--bootstrap", "0", *extra])
    assert rc == 0
    return json.loads(js.read_text())


def test_compare_reports_the_certified_optimum_and_ratios(sessions, tmp_path, capsys):
    rep = _compare(sessions, tmp_path, "--k", "4", "--methods", "cpqr,fssr,srrqr,optimal",
                   "--nbest", "3")
    for ses in ("a", "b"):
        o = rep["methods"]["optimal"][ses]
        assert o["certified"] is True and o["gap"] == 0.0
        assert o["residual_search"]["optimum_mm"] == pytest.approx(o["residual_fro_mm"])
        assert len(o["nbest"]) == 3
        values = [x["value_mm"] for x in o["nbest"]]
        assert values == sorted(values) and values[0] == pytest.approx(o["residual_fro_mm"])
        assert o["residual_ratio"] == pytest.approx(1.0)
        assert "certified" in o["sigma_search"] and o["sigma_search"]["bound_mm"] > 0
        for m in ("cpqr", "fssr", "srrqr"):
            e = rep["methods"][m][ses]
            assert e["residual_ratio"] >= 1.0 - 1e-9, m
            if o["sigma_search"]["certified"]:
                assert e["sigma_ratio"] <= 1.0 + 1e-9, m
    table = capsys.readouterr().out
    assert "res/opt" in table and "certified best subsets" in table
    assert "the 3 best subsets" in table


def test_compare_skips_an_exhaustive_search_it_knows_cannot_finish(sessions, tmp_path):
    rep = _compare(sessions, tmp_path, "--k", "10", "--methods", "cpqr,exhaustive",
                   "--exhaustive-max-nodes", "1000")
    skipped = rep["methods"]["exhaustive"]["skipped"]
    assert skipped.startswith("not run: an estimated") and "exceed the node budget 1000" in skipped
    assert "a" in rep["methods"]["cpqr"]


def test_compare_applies_the_constraints_to_every_method(sessions, tmp_path):
    lay = default_layout()
    rep = _compare(sessions, tmp_path, "--k", "5", "--budget-s", "20",
                   "--include", "LID_R", "--exclude", "40,36", "--quota", "left_eyelid=1",
                   "--quota", "mouth=0:1", "--min-spacing-mm", "12")
    mouth = {lay.ids[i] for i, reg in enumerate(lay.regions) if reg == "mouth"}
    for m, e in rep["methods"].items():
        if "skipped" in e:
            continue
        for ses in ("a", "b"):
            ids = e[ses]["selected_ids"]
            assert lay.ids[lay.index_of_name("LID_R")] in ids, m
            assert 40 not in ids and 36 not in ids, m
            assert lay.ids[lay.index_of_name("LID_L")] in ids, m  # the only left_eyelid marker
            assert len(mouth & set(ids)) <= 1, m
            pos = lay.rest_positions_mm[[lay.index_of_id(i) for i in ids]]
            d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
            # Spacing is checked on the session's rest pose, close to the layout's.
            assert d[~np.eye(5, dtype=bool)].min() > 8.0, m


def test_calibrate_optimal_writes_its_certificate(sessions, tmp_path, capsys):
    report = tmp_path / "r.json"
    rc = main(["calibrate", str(sessions / "a"), "--k", "4", "--method", "optimal",
               "--nbest", "2", "--out", str(tmp_path / "m.npz"), "--json", str(report),
               "--mesh", "none", "--quiet", "--train", "1-4", "--heldout", "5"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads(report.read_text())
    d = rep["selection_details"]
    assert d["certified"] is True and d["gap"] == 0.0 and len(d["nbest"]) == 2
    assert sorted(d["nbest"][0]["indices"]) == sorted(
        default_layout().index_of_id(i) for i in rep["selected_ids"])
    assert rep["provenance"]["method_params"]["objective"] == "residual"
    out = capsys.readouterr().out
    assert "certified optimal" in out and "the 2 best subsets" in out
    best_ids = " ".join(f"{i:>3}" for i in sorted(rep["selected_ids"]))
    assert best_ids in out


def test_calibrate_refuses_what_it_cannot_do(sessions, tmp_path, capsys):
    base = ["calibrate", str(sessions / "a"), "--out", str(tmp_path / "m.npz"), "--mesh", "none",
            "--quiet"]
    assert main([*base, "--method", "optimal", "--k-rule", "tolerance:1"]) == 1
    assert "needs the error-vs-k curve" in capsys.readouterr().err
    assert main([*base, "--quota", "eyebrows=1"]) == 1
    assert "no region 'eyebrows'" in capsys.readouterr().err
    assert main([*base, "--include", "NOSE_X"]) == 1
    assert "no marker 'NOSE_X'" in capsys.readouterr().err
    assert main([*base, "--cost", "13=2"]) == 1
    assert "--cost needs --max-cost" in capsys.readouterr().err
    assert main([*base, "--k", "3", "--include", "1,2,3,4"]) == 1
    assert "do not fit in k=3" in capsys.readouterr().err
