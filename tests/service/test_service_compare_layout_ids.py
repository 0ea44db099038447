"""``compare`` labels results with the ids of the layout in use; the paper's only for face57."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from facestream.calibration.layout import Layout, default_layout
from facestream.service.cli import main


def _shifted_layout() -> Layout:
    """face57's markers under other ids (and another name): a custom layout."""
    f = default_layout()
    return Layout(ids=tuple(i + 100 for i in f.ids), names=f.names, regions=f.regions,
                  rest_positions_mm=f.rest_positions_mm.copy(), name="shifted")


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    from facestream.calibration.synth import write_sessions

    out = tmp_path_factory.mktemp("synth_ids")
    write_sessions(out, n_sentences=6)
    return out


def _compare(sessions: Path, tmp_path: Path, capsys, *extra: str) -> tuple[dict, str]:
    js = tmp_path / "c.json"
    rc = main(["compare", str(sessions / "a"), str(sessions / "b"), "--k", "10",
               "--methods", "cpqr,fssr", "--train", "1-4", "--heldout", "5-6",
               "--bootstrap", "0", "--json", str(js), "--quiet", *extra])
    assert rc == 0, capsys.readouterr().err
    return json.loads(js.read_text()), capsys.readouterr().out


def test_face57_results_print_the_papers_ids_beside_them(sessions: Path, tmp_path: Path,
                                                         capsys) -> None:
    rep, out = _compare(sessions, tmp_path, capsys)
    assert rep["paper"]["cpqr"]["a"]["selected_ids"][0] == 40
    assert "  paper" in out and "(paper 8/10)" in out
    assert set(rep["methods"]["cpqr"]["a"]["selected_ids"]) <= set(default_layout().ids)


def test_a_custom_layout_gets_its_own_ids_and_no_paper_rows(sessions: Path, tmp_path: Path,
                                                            capsys) -> None:
    csv = tmp_path / "shifted.csv"
    lay = _shifted_layout()
    csv.write_text(lay.to_csv_text())
    rep, out = _compare(sessions, tmp_path, capsys, "--layout", str(csv))
    assert rep["paper"] is None and rep["layout"] == "shifted"
    assert "paper" not in out and "ids of layout shifted" in out
    for m in ("cpqr", "fssr"):
        for ses in ("a", "b"):
            e = rep["methods"][m][ses]
            assert all(i > 100 for i in e["selected_ids"])
            assert e["selected_ids"] == [lay.ids[i] for i in e["selected_indices"]]
    # The same data under face57 selects the same markers, 100 ids lower.
    rep57, _ = _compare(sessions, tmp_path, capsys)
    assert rep["methods"]["cpqr"]["a"]["selected_ids"] == [
        i + 100 for i in rep57["methods"]["cpqr"]["a"]["selected_ids"]]
