"""The ``facestream`` console command.

Each subcommand lives in its own module under ``service/commands/`` and
exposes ``register(subparsers)``, which adds its parser and sets
``func=run`` (a callable taking the parsed namespace and returning an exit
code). This module assembles them and applies the conventions of
``service/commands/_conventions.py`` to all of them: exit code 2 for usage
errors (argparse's own), 1 with one line on stderr for bad input, 0 on
success.

Imports are deferred per subcommand. A command module imports numpy,
scipy and the calibration package at its top, which costs about 0.4 s, and
``facestream --help`` needs none of it. :data:`COMMANDS` therefore names
each command, its module and its one-line summary; :func:`main` imports
only the module of the command on the command line (the first argument
that is not an option: the top-level parser has no option that takes a
value), and ``--help`` without a command imports none of them. To add a
command, add one line to :data:`COMMANDS`; its summary must be the
``help=`` its ``register`` passes to ``add_parser`` (a test compares the
two listings).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

# (command name, module under facestream.service.commands, one-line summary),
# in the order shown in --help.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("synth", "synth", "generate the synthetic talker's sessions (C3D + manifest)"),
    (
        "inspect",
        "inspect",
        "print what marker files (rate, frames, gaps, units, layout match), replay logs "
        "(header, duration, frames, counter gaps, markers) and model files hold",
    ),
    (
        "clean",
        "clean",
        "write preprocessed sentence files (head coordinates, gaps filled) and clean_report.json",
    ),
    ("calibrate", "calibrate", "fit the independent-region model from training sentences"),
    ("compare", "compare", "run every selector on two sessions and compare (the paper's Table 1)"),
    (
        "regions",
        "regions",
        "write PNG maps of a model's independent regions and its error-vs-k curve",
    ),
    (
        "stream-log",
        "stream_log",
        "write a replay log of the selected markers from a C3D session or an XDF recording",
    ),
    (
        "serve",
        "serve",
        "stream markers from a device or a replay log; reconstruct; send OSC/LSL; record; render",
    ),
    (
        "render",
        "render",
        "render the dense face driven by the selected markers (MP4 or PNG frames)",
    ),
    (
        "export-gltf",
        "export_gltf",
        "export a recording as an animated glTF face (morph targets, .glb)",
    ),
    (
        "rig",
        "rig",
        "fit a performer's ARKit blendshape rig from a range-of-motion take",
    ),
    (
        "emulate",
        "emulate",
        "play a session as a mocap system (QTM, NatNet, v1 serial on a pty, v1 UDP)",
    ),
    ("discover", "discover", "list the QTM servers that answer UDP discovery"),
)

#: argparse's exit status for a usage error (``_conventions.EXIT_USAGE``; not
#: imported from there because that module loads the calibration package).
EXIT_USAGE = 2

DESCRIPTION = """\
facestream: real-time facial motion capture from a few markers.

Offline: fit an independent-kinematic-region model (Lucero & Munhall) from
training sentences and report it. Online: stream the selected markers from a
device or a replay log, reconstruct all markers and a dense face mesh per
frame, and forward them over OSC, LSL or to an offscreen renderer.
"""

EPILOG = """\
typical session:
  facestream synth --out data/synth
  facestream calibrate data/synth/a --k 10 --out model.npz --json report.json
  facestream stream-log --model model.npz --input data/synth/b --out replay_logs/b.log
  facestream serve --model model.npz --source replay://replay_logs/b.log --osc 127.0.0.1:9000

Run 'facestream COMMAND --help' for each command's options.
Exit codes: 0 success, 1 bad input (one line on stderr), 2 usage error.
"""


class _VersionAction(argparse.Action):
    """``--version``, resolved only when asked (importlib.metadata costs ~40 ms)."""

    def __init__(self, option_strings: Sequence[str], dest: str, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser: argparse.ArgumentParser, *args: Any, **kwargs: Any) -> None:
        import facestream

        print(f"facestream {facestream.__version__}")
        parser.exit()


def _command_module(module: str) -> Any:
    return importlib.import_module(f"facestream.service.commands.{module}")


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``facestream`` parser.

    Parameters
    ----------
    argv : sequence of str, optional
        The command line about to be parsed: only the command it names is
        imported and registered in full; every other command gets a stub
        with its summary (enough for ``--help`` and for argparse to accept
        or refuse the name). None (default): every command in full.
    """
    parser = argparse.ArgumentParser(
        prog="facestream",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--version", action=_VersionAction, help="print the installed version and exit"
    )
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", required=True, help="one of the commands below"
    )
    chosen = None if argv is None else next((a for a in argv if not a.startswith("-")), "")
    for name, module, summary in COMMANDS:
        if chosen is None or name == chosen:
            _command_module(module).register(sub)
        else:
            sub.add_parser(name, help=summary, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; return its exit code (0, 1 bad input, 2 usage, 130 Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (2), already printed
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    from facestream.service.commands._conventions import (
        EXIT_BAD_INPUT,
        USER_ERRORS,
        error_line,
    )

    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as exc:
        print(error_line(args.command, exc), file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
