"""The ``facestream`` console command.

Each subcommand lives in its own module under ``service/commands/`` and
exposes ``register(subparsers)``, which adds its parser and sets
``func=run`` (a callable taking the parsed namespace and returning an exit
code). This module only assembles them, so that owners of different commands
never edit the same file.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Order is the order shown in --help.
COMMAND_MODULES = (
    "synth",
    "inspect",
    "calibrate",
    "compare",
    "regions",
    "stream_log",
    "serve",
    "render",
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
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facestream",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"facestream.service.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"facestream.service.commands.{name}":
                continue  # command not installed in this build
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
