"""The ``qtm://`` URL: ``qtm://HOST[:PORT]?frequency=&password=&label_map=&udp=``.

Parsed when the configuration is read (:func:`facestream.service.sources.parse_source_url`)
and again by :class:`facestream.service.qtm_source.QtmSource`; kept apart so
that reading a configuration does not import ``qtm-rt``.
"""

from __future__ import annotations

import ipaddress
import urllib.parse
from dataclasses import dataclass

from facestream.service.config import ConfigError, parse_host_port

__all__ = ["QTM_PORT", "QtmOptions", "is_loopback", "parse_qtm_url"]

QTM_PORT = 22223
"""QTM's little-endian RT port."""


@dataclass(frozen=True)
class QtmOptions:
    """A parsed ``qtm://`` URL.

    Parameters
    ----------
    host : str
    port : int
        The little-endian RT port.
    frequency_hz : float
        A reduced streaming rate (0 = every frame).
    password : str
        Take control with it ("" = stay a regular client).
    label_map : str
        A label-map file (CSV or JSON, as for the C3D loader; "" = none).
    udp_port : int or None
        Stream over UDP to this local port (0 = any free one); None = TCP.
    udp_address : str
        The local address to receive on and to name to QTM ("" = 127.0.0.1,
        and QTM sends to the address the TCP connection comes from).
    """

    host: str
    port: int = QTM_PORT
    frequency_hz: float = 0.0
    password: str = ""
    label_map: str = ""
    udp_port: int | None = None
    udp_address: str = ""

    @property
    def frames(self) -> str:
        """The ``StreamFrames`` rate argument."""
        return f"frequency:{self.frequency_hz:g}" if self.frequency_hz else "allframes"

    def udp_frames(self, port: int) -> str:
        """The ``StreamFrames`` rate and UDP arguments for the bound ``port``."""
        where = f"{self.udp_address}:{port}" if self.udp_address else str(port)
        return f"{self.frames} udp:{where}"


def parse_qtm_url(text: str) -> QtmOptions:
    """Parse ``qtm://HOST[:PORT]?frequency=HZ&password=PW&label_map=PATH&udp=[ADDR:]PORT``.

    Raises
    ------
    ConfigError
        A bad port, rate, UDP port or address, or an unknown option.
    """
    rest = text.partition("://")[2]
    body, _, query_text = rest.partition("?")
    query = dict(urllib.parse.parse_qsl(query_text, keep_blank_values=True))
    if not body:
        body = "127.0.0.1"
    if ":" not in body.rsplit("]", 1)[-1]:
        body = f"{body}:{QTM_PORT}"
    host, port = parse_host_port(body, what=f"source {text!r}")
    udp_port, udp_address = _parse_udp(text, host, query["udp"]) if "udp" in query else (None, "")
    unknown = sorted(set(query) - {"frequency", "password", "label_map", "udp"})
    if unknown:
        raise ConfigError(f"source {text!r}: unknown option(s) {', '.join(unknown)}")
    frequency = 0.0
    if "frequency" in query:
        try:
            frequency = float(query["frequency"])
        except ValueError:
            frequency = -1.0
        if not 0 < frequency <= 10000:
            raise ConfigError(
                f"source {text!r}: frequency={query['frequency']!r} must be in (0, 10000] Hz"
            )
    return QtmOptions(host, port, frequency, query.get("password", ""),
                      query.get("label_map", ""), udp_port, udp_address)


def _parse_udp(text: str, host: str, value: str) -> tuple[int, str]:
    """``udp=PORT`` or ``udp=ADDR:PORT`` -> (port, address)."""
    address, _, port_text = value.rpartition(":")
    address = address.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise ConfigError(f"source {text!r}: udp={value!r}: the port must be 0..65535 "
                          "(0 = any free one)")
    if address:
        try:
            ipaddress.ip_address(address)
        except ValueError:
            raise ConfigError(f"source {text!r}: udp={value!r}: {address!r} is not an IP "
                              "address of this machine") from None
    elif not is_loopback(host):
        raise ConfigError(
            f"source {text!r}: QTM on {host} would send the UDP frames to this machine's "
            "network address, not to 127.0.0.1: give udp=ADDR:PORT with that address")
    return port, address


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
