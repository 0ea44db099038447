"""The conventions every ``facestream`` command follows (service/commands/_conventions.py).

Plain-text help with a help string for every option, ``--version``, exit
codes (0 success, 1 bad input with one line on stderr naming the file, 2
usage errors) and progress bars that stay quiet when stderr is not a
terminal. Every case runs the CLI in-process through ``cli.main``.
"""

from __future__ import annotations

import argparse
import io
import json
from collections.abc import Callable, Iterator
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.model_file import save_model
from facestream.service.cli import build_parser, main
from facestream.service.commands._conventions import plain_text, progress_bar
from service_helpers import build_model

MARKUP = ("``", ":class:", ":func:", ":mod:", ":meth:")


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    # argparse has no public way to list a parser's actions; _actions is the usual reach-in.
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


COMMANDS = sorted(_subparsers(build_parser()))


# ------------------------------------------------------------------ help and version


def test_version_is_the_installed_distributions(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"facestream {version('facestream')}\n"


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_help_is_plain_text(command: str | None, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--help"] if command is None else [command, "--help"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: facestream")
    for mark in MARKUP:
        assert mark not in out, f"{mark!r} in 'facestream {command or ''} --help'"


def _walk(parser: argparse.ArgumentParser, name: str) -> Iterator[tuple[str, argparse.Action]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _walk(sub, f"{name} {sub_name}")
        yield name, action


def test_every_option_has_a_help_text() -> None:
    missing = [
        f"{name}: {'/'.join(action.option_strings) or action.dest}"
        for name, action in _walk(build_parser(), "facestream")
        if not (action.help or "").strip()
    ]
    assert missing == []


def test_plain_text_strips_restructured_text() -> None:
    doc = ("Loads ``x.c3d`` via :func:`~facestream.calibration.recordings.load_session` and "
           ":class:`facestream.calibration.layout.Layout`, *not* **all**.\n\nExample::\n")
    assert plain_text(doc) == (
        "Loads x.c3d via load_session and facestream.calibration.layout.Layout, not all.\n\n"
        "Example:\n"
    )
    assert plain_text("    * a bullet, a * b") == "    * a bullet, a * b"


# ------------------------------------------------------------------ exit codes

MISSING = "no-such-input"


def _missing_input_argv(command: str, tmp: Path) -> list[str]:
    """Arguments that are well formed but name an input that does not exist.

    A KeyError here means a new command without its case: add one.
    """
    gone = str(tmp / MISSING)
    return {
        "synth": ["synth", "--layout", gone, "--out", str(tmp / "synth")],
        "inspect": ["inspect", gone],
        "clean": ["clean", gone, "--out", str(tmp / "clean")],
        "calibrate": ["calibrate", gone, "--out", str(tmp / "m.npz")],
        "compare": ["compare", gone, gone],
        "regions": ["regions", gone, "--out", str(tmp / "regions")],
        "stream-log": ["stream-log", "--model", gone, "--input", gone,
                       "--out", str(tmp / "o.log")],
        "serve": ["serve", "--model", gone, "--source", f"replay://{gone}"],
        "render": ["render", "--model", gone, "--input", gone, "--out", str(tmp / "o.mp4")],
        "export-gltf": ["export-gltf", "--model", gone, "--input", gone,
                        "--out", str(tmp / "o.glb")],
        "rig": ["rig", "fit", gone, "--poses", gone, "--out", str(tmp / "rig.npz")],
        "emulate": ["emulate", "qtm", "--session", gone],
        "discover": ["discover", "qtm", "--interface", gone],
    }[command]


def _one_error_line(err: str, command: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"facestream {command}: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("command", COMMANDS)
def test_a_missing_input_is_exit_1_with_one_line(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(_missing_input_argv(command, tmp_path)) == 1
    line = _one_error_line(capsys.readouterr().err, command)
    assert MISSING in line


@pytest.mark.parametrize("command", COMMANDS)
def test_an_unknown_option_is_exit_2(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*_missing_input_argv(command, tmp_path), "--no-such-option"]) == 2
    err = capsys.readouterr().err
    assert "unrecognized arguments: --no-such-option" in err and "Traceback" not in err


def test_no_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().err


# Bad content, not just a missing file: a model of another format version,
# a truncated C3D.


def _future_model(path: Path) -> Path:
    meta = {"format": "facestream-region-model", "format_version": 999}
    np.savez(path, metadata=np.array([json.dumps(meta)]))
    return path


def _corrupt_c3d(path: Path) -> Path:
    path.write_bytes(b"\x02\x50" + b"\x00" * 100)
    return path


BadCase = Callable[[Path], tuple[list[str], str]]


def _bad_model_case(command: str) -> BadCase:
    def argv(tmp: Path) -> tuple[list[str], str]:
        model = str(_future_model(tmp / "future.npz"))
        sentence = str(_corrupt_c3d(tmp / "s01.c3d"))
        return {
            "regions": ["regions", model, "--out", str(tmp / "r")],
            "stream-log": ["stream-log", "--model", model, "--input", sentence,
                           "--out", str(tmp / "o.log")],
            "render": ["render", "--model", model, "--input", sentence,
                       "--out", str(tmp / "o.mp4")],
        }[command], "future.npz"

    return argv


def _bad_c3d_case(command: str) -> BadCase:
    def argv(tmp: Path) -> tuple[list[str], str]:
        model = tmp / "model.npz"
        save_model(model, build_model())
        sentence = str(_corrupt_c3d(tmp / "s01.c3d"))
        return {
            "inspect": ["inspect", sentence],
            "calibrate": ["calibrate", sentence, "--out", str(tmp / "m.npz"), "--quiet"],
            "stream-log": ["stream-log", "--model", str(model), "--input", sentence,
                           "--out", str(tmp / "o.log")],
            "render": ["render", "--model", str(model), "--input", sentence,
                       "--out", str(tmp / "o.mp4"), "--quiet"],
        }[command], "s01.c3d"

    return argv


@pytest.mark.parametrize(
    ("command", "case"),
    [(c, _bad_model_case(c)) for c in ("regions", "stream-log", "render")]
    + [(c, _bad_c3d_case(c)) for c in ("inspect", "calibrate", "stream-log", "render")],
    ids=lambda v: v if isinstance(v, str) else "",
)
def test_a_bad_input_file_is_exit_1_with_one_line_naming_it(
    command: str, case: BadCase, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, name = case(tmp_path)
    capsys.readouterr()
    assert main(argv) == 1
    line = _one_error_line(capsys.readouterr().err, command)
    assert name in line


# ------------------------------------------------------------------ progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _run_bar(*, quiet: bool = False, min_total: int = 0) -> None:
    bar = progress_bar(100, "stage", quiet=quiet, min_total=min_total)
    for _ in range(100):
        bar.update(1)
    bar.set_postfix_str("done")
    bar.close()


def test_progress_is_silent_when_stderr_is_not_a_terminal(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    pipe = io.StringIO()
    monkeypatch.setattr("sys.stderr", pipe)
    _run_bar()
    assert pipe.getvalue() == ""


def test_progress_draws_on_a_terminal_unless_quiet(monkeypatch: pytest.MonkeyPatch) -> None:
    tty = _Terminal()
    monkeypatch.setattr("sys.stderr", tty)
    _run_bar()
    assert "stage" in tty.getvalue()
    quiet = _Terminal()
    monkeypatch.setattr("sys.stderr", quiet)
    _run_bar(quiet=True)
    _run_bar(min_total=1000)
    assert quiet.getvalue() == ""
