"""``facestream compare --bootstrap``: the spread of overlap, regret and sigma_k over sentences."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from facestream.service.cli import main


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    from facestream.calibration.synth import write_sessions

    out = tmp_path_factory.mktemp("synth_boot")
    write_sessions(out, n_sentences=8, recorded=True)
    return out


def _compare(sessions: Path, js: Path, capsys, *extra: str) -> tuple[int, str, str]:
    rc = main(["compare", str(sessions / "a"), str(sessions / "b"), "--k", "6",
               "--methods", "cpqr,srrqr,forward", "--train", "1-6", "--heldout", "7-8",
               "--json", str(js), "--quiet", *extra])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_compare_reports_each_figure_with_its_spread(sessions: Path, tmp_path: Path,
                                                     capsys) -> None:
    js = tmp_path / "c.json"
    rc, out, err = _compare(sessions, js, capsys, "--bootstrap", "30", "--bootstrap-seed", "4")
    assert rc == 0, err
    boot = json.loads(js.read_text())["bootstrap"]
    assert boot["n_resamples"] == 30 and boot["seed"] == 4 and boot["reference"] == "cpqr"
    assert set(boot["methods"]) == {"cpqr", "srrqr", "forward"}
    for m, figs in boot["methods"].items():
        for f in ("overlap", "transfer_regret", "sigma_k_a", "sigma_k_b"):
            s = figs[f]
            assert s["n"] == 30 and s["low"] <= s["median"] <= s["high"], (m, f)
            assert s["sd"] >= 0
        assert 0 <= figs["overlap"]["low"] <= figs["overlap"]["high"] <= 6
        # Sentences differ, so sigma_k moves between resamples.
        assert figs["sigma_k_a"]["sd"] > 0
        # Held-out 7-8: the model of each resample tested on resampled held-out sentences.
        for ses in ("a", "b"):
            ho = figs[f"heldout_rms_{ses}_mm"]
            assert 0 < ho["low"] <= ho["high"] < 5.0
    for m in ("srrqr", "forward"):
        for f in ("overlap", "transfer_regret", "sigma_k_a"):
            c = boot["contrasts"][m][f]
            assert c["within_noise"] == (c["low"] <= 0 <= c["high"])
    assert "bootstrap over sentences: 30 resamples" in out
    assert "differences to cpqr" in out and "held-out a (mm)" in out
    assert "heldout_rms_a_mm" in boot["contrasts"]["forward"]
    assert ("within the noise" in out) or ("OUTSIDE the noise" in out)
    # Seeded: the same seed gives the same figures; another seed others.
    js2 = tmp_path / "c2.json"
    assert _compare(sessions, js2, capsys, "--bootstrap", "30", "--bootstrap-seed", "4")[0] == 0
    assert json.loads(js2.read_text())["bootstrap"] == boot
    js3 = tmp_path / "c3.json"
    assert _compare(sessions, js3, capsys, "--bootstrap", "30", "--bootstrap-seed", "5")[0] == 0
    assert json.loads(js3.read_text())["bootstrap"] != boot


def test_bootstrap_methods_and_none(sessions: Path, tmp_path: Path, capsys) -> None:
    js = tmp_path / "c.json"
    rc, out, err = _compare(sessions, js, capsys, "--bootstrap", "0")
    assert rc == 0, err
    assert json.loads(js.read_text())["bootstrap"] is None
    assert "bootstrap over sentences" not in out
    rc, out, err = _compare(sessions, js, capsys, "--bootstrap", "5",
                            "--bootstrap-methods", "forward")
    assert rc == 0, err
    boot = json.loads(js.read_text())["bootstrap"]
    assert list(boot["methods"]) == ["forward"] and boot["contrasts"] == {}
    # Without held-out sentences there is no held-out figure.
    rc = main(["compare", str(sessions / "a"), str(sessions / "b"), "--k", "6",
               "--methods", "cpqr,forward", "--train", "1-6", "--heldout", "none",
               "--bootstrap", "5", "--json", str(js), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    boot = json.loads(js.read_text())["bootstrap"]
    assert "heldout_rms_a_mm" not in boot["methods"]["cpqr"]
    assert "held-out a" not in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (("--bootstrap", "1"), "at least 2 resamples"),
    (("--bootstrap", "-3"), "--bootstrap -3"),
    (("--bootstrap-methods", "optimal"), "optimal cannot be bootstrapped"),
    (("--bootstrap-methods", "fssr"), "fssr not in --methods"),
    (("--bootstrap-methods", "nope"), "unknown method(s) nope"),
    (("--bootstrap-level", "1.5"), "--bootstrap-level 1.5"),
])
def test_bad_bootstrap_options_are_named(sessions: Path, tmp_path: Path, capsys,
                                         extra: tuple[str, ...], message: str) -> None:
    rc, _, err = _compare(sessions, tmp_path / "c.json", capsys, *extra)
    assert rc != 0 and message in err


def test_the_table_says_within_outside_or_identical() -> None:
    import numpy as np
    from facestream.calibration.bootstrap import BOOTSTRAP_FIGURES, BootstrapComparison
    from facestream.service.commands.compare_bootstrap import format_bootstrap

    rng = np.random.default_rng(0)
    base = {f: rng.normal(5.0, 1.0, size=50) for f in BOOTSTRAP_FIGURES}
    draws = {
        "cpqr": base,
        "srrqr": {f: v.copy() for f, v in base.items()},  # the same selections every time
        "fssr": {f: v + 10.0 for f, v in base.items()},  # far outside the noise
        "gks": {f: v + rng.normal(0.0, 1.0, size=50) for f, v in base.items()},  # within it
    }
    boot = BootstrapComparison(draws, 50, 0, 0.95, 10).as_dict("cpqr")
    text = format_bootstrap(boot, {"methods": {}})
    lines = {ln.split()[0]: ln for ln in text.splitlines() if ln.startswith("  ")}
    assert "identical on every resample" in lines["srrqr"]
    assert lines["fssr"].count("OUTSIDE the noise") == 3
    assert "OUTSIDE" not in lines["gks"] and "within the noise" in lines["gks"]
