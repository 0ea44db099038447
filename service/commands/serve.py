"""``facestream serve``: run the streaming server.

Parses the options (every one can also come from ``--config serve.toml``; the
command line wins), builds the server, runs it on an asyncio loop until
SIGINT/SIGTERM or the end of a replay, and prints the summary. Errors the
operator can fix (a missing model, a busy port, a bad URL, a value out of
range in the config file) are printed as one line without a traceback, exit
code 1. A numeric option or an ``--osc`` target out of range on the command
line is a usage error (argparse, exit code 2); the ranges are
:data:`~facestream.service.config.OPTION_RANGES`, shown in ``--help``. A clean
stop is exit code 0.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Callable
from typing import Any

from facestream.service.config import (
    HEAD_FILTERS,
    OPTION_RANGES,
    OSC_FRAME_NUMBERS,
    OSC_LAYOUTS,
    ConfigError,
    ServeError,
    check_option,
    check_osc_prefix,
    merge_config,
    parse_host_port,
)

HELP = "stream markers from a device or a replay log; reconstruct; send OSC/LSL; record; render"

DESCRIPTION = """\
Run the online service. Packets come from one or more sources:
  serial:///dev/ttyUSB0?baud=921600   (also pyserial URLs loop://, socket://HOST:PORT)
  udp://127.0.0.1:9100                (one marker packet per datagram)
  osc://127.0.0.1:9101                (/face/in/markers from a bridge)
  replay://path/to/session.log?speed=1.0   (speed=0: as fast as possible)
Each frame is checked against the model, occluded selected markers are filled,
all markers (and the dense mesh, when the model has one) are reconstructed, and
the result goes to every --osc target, the --record log, the --render video and
the --lsl outlet. A status line is printed every --status-interval seconds and a
summary on exit (Ctrl-C or SIGTERM stop cleanly, exit code 0).
"""


def ranged(name: str) -> Callable[[str], float]:
    """An argparse ``type=`` for the numeric option ``name``: its range from OPTION_RANGES."""
    integer = OPTION_RANGES[name].integer

    def parse(text: str) -> float:
        try:
            value: float = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        try:
            return check_option(name, value)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{name} ")) from None

    return parse


def osc_target(text: str) -> str:
    """An argparse ``type=`` for ``--osc``: ``HOST:PORT`` with a port in 1..65535."""
    try:
        parse_host_port(text, what="target", min_port=1)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def osc_prefix(text: str) -> str:
    """An argparse ``type=`` for ``--osc-prefix``: the start of an OSC address."""
    try:
        return check_osc_prefix(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("osc_prefix: ")) from None


def _add_ranged(
    parser: argparse.ArgumentParser, name: str, text: str, *, metavar: str | None = None
) -> None:
    """Add ``--NAME`` for the numeric option ``name``: its range checked, and shown in its help."""
    help_text = f"{text}; {OPTION_RANGES[name].describe()}".replace("%", "%%")
    parser.add_argument(
        "--" + name.replace("_", "-"), type=ranged(name), metavar=metavar, help=help_text
    )


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "serve",
        help=HELP,
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # Every default is None so that merge_config can tell "not given" from a value.
    p.add_argument("--model", help="model file (.npz) from 'facestream calibrate'")
    p.add_argument("--source", action="append", metavar="URL", help="source URL (repeatable)")
    p.add_argument(
        "--osc",
        action="append",
        type=osc_target,
        metavar="HOST:PORT",
        help="OSC target (repeatable; port 1..65535)",
    )
    p.add_argument("--osc-layout", choices=OSC_LAYOUTS, help="OSC output layout (default compact)")
    p.add_argument("--osc-prefix", type=osc_prefix, help="OSC address prefix (default /face)")
    p.add_argument(
        "--osc-frame-number",
        choices=OSC_FRAME_NUMBERS,
        help="how /face/frame carries the frame number: int (default), split (two 16-bit "
        "halves) or string (ten digits); split and string stay exact in Pd/Max floats",
    )
    p.add_argument(
        "--no-bundles",
        dest="osc_bundles",
        action="store_const",
        const=False,
        help="send bare OSC messages instead of one bundle per frame",
    )
    p.add_argument(
        "--osc-regions",
        dest="osc_regions",
        action="store_const",
        const=True,
        help="also send /face/regions: the k region drivers' displacements (mm)",
    )
    p.add_argument(
        "--record",
        metavar="LOG",
        help="record every received packet to a replay log; the name may hold {date}, {time} "
        "and {counter} (run-{counter}.log: run-001.log, then run-002.log)",
    )
    p.add_argument(
        "--force",
        action="store_const",
        const=True,
        help="overwrite an existing --record file (default: refuse to start)",
    )
    p.add_argument(
        "--record-with-capture",
        dest="record_with_capture",
        action="store_const",
        const=True,
        help="qtm, natnet sources: record only while QTM captures (or Motive records); "
        "the frames flow to the other outputs all the time",
    )
    p.add_argument(
        "--note",
        metavar="TEXT",
        help="a note written into the recording's header (participant, condition)",
    )
    p.add_argument("--render", metavar="OUT", help="render the mesh to OUT.mp4 or a PNG folder")
    _add_ranged(p, "render_size", "rendered image size (default 512)")
    p.add_argument("--lsl", action="store_const", const=True, help="publish an LSL outlet")
    p.add_argument("--lsl-name", help="LSL stream name (default facestream)")
    p.add_argument(
        "--lsl-markers",
        metavar="NAME",
        help="read annotations (trial markers) from the LSL Markers stream NAME: they go into "
        "the recording and out as /face/event; looked for on this machine only unless "
        "--allow-remote",
    )
    p.add_argument("--config", metavar="TOML", help="read options from a TOML file")
    _add_ranged(p, "status_interval", "seconds between status lines (default 2)", metavar="S")
    _add_ranged(p, "queue_size", "frames each sink may queue (default 256)")
    _add_ranged(
        p, "udp_receive_buffer_kib",
        "receive buffer a udp:// or osc:// source asks the kernel for, KiB (default 4096)",
    )
    p.add_argument(
        "--allow-remote",
        action="store_const",
        const=True,
        help="let udp:// and osc:// sources bind interfaces other than 127.0.0.1, and let "
        "--lsl and --lsl-markers use the lab's LSL configuration instead of the local-only one",
    )
    p.add_argument(
        "--allow-sender",
        action="append",
        metavar="IP",
        help="accept datagrams only from this sender address (repeatable)",
    )
    _add_ranged(p, "min_observed_fraction", "fraction of selected markers needed (default 0.5)")
    p.add_argument(
        "--head-filter",
        choices=HEAD_FILTERS,
        help="head pose from each frame's own fit (none, default) or through a causal "
        "One-Euro filter (one-euro: 2 Hz at rest, about 80 ms lag for a still head, less "
        "as it moves; removes the head markers' noise from every marker)",
    )
    p.add_argument(
        "--no-mesh",
        dest="mesh",
        action="store_const",
        const=False,
        help="do not compute the dense mesh per frame",
    )
    p.add_argument(
        "--mesh-every-frame",
        dest="mesh_every_frame",
        action="store_const",
        const=True,
        help="compute the mesh vertices for every frame (default: only when a sink reads them)",
    )
    _add_ranged(p, "reconnect_min_s", "first serial reconnect delay (default 0.1 s)")
    _add_ranged(p, "reconnect_max_s", "cap of the serial reconnect backoff (default 5 s)")
    _add_ranged(p, "speed", "replay speed, overriding the URL")
    _add_ranged(p, "loop_replay", "play a replay log N times", metavar="N")
    p.add_argument("--quiet", action="store_const", const=True, help="no status lines")
    p.add_argument(
        "--web",
        nargs="?",
        const="127.0.0.1:8765",
        metavar="[HOST:]PORT",  # the port is required, the host not (a bare host is refused)
        help="serve the live operator console (a web page) on HOST:PORT (alone: 127.0.0.1:8765; "
        "the host defaults to 127.0.0.1)",
    )
    p.add_argument(
        "--web-token",
        metavar="TOKEN",
        help="token the console's WebSocket requires (needed to bind another interface)",
    )
    p.add_argument(
        "--vmc",
        action="append",
        metavar="HOST[:PORT]",
        help="send ARKit blendshape weights over VMC to an avatar app: HOST, HOST:PORT or PORT "
        "(127.0.0.1); repeatable; port 39539",
    )
    p.add_argument(
        "--livelink",
        action="append",
        metavar="HOST[:PORT]",
        help="send Unreal Live Link Face packets of the ARKit weights: HOST, HOST:PORT or PORT "
        "(127.0.0.1); repeatable; port 11111",
    )
    p.add_argument(
        "--blend",
        action="store_const",
        const=True,
        help="also send /face/blend (the blendshape weights) and /face/blend/names to --osc",
    )
    p.add_argument("--rig", metavar="RIG", help="blendshape rig file (default: the layout's own)")
    p.add_argument(
        "--vmc-head",
        action="store_const",
        const=True,
        help="also send the head pose to --vmc (/VMC/Ext/Bone/Pos Head, relative to the "
        "first tracked frame)",
    )
    _add_ranged(
        p,
        "rig_smoothing",
        "temporal smoothing of the blendshape weights, mm^2 (default 0: none; 10-50 damps "
        "marker noise)",
        metavar="MM2",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from facestream.service.server import build_server

    cli = {k: v for k, v in vars(args).items() if k not in ("func", "command")}
    try:
        config = merge_config(cli)
        server = build_server(config)
    except ServeError as exc:
        print(f"facestream serve: error: {exc}", file=sys.stderr)
        return 1
    try:
        summary = asyncio.run(server.run())
    except ServeError:  # the server said it through its console (never blocking)
        return 1
    # The stream ran, but the recording of it is incomplete: a script that
    # records a trial must be able to tell (the summary printed which part).
    return EXIT_RECORDING_FAILED if summary.recording_failed else 0


EXIT_RECORDING_FAILED = 3
"""Exit code of ``facestream serve`` when --record lost data (a full disk)."""
