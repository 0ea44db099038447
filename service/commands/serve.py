"""``facestream serve``: run the streaming server.

Parses the options (every one can also come from ``--config serve.toml``; the
command line wins), builds the server, runs it on an asyncio loop until
SIGINT/SIGTERM or the end of a replay, and prints the summary. Errors the
operator can fix (a missing model, a busy port, a bad URL) are printed as one
line without a traceback, exit code 1. A clean stop is exit code 0.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from typing import Any

from facestream.service.config import OSC_LAYOUTS, ServeError, merge_config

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
    p.add_argument("--osc", action="append", metavar="HOST:PORT", help="OSC target (repeatable)")
    p.add_argument("--osc-layout", choices=OSC_LAYOUTS, help="OSC output layout (default compact)")
    p.add_argument("--osc-prefix", help="OSC address prefix (default /face)")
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
    p.add_argument("--record", metavar="LOG", help="record every received packet to a replay log")
    p.add_argument("--render", metavar="OUT", help="render the mesh to OUT.mp4 or a PNG folder")
    p.add_argument("--render-size", type=int, help="rendered image size in pixels (default 512)")
    p.add_argument("--lsl", action="store_const", const=True, help="publish an LSL outlet")
    p.add_argument("--lsl-name", help="LSL stream name (default facestream)")
    p.add_argument("--config", metavar="TOML", help="read options from a TOML file")
    p.add_argument(
        "--status-interval", type=float, metavar="S", help="seconds between status lines (0 = off)"
    )
    p.add_argument("--queue-size", type=int, help="frames each sink may queue (default 256)")
    p.add_argument(
        "--allow-remote",
        action="store_const",
        const=True,
        help="let udp:// and osc:// sources bind interfaces other than 127.0.0.1",
    )
    p.add_argument(
        "--allow-sender",
        action="append",
        metavar="IP",
        help="accept datagrams only from this sender address (repeatable)",
    )
    p.add_argument(
        "--min-observed-fraction",
        type=float,
        help="fraction of selected markers needed (default 0.5)",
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
    p.add_argument(
        "--reconnect-max-s", type=float, help="cap of the serial reconnect backoff (default 5 s)"
    )
    p.add_argument(
        "--speed", type=float, help="replay speed, overriding the URL (0 = as fast as possible)"
    )
    p.add_argument("--loop-replay", type=int, metavar="N", help="play a replay log N times")
    p.add_argument("--quiet", action="store_const", const=True, help="no status lines")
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
        asyncio.run(server.run())
    except ServeError as exc:
        print(f"facestream serve: error: {exc}", file=sys.stderr)
        return 1
    return 0
