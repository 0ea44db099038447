"""The ``facestream`` console command.

Each subcommand lives in its own module under ``service/commands/`` and
exposes ``register(subparsers)``, which adds its parser and sets
``func=run`` (a callable taking the parsed namespace and returning an exit
code). This module assembles them and applies the conventions of
``service/commands/_conventions.py`` to all of them: exit code 2 for usage
errors (argparse's own), 1 with one line on stderr for bad input, 0 on
success.

Every command module is imported to build the parser (``--help`` lists
them all), so a command keeps its heavy imports (the server, the GL
renderer, scipy-backed modules) inside the functions that need them.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from facestream.service.commands import (
    calibrate,
    compare,
    emulate,
    regions,
    render,
    serve,
    stream_log,
    synth,
)
from facestream.service.commands import inspect as inspect_command
from facestream.service.commands._conventions import (
    EXIT_BAD_INPUT,
    EXIT_USAGE,
    USER_ERRORS,
    error_line,
)

import facestream

# Order is the order shown in --help.
COMMANDS = (
    synth, inspect_command, calibrate, compare, regions, stream_log, serve, render, emulate,
)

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facestream",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--version", action="version", version=f"facestream {facestream.__version__}",
        help="print the installed version and exit",
    )
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", required=True, help="one of the commands below"
    )
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; return its exit code (0, 1 bad input, 2 usage, 130 Ctrl-C)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (2), already printed
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as exc:
        print(error_line(args.command, exc), file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
