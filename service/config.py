"""The options of ``facestream serve``: defaults, a TOML file, the command line.

Every option can be given in a TOML file (``--config serve.toml``) and on the
command line; the command line wins, the file beats the defaults. Keys are the
long option names with ``_`` or ``-`` (``osc_layout`` or ``osc-layout``).
Lists (``osc``, ``source``, ``allow_sender``) are TOML arrays; a single string
is accepted too. An unknown key or a value of the wrong type is an error that
names the file and the key, so a typo never silently falls back to a default.

Example ``serve.toml``::

    model = "model.npz"
    source = "udp://127.0.0.1:9100"
    osc = ["127.0.0.1:9000", "127.0.0.1:9001"]
    osc_layout = "compact"
    record = "session.log"
    status_interval = 2.0

Relative paths in the file are taken relative to the file's folder, so a
config can travel with its model and logs.

Errors: :class:`ServeError` is the root of everything the service raises on
purpose, with :class:`ConfigError` (bad options) and :class:`SourceError`
(a source that cannot be opened) below it.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "OSC_LAYOUTS",
    "ServeConfig",
    "ServeError",
    "SourceError",
    "load_toml",
    "merge_config",
    "parse_host_port",
]

OSC_LAYOUTS = ("compact", "per-marker", "features")


class ServeError(Exception):
    """Root of the errors the streaming service raises on purpose (shown without traceback)."""


class ConfigError(ServeError, ValueError):
    """A bad option, in a TOML file or on the command line."""


class SourceError(ServeError):
    """A source that cannot be opened (bad URL, port in use, missing file)."""


@dataclass(frozen=True)
class ServeConfig:
    """All options of ``facestream serve``.

    Parameters
    ----------
    model : str
        Path of the model file (``.npz``).
    source : tuple of str
        Source URLs: ``serial://DEVICE?baud=N``, ``udp://HOST:PORT``,
        ``osc://HOST:PORT``, ``replay://PATH?speed=S`` (also ``loop://`` and
        ``socket://HOST:PORT``, taken as serial URLs).
    osc : tuple of str
        OSC targets ``HOST:PORT``.
    osc_layout : str
        ``compact`` (one bundle with all markers), ``per-marker`` or ``features``.
    osc_prefix : str
        Address prefix of the OSC messages.
    osc_bundles : bool
        Wrap each frame's messages in a bundle (off for receivers without bundles).
    osc_regions : bool
        Also send ``/face/regions`` (3k f): the region drivers, i.e. the
        selected markers' displacements from rest, mm.
    record : str or None
        Replay-log path: every received packet is recorded before processing.
    render : str or None
        ``out.mp4`` or a folder for PNG frames.
    render_size : int
        Rendered image size, pixels (square).
    lsl : bool
        Publish an LSL outlet of 3·n float32 channels.
    lsl_name : str
        LSL stream name.
    status_interval : float
        Seconds between status lines; 0 turns them off.
    queue_size : int
        Bound of each sink's queue, frames; the oldest are dropped beyond it.
    allow_remote : bool
        Allow UDP/OSC sources to bind interfaces other than 127.0.0.1.
    allow_sender : tuple of str
        If non-empty, only datagrams from these sender addresses are accepted.
    min_observed_fraction : float
        Fraction of selected markers needed to reconstruct a frame (else hold).
    mesh : bool
        Offer the dense mesh when the model has one (``--no-mesh``: never).
    mesh_every_frame : bool
        Compute the mesh vertices for every frame even though no built-in
        sink reads them (benchmarks; embedding code that reads them). By
        default they are computed on demand.
    reconnect_max_s : float
        Cap of the serial reconnect backoff, seconds.
    speed : float or None
        Replay speed overriding the URL's ``speed`` (0 = as fast as possible).
    loop_replay : int
        Play a replay log this many times (benchmarks).
    quiet : bool
        No status lines (the summary is still printed).
    """

    model: str | None = None
    source: tuple[str, ...] = ()
    osc: tuple[str, ...] = ()
    osc_layout: str = "compact"
    osc_prefix: str = "/face"
    osc_bundles: bool = True
    osc_regions: bool = False
    record: str | None = None
    render: str | None = None
    render_size: int = 512
    lsl: bool = False
    lsl_name: str = "facestream"
    status_interval: float = 2.0
    queue_size: int = 256
    allow_remote: bool = False
    allow_sender: tuple[str, ...] = ()
    min_observed_fraction: float = 0.5
    mesh: bool = True
    mesh_every_frame: bool = False
    reconnect_max_s: float = 5.0
    speed: float | None = None
    loop_replay: int = 1
    quiet: bool = False
    config: str | None = field(default=None, compare=False)

    def validate(self) -> ServeConfig:
        """Check the values; raise :class:`ConfigError` naming the option."""
        if not self.model:
            raise ConfigError("no model: give --model model.npz (or model = ... in the config)")
        if not self.source:
            raise ConfigError("no source: give --source URL (serial://, udp://, osc://, replay://)")
        if self.osc_layout not in OSC_LAYOUTS:
            raise ConfigError(
                f"osc_layout {self.osc_layout!r} is not one of {', '.join(OSC_LAYOUTS)}"
            )
        for target in self.osc:
            parse_host_port(target, what="--osc")
        if self.queue_size < 1:
            raise ConfigError(f"queue_size must be at least 1, got {self.queue_size}")
        if self.status_interval < 0:
            raise ConfigError(f"status_interval must be >= 0, got {self.status_interval}")
        if not 0.0 < self.min_observed_fraction <= 1.0:
            raise ConfigError(
                f"min_observed_fraction must be in (0, 1], got {self.min_observed_fraction}"
            )
        if self.speed is not None and self.speed < 0:
            raise ConfigError(f"speed must be >= 0, got {self.speed}")
        if self.loop_replay < 1:
            raise ConfigError(f"loop_replay must be >= 1, got {self.loop_replay}")
        return self


_FIELD_TYPES: dict[str, Any] = {f.name: f.type for f in fields(ServeConfig)}
_TUPLE_FIELDS = {"source", "osc", "allow_sender"}
_PATH_FIELDS = {"model", "record", "render"}


def _coerce(name: str, value: Any, origin: str) -> Any:
    ftype = str(_FIELD_TYPES[name])
    if name in _TUPLE_FIELDS:
        if isinstance(value, str):
            return (value,)
        if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
            return tuple(value)
        raise ConfigError(f"{origin}: {name} must be a string or a list of strings, got {value!r}")
    if ftype.startswith("bool"):
        if not isinstance(value, bool):
            raise ConfigError(f"{origin}: {name} must be true or false, got {value!r}")
        return value
    if ftype.startswith("int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{origin}: {name} must be an integer, got {value!r}")
        return value
    if ftype.startswith("float"):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{origin}: {name} must be a number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ConfigError(f"{origin}: {name} must be a string, got {value!r}")
    return value


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a serve TOML file into option values (validated names and types).

    Parameters
    ----------
    path : str or Path
        The TOML file.

    Returns
    -------
    dict
        Option name -> value, with relative paths resolved against the file's folder.

    Raises
    ------
    ConfigError
        The file is missing, is not TOML, or has an unknown key or a wrong type.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {p} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {p}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid TOML: {exc}") from None
    # Accept a [serve] table as well as top-level keys.
    if isinstance(data.get("serve"), dict):
        data = {**{k: v for k, v in data.items() if k != "serve"}, **data["serve"]}
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = key.replace("-", "_")
        if name not in _FIELD_TYPES or name == "config":
            known = ", ".join(sorted(n for n in _FIELD_TYPES if n != "config"))
            raise ConfigError(f"{p}: unknown option {key!r} (known: {known})")
        value = _coerce(name, value, str(p))
        if name in _PATH_FIELDS and value:
            value = str((p.parent / value) if not Path(value).is_absolute() else Path(value))
        out[name] = value
    return out


def merge_config(cli: dict[str, Any], toml_path: str | Path | None = None) -> ServeConfig:
    """Defaults, then the TOML file, then the options given on the command line.

    Parameters
    ----------
    cli : dict
        Option name -> value for the options the user gave (``None`` = not given).
    toml_path : str or Path, optional
        The config file (``cli["config"]`` is used when this is None).

    Returns
    -------
    ServeConfig
        The merged, validated options.
    """
    toml_path = toml_path if toml_path is not None else cli.get("config")
    values: dict[str, Any] = {}
    if toml_path:
        values.update(load_toml(toml_path))
    for name, value in cli.items():
        if value is None or name not in _FIELD_TYPES:
            continue
        if name in _TUPLE_FIELDS:
            value = tuple(value) if not isinstance(value, str) else (value,)
            if not value:
                continue
        values[name] = value
    if toml_path:
        values["config"] = str(toml_path)
    return replace(ServeConfig(), **values).validate()


def parse_host_port(text: str, *, what: str = "address") -> tuple[str, int]:
    """Split ``HOST:PORT`` (``[v6addr]:PORT`` for IPv6) into host and port.

    Raises
    ------
    ConfigError
        Malformed text or a port outside 0..65535.
    """
    host, sep, port_text = text.rpartition(":")
    if not sep or not port_text:
        raise ConfigError(f"{what} {text!r} is not HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"{what} {text!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"{what} {text!r}: port {port} is outside 0..65535")
    return host or "127.0.0.1", port
