"""``facestream discover qtm``: list the QTM servers that answer UDP discovery (port 22226).

Without ``--interface`` it asks the QTM on this machine (127.0.0.1, where
``facestream emulate qtm`` answers too). With ``--interface ADDR`` (an IPv4
address of this machine on the camera network) it broadcasts from that
interface (or the interface named, ``--interface eth0``), as QTM's own
client does; let UDP 22226 out and the answers in
through the firewall. Each answer is printed as one line: the address, the
little-endian RT port to give ``--source qtm://HOST:PORT`` (the base port +
1) and QTM's own description. Exit code 0 also when nobody answered (the
last line says so).

Example::

    facestream discover qtm --interface 192.0.2.10 --timeout-s 2
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import socket
import struct
from typing import Any

from facestream.service.commands._conventions import CommandError, float_above, plain_text

__all__ = ["register", "run"]


_SIOCGIFADDR = 0x8915  # Linux: an interface's IPv4 address


def interface_address(text: str) -> str:
    """The IPv4 address of ``text``: an address as given, or an interface's name (``eth0``).

    Raises
    ------
    CommandError
        Neither an IPv4 address nor an interface of this machine with one.
    """
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        pass
    names = sorted(name for _, name in socket.if_nameindex())
    if text not in names:
        raise CommandError(
            f"--interface {text!r}: neither an IPv4 address nor an interface of this machine "
            f"(interfaces: {', '.join(names)})"
        )
    import fcntl  # Linux only (SIOCGIFADDR): needed for --interface NAME alone

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            packed = fcntl.ioctl(sock.fileno(), _SIOCGIFADDR, struct.pack("256s", text.encode()))
        except OSError:
            raise CommandError(f"--interface {text!r}: the interface has no IPv4 address") from None
    return socket.inet_ntoa(packed[20:24])


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "discover",
        help="list the QTM servers that answer UDP discovery",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("system", choices=("qtm",), help="the system to look for")
    p.add_argument(
        "--interface",
        default="127.0.0.1",
        metavar="ADDR",
        help="IPv4 address or interface name (eth0) of this machine to ask from "
        "(default 127.0.0.1: this machine only)",
    )
    p.add_argument(
        "--timeout-s",
        type=float_above(0.0),
        default=1.0,
        metavar="S",
        help="how long to wait for answers (default 1 s)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=None,
        help="discovery port on a loopback --interface (default 22226; tests)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Lazy: qtm_discovery imports qtm-rt, which --help must not pay.
    from facestream.service.qtm_discovery import DISCOVERY_PORT, discover

    port = DISCOVERY_PORT if args.port is None else args.port
    if not 1 <= port <= 65535:
        raise CommandError(f"--port {port}: must be 1..65535")
    address = interface_address(args.interface)
    try:
        found = asyncio.run(discover(address, timeout_s=args.timeout_s, port=port))
    except OSError as exc:
        raise CommandError(
            f"--interface {args.interface}: cannot send from it ({exc.strerror or exc}); "
            "give an address of this machine"
        ) from None
    for answer in found:
        info = answer.info.decode("utf-8", "replace")
        print(f"qtm://{answer.host}:{answer.port + 1}  {info}")
    where = "this machine" if address.startswith("127.") else f"from {address}"
    print(f"{len(found)} QTM server(s) answered ({where}, {args.timeout_s:g} s)")
    return 0
