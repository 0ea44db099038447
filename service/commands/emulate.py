"""``facestream emulate``: play a session as a mocap system, to rehearse without cameras.

``facestream emulate natnet`` is OptiTrack Motive on 127.0.0.1 (UDP command
port 1510 unless ``--port``; NatNet ``--natnet-version`` 4.1 or 3.1): it
answers ``NAT_CONNECT`` and ``NAT_REQUEST_MODELDEF`` and sends frames of
data, in metres, unicast to every client that connected
(``facestream serve --source natnet://127.0.0.1``).

``facestream emulate qtm`` is a Qualisys QTM RT server on 127.0.0.1 (port
22223 unless ``--port``) that the real ``qtm-rt`` client, and therefore
``facestream serve --source qtm://127.0.0.1``, connects to. It plays
``--session DIR`` (every C3D/TRC sentence file in order, labels and lab
coordinates as recorded, converted to mm) or ``--log FILE`` (a replay log,
labelled with the layout's names) at the take's rate times ``--speed``,
from the moment the first client asks for frames; with ``--loop`` it starts
over at the end, otherwise it stops one second after the last frame.

Faults for rehearsals: ``--drop-every N`` leaves out every N-th frame,
``--occlude LABEL`` sends one marker as missing (NaN) throughout,
``--restart-after S`` restarts the server once (connections closed, the port
closed for half a second, the frame counter back at 1), ``--password PW``
refuses ``TakeControl`` without it.

Example::

    facestream emulate qtm --session data/synth/b &
    facestream serve --model model.npz --source qtm://127.0.0.1 --osc 127.0.0.1:9000
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from typing import Any

from facestream.service.commands._conventions import (
    CommandError,
    float_above,
    int_in_range,
    plain_text,
)

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "emulate",
        help="play a session as a mocap system (QTM RT or NatNet server on 127.0.0.1)",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("device", choices=("qtm", "natnet"), help="the system to emulate")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--session", help="folder (or file) of C3D/TRC sentence recordings")
    what.add_argument("--log", help="a replay log (facestream stream-log or serve --record)")
    p.add_argument(
        "--rate-hz",
        type=float_above(0.0),
        default=120.0,
        help="frame rate of a --log (default 120)",
    )
    p.add_argument(
        "--speed", type=float_above(0.0), default=1.0, help="playback speed factor (default 1)"
    )
    p.add_argument("--loop", action="store_true", help="start over at the end of the take")
    p.add_argument(
        "--port",
        type=int_in_range(0, 65535),
        default=None,
        help="port on 127.0.0.1 (default: QTM's little-endian TCP port 22223, "
        "Motive's UDP command port 1510; 0 = any free port)",
    )
    p.add_argument(
        "--natnet-version",
        choices=("3.1", "4.1"),
        default="4.1",
        help="NatNet bitstream version to send (natnet; default 4.1)",
    )
    p.add_argument("--password", default="", help="password TakeControl needs (default none)")
    p.add_argument(
        "--drop-every",
        type=int_in_range(0),
        default=0,
        metavar="N",
        help="leave out every N-th frame (default 0 = none)",
    )
    p.add_argument(
        "--occlude",
        default="",
        metavar="LABEL",
        help="send this marker label as missing in every frame",
    )
    p.add_argument(
        "--restart-after",
        type=float_above(0.0),
        default=None,
        metavar="S",
        help="restart the server once, S seconds after streaming began",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from facestream.service.emulators.natnet import NatNetEmulator
    from facestream.service.emulators.player import Faults
    from facestream.service.emulators.qtm import QtmEmulator
    from facestream.service.emulators.session_frames import frames_of_log, frames_of_session

    take = (
        frames_of_session(args.session)
        if args.session
        else frames_of_log(args.log, rate_hz=args.rate_hz)
    )
    faults = Faults(args.drop_every, args.occlude, args.restart_after or 0.0)
    device = args.device

    def say(text: str) -> None:
        print(f"facestream emulate {device}: {text}", file=sys.stderr, flush=True)

    emulator: QtmEmulator | NatNetEmulator
    try:
        if device == "qtm":
            emulator = QtmEmulator(
                take,
                speed=args.speed,
                loop=args.loop,
                password=args.password,
                faults=faults,
                say=say,
            )
            default_port = 22223
        else:
            major, minor = (int(v) for v in args.natnet_version.split("."))
            emulator = NatNetEmulator(
                take,
                version=(major, minor),
                speed=args.speed,
                loop=args.loop,
                faults=faults,
                say=say,
            )
            default_port = 1510
    except ValueError as exc:
        raise CommandError(str(exc)) from None

    async def serve() -> None:
        port = await emulator.start("127.0.0.1", default_port if args.port is None else args.port)
        print(
            f"facestream emulate {device}: listening on 127.0.0.1:{port} ({len(take.labels)} "
            f"labels, {take.n_frames} frames at {take.rate_hz:g} Hz, speed {args.speed:g})",
            flush=True,
        )
        try:
            await emulator.finished.wait()
            await asyncio.sleep(1.0)  # let clients read the end of the take
        finally:
            await emulator.close()

    asyncio.run(serve())
    return 0
