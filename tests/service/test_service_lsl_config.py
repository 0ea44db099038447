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


def test_a_second_user_shares_the_file_until_both_release_it(private_tmp: Path) -> None:
    _note_a, path_a = use_local_lsl_config()
    note_b, path_b = use_local_lsl_config()
    assert path_b == path_a and note_b == f"local-only LSL config {path_a}"
    release_local_lsl_config(path_a)  # the first user goes: the second still needs the file
    assert os.environ["LSLAPICFG"] == path_a and _leftovers(private_tmp) == [Path(path_a).name]
    release_local_lsl_config(path_b)
    assert _leftovers(private_tmp) == [] and "LSLAPICFG" not in os.environ


def test_a_sink_closed_before_liblsl_was_used_leaves_the_file_to_the_other_sink(
    private_tmp: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # R2's race: sink A closes (its live stream ended before its rate was known),
    # then sink B makes its outlets, liblsl's first use in the process.
    pylsl = pytest.importorskip("pylsl")
    from facestream.service.lsl_output import LslSink

    seen: list[tuple[str | None, bool]] = []
    real_outlet = pylsl.StreamOutlet

    def outlet(info: object) -> object:
        named = os.environ.get("LSLAPICFG")
        seen.append((named, named is not None and os.path.exists(named)))
        return real_outlet(info)

    monkeypatch.setattr(pylsl, "StreamOutlet", outlet)
    a = LslSink(["M_x", "M_y", "M_z"], None, name="p4a", frame_info=False)
    b = LslSink(["M_x", "M_y", "M_z"], None, name="p4b", frame_info=False)
    path = a._config_path
    a.close()
    b.announce_rate(120.0, "the test")
    assert b.outlet is not None and seen == [(path, True)]
    assert b.config_note == f"local-only LSL config {path}"
    b.close()
    assert _leftovers(private_tmp) == [] and "LSLAPICFG" not in os.environ


def test_the_second_sinks_outlet_is_made_with_the_local_config(tmp_path: Path) -> None:
    # liblsl reads its config once per process: a fresh one, whose local config
    # moves the data ports (BasePort) so the outlet's port says which file was read.
    proc = _run(
        """
        import re
        import facestream.service.lsl_config as cfg
        ports = "[ports]\\n"
        cfg.LOCAL_LSL_CONFIG = cfg.LOCAL_LSL_CONFIG.replace(ports, ports + "BasePort = 23456\\n")
        try:
            from facestream.service.lsl_output import LslSink
            a = LslSink(["M_x", "M_y", "M_z"], None, name="p4a", frame_info=False)
        except ImportError as exc:
            raise SystemExit(f"unusable {exc}")
        b = LslSink(["M_x", "M_y", "M_z"], None, name="p4b", frame_info=False)
        a.close()
        b.announce_rate(120.0, "the test")
        xml = b.outlet.get_info().as_xml()
        print(re.search(r"<v4data_port>(\\d+)</v4data_port>", xml).group(1))
        b.close()
    """,
        tmp_path,
    )
    if "unusable" in proc.stderr:
        pytest.skip(f"pylsl/liblsl unusable: {proc.stderr}")
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout.strip()) >= 23456, proc.stderr  # liblsl's default is 16572
    assert _leftovers(tmp_path) == []
