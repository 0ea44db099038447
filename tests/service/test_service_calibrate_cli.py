"""End-to-end tests of ``facestream calibrate``, ``compare`` and ``regions``.

Small synthetic sessions (6 sentences each, ``facestream.calibration.synth``) loaded
through ``facestream.calibration.recordings`` keep this fast.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import load_model
from facestream.service.cli import main


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    from facestream.calibration.synth import write_sessions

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
               "--exhaustive-max-nodes", "3000", "--bootstrap", "0"])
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


# ------------------------------------------------------------------ loader options, head motion


HEADS = ("FH_R", "FH_C", "FH_L", "NBR")


@pytest.fixture(scope="module")
def moving_head(tmp_path_factory) -> Path:
    """Four sentences in lab coordinates with rigid head motion."""
    from facestream.calibration.synth import write_sessions

    out = tmp_path_factory.mktemp("synth_head")
    write_sessions(out, sessions=("a",), n_sentences=4, head_motion=True)
    return out / "a"


def _calibrate(folder: Path, tmp_path: Path, *extra: str) -> dict:
    report = tmp_path / "r.json"
    rc = main(["calibrate", str(folder), "--train", "1-3", "--heldout", "4", "--mesh", "none",
               "--out", str(tmp_path / "m.npz"), "--json", str(report), "--quiet", "--force",
               *extra])
    assert rc == 0
    return json.loads(report.read_text())


def test_default_head_markers_remove_head_motion(moving_head: Path, tmp_path: Path) -> None:
    default = _calibrate(moving_head, tmp_path)
    loader = default["provenance"]["loader"]
    assert loader["head_alignment"] == "auto" and loader["head_aligned_files"] == 4
    assert not set(default["selected_names"]) & set(HEADS)
    explicit = _calibrate(moving_head, tmp_path, "--head-markers", ",".join(HEADS))
    assert explicit["provenance"]["loader"]["head_alignment"] == "always"
    assert explicit["selected_ids"] == default["selected_ids"]
    off = _calibrate(moving_head, tmp_path, "--head-markers", "none")
    assert off["provenance"]["loader"]["head_aligned_files"] == 0
    # Unaligned, rigid motion dominates A: a far larger residual than the aligned fit.
    assert off["residual_fro_mm"] > 1.2 * default["residual_fro_mm"]
    assert load_model(tmp_path / "m.npz").head_marker_ids == ()


def test_head_coordinate_data_is_not_realigned(sessions: Path, tmp_path: Path) -> None:
    rep = _calibrate(sessions / "a", tmp_path, "--k", "4")
    assert rep["provenance"]["loader"]["head_aligned_files"] == 0
    lay = default_layout()
    # The model still names the head markers, for the server to align live lab data.
    assert load_model(tmp_path / "m.npz").head_marker_ids == tuple(
        lay.ids[lay.index_of_name(n)] for n in HEADS)


def test_calibrate_rejects_an_empty_train_range(sessions: Path, tmp_path: Path, capsys) -> None:
    rc = main(["calibrate", str(sessions / "a"), "--train", "", "--mesh", "none",
               "--out", str(tmp_path / "m.npz"), "--quiet"])
    assert rc == 1
    assert "--train is empty" in capsys.readouterr().err
    assert not (tmp_path / "m.npz").exists()


def test_no_resample_refuses_another_rate(tmp_path: Path, capsys) -> None:
    from facestream.calibration.c3d_io import write_c3d

    lay = default_layout()
    rng = np.random.default_rng(0)
    for i in range(2):
        pos = lay.rest_positions_mm[None] + rng.normal(0, 1, size=(100, lay.n_markers, 3))
        write_c3d(tmp_path / f"s{i + 1}.c3d", lay.names, pos, 100.0)
    args = ["calibrate", str(tmp_path), "--k", "3", "--train", "1", "--heldout", "2",
            "--mesh", "none", "--out", str(tmp_path / "m.npz"), "--quiet"]
    assert main([*args, "--no-resample"]) == 1
    err = capsys.readouterr().err
    assert "100 Hz" in err and "120 Hz" in err
    assert main(args) == 0


def test_label_map_and_rest_frames_reach_calibrate(sessions: Path, tmp_path: Path,
                                                   capsys) -> None:
    from facestream.calibration.c3d_io import read_marker_file, write_c3d

    lay = default_layout()
    folder = tmp_path / "renamed"
    folder.mkdir()
    for i in (1, 2, 3):
        raw = read_marker_file(sessions / "a" / f"s{i:02d}.c3d")
        labels = [f"V{j:02d}" for j in range(len(raw.labels))]
        write_c3d(folder / f"s{i}.c3d", labels, raw.positions, raw.rate_hz)
    lm = tmp_path / "map.csv"
    lm.write_text("label,name\n" + "".join(f"V{j:02d},{n}\n" for j, n in enumerate(raw.labels)))
    args = ["calibrate", str(folder), "--k", "4", "--train", "1-2", "--heldout", "3",
            "--mesh", "none", "--out", str(tmp_path / "m.npz"), "--quiet", "--force"]
    assert main(args) == 1
    assert "no label" in capsys.readouterr().err
    rep_path = tmp_path / "r.json"
    assert main([*args, "--label-map", str(lm), "--json", str(rep_path)]) == 0
    ref = _calibrate(sessions / "a", tmp_path, "--k", "4", "--train", "1-2", "--heldout", "3")
    assert json.loads(rep_path.read_text())["selected_ids"] == ref["selected_ids"]
    assert main([*args, "--label-map", str(lm), "--rest-frames", "5:2"]) == 1
    assert "--rest-frames" in capsys.readouterr().err
    assert main([*args, "--label-map", str(lm), "--rest-frames", "0:10",
                 "--json", str(rep_path)]) == 0
    assert "frames 0:10" in json.loads(rep_path.read_text())["provenance"]["rest_pose"]
    assert lay.n_markers == 57


def test_every_loading_command_has_the_same_loader_options() -> None:
    from facestream.service.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    common = {"--layout", "--label-map", "--max-gap-ms", "--no-resample"}
    for name in ("calibrate", "compare", "stream-log", "render"):
        opts = {s for a in sub.choices[name]._actions for s in a.option_strings}
        assert common <= opts, name
    for name in ("calibrate", "compare", "render"):
        opts = {s for a in sub.choices[name]._actions for s in a.option_strings}
        assert "--head-markers" in opts, name
    for name in ("calibrate", "compare"):
        opts = {s for a in sub.choices[name]._actions for s in a.option_strings}
        assert "--rest-frames" in opts, name


def test_compare_reports_heldout_error_time_and_regret(sessions: Path, tmp_path: Path,
                                                      capsys) -> None:
    js = tmp_path / "c.json"
    rc = main(["compare", str(sessions / "a"), str(sessions / "b"), "--k", "3",
               "--methods", "cpqr,fssr,gks", "--train", "1-4", "--heldout", "5-6",
               "--json", str(js), "--quiet", "--bootstrap", "0"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads(js.read_text())
    assert rep["sessions"]["a"]["heldout_sentences"] == [5, 6]
    best_b = min(e["b"]["residual_fro_mm"] for e in rep["methods"].values())
    for e in rep["methods"].values():
        for ses in ("a", "b"):
            assert e[ses]["heldout_rms_mm"] > 0 and e[ses]["time_s"] >= 0
        st = e["stability"]
        assert st["best_residual_b_mm"] == pytest.approx(best_b)
        # transfer_regret * best = residual of a's selection on b = same-method ratio * own.
        assert st["transfer_regret"] * best_b == pytest.approx(
            st["transfer_regret_same_method"] * e["b"]["residual_fro_mm"])
    table = capsys.readouterr().out
    assert "heldout" in table and "same-meth" in table
    a_cpqr = rep["methods"]["cpqr"]["a"]["heldout_rms_mm"]
    assert f"{a_cpqr:.3f}" in table


def test_regions_map_and_3d_names_differ_only_in_suffix(sessions: Path, tmp_path: Path) -> None:
    model = tmp_path / "m.npz"
    assert main(["calibrate", str(sessions / "a"), "--k", "3", "--out", str(model),
                 "--mesh", "none", "--quiet"]) == 0
    out_dir = tmp_path / "regions"
    assert main(["regions", str(model), "--out", str(out_dir)]) == 0
    m = load_model(model)
    lay = m.layout
    for order, idx in enumerate(m.selected_indices, start=1):
        assert (out_dir / f"region_{order:02d}_{lay.ids[idx]:02d}_{lay.names[idx]}_map.png"
                ).is_file()
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]


def test_regions_3d_views_are_renamed_beside_the_maps(sessions: Path, tmp_path: Path,
                                                     monkeypatch) -> None:
    import facestream.renderer.region_view as region_view

    def fake_views(model, out_dir, **_):  # what the renderer writes: region_<order>_<name>.png
        paths = []
        for j, idx in enumerate(model.selected_indices):
            p = Path(out_dir) / f"region_{j + 1:02d}_{model.layout.names[idx]}.png"
            p.write_bytes(b"\x89PNG\r\n\x1a\n")
            paths.append(p)
        return paths

    monkeypatch.setattr(region_view, "render_region_views", fake_views)
    model = tmp_path / "m.npz"
    assert main(["calibrate", str(sessions / "a"), "--k", "3", "--out", str(model),
                 "--mesh", "default", "--quiet"]) == 0
    out_dir = tmp_path / "regions"
    assert main(["regions", str(model), "--out", str(out_dir)]) == 0
    m = load_model(model)
    lay = m.layout
    for order, idx in enumerate(m.selected_indices, start=1):
        stem = f"region_{order:02d}_{lay.ids[idx]:02d}_{lay.names[idx]}"
        assert (out_dir / f"{stem}_map.png").is_file()
        assert (out_dir / f"{stem}_3d.png").is_file()
    assert sorted(p.name for p in out_dir.iterdir() if p.name.startswith(".")) == []


def test_gap_rule_reports_its_ratio_and_a_weak_gap(sessions: Path, tmp_path: Path,
                                                   capsys) -> None:
    rc = main(["calibrate", str(sessions / "a"), "--k-rule", "gap", "--max-k", "8",
               "--mesh", "none", "--out", str(tmp_path / "m.npz"), "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    k = load_model(tmp_path / "m.npz").k
    assert 2 <= k <= 8
    assert f"at k={k}" in out and "no clear gap" in out
