"""``facestream emulate``: play a session as a mocap system, to rehearse without cameras.

``facestream emulate qtm`` is a Qualisys QTM RT server on 127.0.0.1 (port
22223 unless ``--port``) that the real ``qtm-rt`` client, and therefore
``facestream serve --source qtm://127.0.0.1``, connects to. It also answers
QTM's discovery (``facestream discover qtm``) on UDP 127.0.0.1:22226
(``--discovery-port``; 0 = any free port, -1 = off).

``facestream emulate natnet`` is OptiTrack Motive on 127.0.0.1 (UDP command
port 1510 unless ``--port``; NatNet ``--natnet-version`` 4.1 or 3.1): it
answers ``NAT_CONNECT`` and ``NAT_REQUEST_MODELDEF`` and sends frames of
data, in metres, unicast to every client that connected
(``facestream serve --source natnet://127.0.0.1``); ``--natnet-asset``
streams the face as a 4.1 asset (labelled markers named in the model
definition) instead of a marker set.

``facestream emulate serial`` writes the project's version-1 packets (COBS
framed) to a pseudo-terminal and prints its path
(``facestream serve --source serial:///dev/pts/N``; ``--link PATH`` keeps a
symlink to it). ``facestream emulate udp`` sends them as datagrams to
127.0.0.1:PORT (``--port``, default 9100: ``--source udp://127.0.0.1:9100``).
Their labels are matched to the default layout like a C3D file's
(``--label-map`` as for calibrate).

Each plays ``--session DIR`` (every C3D/TRC sentence file in order, labels
and lab coordinates as recorded, converted to mm) or ``--log FILE`` (a
replay log, labelled with the layout's names) at the take's rate times
``--speed``; qtm and natnet from the moment the first client asks for
frames, serial and udp at once. With ``--loop`` it starts over at the end,
otherwise it stops one second after the last frame.

Faults for rehearsals: ``--drop-every N`` leaves out every N-th frame,
``--occlude LABEL`` sends one marker as missing throughout,
``--restart-after S`` restarts the device once (qtm: connections closed,
the port closed for half a second; natnet: silent, clients forgotten;
serial, udp: silent half a second; each with the frame counter back at 1),
``--disconnect-after S`` disconnects once (qtm: connections closed; natnet:
clients forgotten; serial: the pty closed and a new one opened; udp: half
a second of frames lost), ``--wrong-units`` sends metres instead of mm
(natnet: mm instead of metres). ``--capture START,STOP`` rehearses
``serve --record-with-capture``: qtm sends QTM's capture started and stopped
events, natnet sets its frames' recording bit, that many seconds after
streaming began. qtm only: ``--password PW`` refuses ``TakeControl``
without it.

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
from facestream.service.console import OperatorConsole

__all__ = ["register", "run"]

DEFAULT_PORTS = {"qtm": 22223, "natnet": 1510, "udp": 9100}


def _capture_times(text: str) -> tuple[float, float]:
    try:
        start, stop = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START,STOP in seconds, got {text!r}") from None
    if not 0 <= start < stop:
        raise argparse.ArgumentTypeError(f"need 0 <= START < STOP, got {text!r}")
    return start, stop


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "emulate",
        help="play a session as a mocap system (QTM, NatNet, v1 serial on a pty, v1 UDP)",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "device", choices=("qtm", "natnet", "serial", "udp"), help="the system to emulate"
    )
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
        help="qtm, natnet: port on 127.0.0.1 to listen on (default QTM's little-endian TCP "
        "port 22223, Motive's UDP command port 1510; 0 = any free port); udp: the port on "
        "127.0.0.1 to send to (default 9100)",
    )
    p.add_argument(
        "--discovery-port",
        type=int_in_range(-1, 65535),
        default=22226,
        help="qtm: UDP port on 127.0.0.1 that answers QTM discovery (default 22226; "
        "0 = any free port, -1 = off)",
    )
    p.add_argument(
        "--natnet-version",
        choices=("3.1", "4.1"),
        default="4.1",
        help="NatNet bitstream version to send (natnet; default 4.1)",
    )
    p.add_argument(
        "--natnet-asset",
        action="store_true",
        help="natnet (4.1): stream the face as an asset, labelled markers named in the model "
        "definition, instead of a marker set",
    )
    p.add_argument("--password", default="", help="password TakeControl needs (qtm; default none)")
    p.add_argument(
        "--capture",
        type=_capture_times,
        default=None,
        metavar="START,STOP",
        help="qtm, natnet: a capture (QTM's events, Motive's recording bit) from START to STOP "
        "s after streaming began",
    )
    p.add_argument("--link", default=None, metavar="PATH", help="serial: keep a symlink to the pty")
    p.add_argument(
        "--label-map",
        default=None,
        help="serial, udp: label map (CSV or JSON) from the take's labels to layout names",
    )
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
        help="restart the device once, S seconds after streaming began (frame counter reset)",
    )
    p.add_argument(
        "--disconnect-after",
        type=float_above(0.0),
        default=None,
        metavar="S",
        help="disconnect once, S seconds after streaming began",
    )
    p.add_argument(
        "--wrong-units",
        action="store_true",
        help="send metres instead of mm (natnet: mm instead of metres)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from facestream.calibration.recording_labels import load_label_map
    from facestream.service.emulators.natnet import NatNetEmulator
    from facestream.service.emulators.player import Faults
    from facestream.service.emulators.qtm import QtmEmulator
    from facestream.service.emulators.session_frames import frames_of_log, frames_of_session
    from facestream.service.emulators.v1 import SerialEmulator, UdpEmulator
    from facestream.service.qtm_discovery import DiscoveryResponder

    take = (
        frames_of_session(args.session)
        if args.session
        else frames_of_log(args.log, rate_hz=args.rate_hz)
    )
    faults = Faults(
        args.drop_every,
        args.occlude,
        args.restart_after or 0.0,
        args.disconnect_after or 0.0,
        args.wrong_units,
    )
    device = args.device
    port = DEFAULT_PORTS.get(device, 0) if args.port is None else args.port

    # The emulator's messages come from loop callbacks: through the console's
    # writer thread, so a stalled terminal never stalls the stream.
    console = OperatorConsole(sys.stderr)

    def say(text: str) -> None:
        console.say(f"facestream emulate {device}: {text}")

    common = {"speed": args.speed, "loop": args.loop, "faults": faults, "say": say}
    emulator: QtmEmulator | NatNetEmulator | SerialEmulator | UdpEmulator
    try:
        if device == "qtm":
            emulator = QtmEmulator(take, password=args.password, capture_s=args.capture, **common)
        elif device == "natnet":
            major, minor = (int(v) for v in args.natnet_version.split("."))
            emulator = NatNetEmulator(
                take, version=(major, minor), capture_s=args.capture, asset=args.natnet_asset,
                **common,
            )
        else:
            label_map = load_label_map(args.label_map) if args.label_map else None
            kind = SerialEmulator if device == "serial" else UdpEmulator
            extra = {"link": args.link} if device == "serial" else {}
            emulator = kind(take, label_map=label_map, **common, **extra)
    except ValueError as exc:
        raise CommandError(str(exc)) from None

    async def serve() -> None:
        where: str
        responder: DiscoveryResponder | None = None
        if isinstance(emulator, SerialEmulator):
            where = f"writing to {await emulator.start()}"
        elif isinstance(emulator, UdpEmulator):
            where = f"sending to 127.0.0.1:{await emulator.start('127.0.0.1', port)}"
        else:
            where = f"listening on 127.0.0.1:{await emulator.start('127.0.0.1', port)}"
        if isinstance(emulator, QtmEmulator) and args.discovery_port >= 0:
            responder = DiscoveryResponder(emulator.port)
            try:
                found = await responder.start("127.0.0.1", args.discovery_port)
                where += f", discovery on 127.0.0.1:{found}"
            except OSError as exc:  # a real QTM (or another emulator) has the port
                say(f"no discovery answers: UDP 127.0.0.1:{args.discovery_port}: {exc.strerror}")
                responder = None
        print(
            f"facestream emulate {device}: {where} ({len(take.labels)} labels, "
            f"{take.n_frames} frames at {take.rate_hz:g} Hz, speed {args.speed:g})",
            flush=True,
        )
        try:
            await emulator.finished.wait()
            if emulator.player.error is None:
                await asyncio.sleep(1.0)  # let clients read the end of the take
        finally:
            if responder is not None:
                responder.close()
            await emulator.close()
        failure = emulator.player.error
        if failure is not None:
            raise CommandError(f"the take stopped: {type(failure).__name__}: {failure}")

    try:
        asyncio.run(serve())
    finally:
        console.close()
    return 0
