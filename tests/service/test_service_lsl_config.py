"""The local-only LSL configuration file is removed on every exit a process can handle.

Each run of ``serve --lsl`` (and each test process that made an LSL sink)
used to leave a ``facestream-lsl-*.cfg`` in the temporary folder: a sink
that was never closed, one whose liblsl failed while it was made, a test
that called :func:`use_local_lsl_config` itself. Only a process killed by
a signal it does not handle (SIGKILL) still leaves its file: it runs no code.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest
from facestream.service.lsl_config import release_local_lsl_config, use_local_lsl_config

WAIT_S = 60


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob("facestream-lsl-*.cfg"))


def _run(code: str, tmp: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "LSLAPICFG"} | {"TMPDIR": str(tmp)}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        text=True,
        capture_output=True,
        timeout=WAIT_S,
    )


@pytest.fixture
def private_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``tempfile`` writes into ``tmp_path``; no ``LSLAPICFG`` set."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("LSLAPICFG", raising=False)
    return tmp_path


@pytest.mark.parametrize("end", ["", "raise SystemExit(3)", "raise RuntimeError('a bug')"])
def test_a_process_that_never_releases_the_file_removes_it_when_it_exits(
    tmp_path: Path, end: str
) -> None:
    proc = _run(
        f"""
        import os
        from facestream.service.lsl_config import use_local_lsl_config
        note, path = use_local_lsl_config()
        assert os.environ["LSLAPICFG"] == path and os.path.exists(path), path
        print(path, flush=True)
        {end}
    """,
        tmp_path,
    )
    path = proc.stdout.strip()
    assert path.startswith(str(tmp_path)), proc.stderr
    assert _leftovers(tmp_path) == []


def test_an_lsl_sink_that_is_never_closed_leaves_no_file(tmp_path: Path) -> None:
    # The discovery probe of test_service_faults does this: it makes a sink and exits.
    proc = _run(
        """
        try:
            from facestream.service.lsl_output import LslSink
            sink = LslSink(["M_x", "M_y", "M_z"], 120.0)
        except ImportError as exc:
            print("unusable", exc)
        else:
            print(sink.config_note)
    """,
        tmp_path,
    )
    if proc.stdout.startswith("unusable"):
        pytest.skip(f"pylsl/liblsl unusable: {proc.stdout}")
    assert proc.stdout.startswith("local-only LSL config"), proc.stderr
    assert _leftovers(tmp_path) == []


def test_a_sink_without_liblsl_removes_its_file_at_once(
    private_tmp: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from facestream.service.lsl_output import LslSink

    monkeypatch.setitem(sys.modules, "pylsl", None)  # import pylsl: ImportError
    with pytest.raises(ImportError, match="pylsl"):
        LslSink(["M_x", "M_y", "M_z"], 120.0)
    assert _leftovers(private_tmp) == []
    assert "LSLAPICFG" not in os.environ


def test_a_sink_whose_outlet_fails_removes_its_file_at_once(
    private_tmp: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pylsl = pytest.importorskip("pylsl")
    from facestream.service.lsl_output import LslSink

    def refuse(*_args: object, **_kwargs: object) -> None:
        raise RuntimeError("liblsl cannot make an outlet")

    monkeypatch.setattr(pylsl, "StreamOutlet", refuse)
    with pytest.raises(RuntimeError, match="cannot make an outlet"):
        LslSink(["M_x", "M_y", "M_z"], 120.0)
    assert _leftovers(private_tmp) == []
    assert "LSLAPICFG" not in os.environ


def test_release_removes_the_file_and_the_variable_once(private_tmp: Path) -> None:
    note, path = use_local_lsl_config()
    assert path is not None and os.environ["LSLAPICFG"] == path
    assert _leftovers(private_tmp) == [Path(path).name]
    release_local_lsl_config(path)
    release_local_lsl_config(path)  # a second release (and None) changes nothing
    release_local_lsl_config(None)
    assert _leftovers(private_tmp) == []
    assert "LSLAPICFG" not in os.environ


def test_an_operators_lslapicfg_is_kept_and_never_removed(
    private_tmp: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    lab = private_tmp / "lab_lsl_api.cfg"
    lab.write_text("[lab]\n")
    monkeypatch.setenv("LSLAPICFG", str(lab))
    note, path = use_local_lsl_config()
    assert path is None and note == f"LSLAPICFG={lab} (kept)"
    release_local_lsl_config(path)
    assert lab.exists() and os.environ["LSLAPICFG"] == str(lab)


def test_the_synthetic_sentence_of_the_tests_is_removed_when_the_process_exits(
    tmp_path: Path,
) -> None:
    helpers = Path(__file__).parent
    proc = _run(
        f"""
        import sys
        sys.path.insert(0, {str(helpers)!r})
        from service_helpers import synthetic_sentence_b
        path = synthetic_sentence_b()
        assert path.is_file() and path == synthetic_sentence_b(), path  # written once
        print(path)
    """,
        tmp_path,
    )
    assert proc.stdout.startswith(str(tmp_path)), proc.stderr
    assert list(tmp_path.glob("facestream-synth-*")) == []
