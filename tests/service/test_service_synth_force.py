"""facestream synth into a folder that already holds a session: refused, or replaced whole."""

from __future__ import annotations

from pathlib import Path

from facestream.service.cli import main


def _synth(out: Path, n: int, *extra: str) -> int:
    return main(["synth", "--out", str(out), "--sessions", "a", "--sentences", str(n), *extra])


def test_an_earlier_run_is_refused_then_replaced_with_no_stale_sentence(tmp_path, capsys):
    assert _synth(tmp_path, 3) == 0
    assert sorted(p.name for p in (tmp_path / "a").glob("*.c3d")) == ["s01.c3d", "s02.c3d",
                                                                      "s03.c3d"]
    capsys.readouterr()
    assert _synth(tmp_path, 2) == 1
    assert "already holds a synth run" in capsys.readouterr().err
    assert _synth(tmp_path, 2, "--force") == 0
    # s03 of the first run is gone: calibrate would have read a mixed corpus.
    assert sorted(p.name for p in (tmp_path / "a").glob("*.c3d")) == ["s01.c3d", "s02.c3d"]


def test_a_labs_own_marker_files_are_never_removed(tmp_path, capsys):
    session = tmp_path / "a"
    session.mkdir()
    own = session / "take01.c3d"
    own.write_bytes(b"a lab's recording")
    assert _synth(tmp_path, 2, "--force") == 1
    assert "no synth manifest names (take01.c3d)" in capsys.readouterr().err
    assert own.read_bytes() == b"a lab's recording"
