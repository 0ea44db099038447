"""The options of ``facestream serve``: defaults, a TOML file, the command line.

Every option can be given in a TOML file (``--config serve.toml``) and on the
command line; the command line wins, the file beats the defaults. Keys are the
long option names with ``_`` or ``-`` (``osc_layout`` or ``osc-layout``).
Lists (``osc``, ``source``, ``allow_sender``) are TOML arrays; a single string
is accepted too. An unknown key or a value of the wrong type is an error that
names the file and the key, so a typo never silently falls back to a default.
Every numeric option has a range (:data:`OPTION_RANGES`, checked by
:func:`check_option`): a value outside it, NaN or infinity included, is an
error naming the option and the range, whether it comes from the file, the
command line (``facestream serve`` builds its argparse types from the same
table) or code that builds a :class:`ServeConfig`.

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

from facestream.protocol.errors import ProtocolError
from facestream.protocol.livelink import LIVELINK_FACE_PORT
from facestream.protocol.osc_output import FRAME_NUMBER_MODES, OscOutputLayout
from facestream.protocol.vmc import VMC_MARIONETTE_PORT

__all__ = [
    "ConfigError",
    "OPTION_RANGES",
    "HEAD_FILTERS",
    "OSC_FRAME_NUMBERS",
    "OSC_LAYOUTS",
    "OptionRange",
    "ServeConfig",
    "ServeError",
    "SourceError",
    "check_option",
    "check_osc_prefix",
    "load_toml",
    "merge_config",
    "parse_host_port",
    "parse_livelink_target",
    "parse_vmc_target",
    "parse_web_address",
]

OSC_LAYOUTS = ("compact", "per-marker", "features")
HEAD_FILTERS = ("none", "one-euro")
"""``--head-filter``: each frame's own head fit, or a causal One-Euro filter of the pose."""
OSC_FRAME_NUMBERS = FRAME_NUMBER_MODES
"""``--osc-frame-number``: ``int``, ``split`` (16-bit halves), ``string`` (protocol.md 3.2)."""


class ServeError(Exception):
    """Root of the errors the streaming service raises on purpose (shown without traceback)."""


class ConfigError(ServeError, ValueError):
    """A bad option, in a TOML file or on the command line."""


class SourceError(ServeError):
    """A source that cannot be opened (bad URL, port in use, missing file)."""


@dataclass(frozen=True)
class OptionRange:
    """The values a numeric option accepts.

    Parameters
    ----------
    low, high : float
        Bounds of the range, both included (``low`` excluded when ``low_open``).
    unit : str
        Unit shown after the range (``"s"``, ``"frames"``), or empty.
    integer : bool
        Only whole numbers.
    low_open : bool
        ``low`` itself is outside the range.
    special : float or None
        One more accepted value outside the range, e.g. 0 meaning "off".
    special_meaning : str
        What ``special`` means, shown in the range's text.

    Examples
    --------
    >>> r = OptionRange(0.01, 1000.0, special=0.0, special_meaning="as fast as possible")
    >>> r.problem(float("nan"))
    'must be 0 (as fast as possible) or in 0.01..1000, got nan'
    >>> r.problem(0.0) is None
    True
    """

    low: float
    high: float
    unit: str = ""
    integer: bool = False
    low_open: bool = False
    special: float | None = None
    special_meaning: str = ""

    def describe(self) -> str:
        """The range as text: ``0 (off) or in 0.01..86400 s``, ``in (0, 1]``."""
        if self.low_open:
            text = f"in ({self.low:g}, {self.high:g}]"
        elif self.integer:
            text = f"in {int(self.low)}..{int(self.high)}"
        else:
            text = f"in {self.low:g}..{self.high:g}"
        if self.unit:
            text += f" {self.unit}"
        if self.integer:
            text = "an integer " + text
        if self.special is not None:
            text = f"{self.special:g} ({self.special_meaning}) or {text}"
        return text

    def problem(self, value: float) -> str | None:
        """None when ``value`` is accepted, else ``must be ..., got VALUE``."""
        if self.special is not None and value == self.special:
            return None
        # NaN fails every comparison and the bounds are finite, so neither
        # NaN nor infinity is ever inside.
        above = value > self.low if self.low_open else value >= self.low
        inside = above and value <= self.high
        if inside and (not self.integer or float(value).is_integer()):
            return None
        return f"must be {self.describe()}, got {value!r}"


#: The range of every numeric option of ``facestream serve`` (a test checks
#: that each int and float field of :class:`ServeConfig` has one).
OPTION_RANGES: dict[str, OptionRange] = {
    "render_size": OptionRange(16, 4096, "pixels", integer=True),
    # Below 10 ms a status line per loop turn would be all the loop does.
    "status_interval": OptionRange(0.01, 86400.0, "s", special=0.0, special_meaning="off"),
    "queue_size": OptionRange(1, 1_000_000, "frames", integer=True),
    # SO_RCVBUF asked of a UDP/OSC source; the kernel grants up to net.core.rmem_max.
    "udp_receive_buffer_kib": OptionRange(64, 1_048_576, "KiB", integer=True),
    "min_observed_fraction": OptionRange(0.0, 1.0, low_open=True),
    # A zero backoff retries a missing device in a busy loop (100 % CPU, MB/s of log).
    "reconnect_min_s": OptionRange(0.05, 60.0, "s"),
    "reconnect_max_s": OptionRange(0.05, 3600.0, "s"),
    # Slower than 1/100 turns a minute of log into more than an hour and a half.
    "speed": OptionRange(0.01, 1000.0, special=0.0, special_meaning="as fast as possible"),
    "loop_replay": OptionRange(1, 1_000_000, integer=True),
    # The blendshape solve's temporal smoothing (docs/rig.md); 0 is none.
    "rig_smoothing": OptionRange(0.0, 1e6, "mm^2"),
}


def check_option(name: str, value: float) -> float:
    """Return ``value`` if it is in the range of option ``name``.

    Parameters
    ----------
    name : str
        A key of :data:`OPTION_RANGES` (a :class:`ServeConfig` field name).
    value : float

    Raises
    ------
    ConfigError
        ``value`` is outside the range (NaN and infinity always are); the
        message names the option and the range.
    """
    problem = OPTION_RANGES[name].problem(value)
    if problem is not None:
        raise ConfigError(f"{name} {problem}")
    return value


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
    osc_frame_number : str
        How ``/face/frame`` carries the frame number: ``int``, ``split``
        (two 16-bit halves) or ``string`` (ten digits), for Pd/Max.
    record : str or None
        Replay-log path: every received packet is recorded before processing.
        May hold ``{date}``, ``{time}`` and ``{counter}``
        (:func:`facestream.service.recording_files.expand_record_pattern`).
    force : bool
        Overwrite an existing ``record`` file instead of refusing to start.
    record_with_capture : bool
        Record only while QTM captures (or Motive records), for ``qtm://``
        and ``natnet://`` sources (:mod:`facestream.service.capture_gate`).
    note : str or None
        A note for the recording's header (participant, condition).
    render : str or None
        ``out.mp4`` or a folder for PNG frames.
    render_size : int
        Rendered image size, pixels (square).
    lsl : bool
        Publish an LSL outlet of 3·n float32 channels and the frame state.
    lsl_name : str
        LSL stream name.
    lsl_markers : str or None
        Name of an LSL Markers stream (PsychoPy's trial markers) whose samples
        become annotations: recorded, shown and sent as ``/face/event``.
    status_interval : float
        Seconds between status lines; 0 turns them off.
    queue_size : int
        Bound of each sink's queue, frames; the oldest are dropped beyond it.
    udp_receive_buffer_kib : int
        Receive buffer (SO_RCVBUF) a UDP or OSC source asks for, KiB; the
        granted size and the kernel's drops are in the summary.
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
    reconnect_min_s : float
        First delay of the serial reconnect backoff, seconds.
    reconnect_max_s : float
        Cap of the serial reconnect backoff, seconds (at least ``reconnect_min_s``).
    speed : float or None
        Replay speed overriding the URL's ``speed`` (0 = as fast as possible).
    loop_replay : int
        Play a replay log this many times (benchmarks).
    quiet : bool
        No status lines (the summary is still printed).
    web : str or None
        ``[HOST:]PORT`` of the operator console (``--web``; 127.0.0.1 unless a token is given).
    web_token : str or None
        Token the console's WebSocket requires; needed to bind another interface.
    vmc : tuple of str
        VMC receivers ``HOST[:PORT]`` (default port 39539): ARKit blendshape weights.
    livelink : tuple of str
        Unreal Live Link Face receivers ``HOST[:PORT]`` (default port 11111).
    blend : bool
        Also send ``/face/blend`` (the weights) and ``/face/blend/names`` to every ``--osc`` target.
    rig : str or None
        Blendshape rig file (``.npz``); default the rig authored for the model's layout.
    vmc_head : bool
        Also send the head pose to the ``vmc`` receivers (``/VMC/Ext/Bone/Pos Head``).
    rig_smoothing : float
        Temporal smoothing of the blendshape weights, mm^2 (0: none; docs/rig.md).
    head_filter : str
        ``"none"`` (each frame's own head fit) or ``"one-euro"`` (a causal
        One-Euro filter of the head pose, 2 Hz at rest: about 80 ms of lag
        for a still head, less as it moves; docs/loading.md).

    Every numeric field has a range, :data:`OPTION_RANGES`; :meth:`validate`
    checks them and the rest.
    """

    model: str | None = None
    source: tuple[str, ...] = ()
    osc: tuple[str, ...] = ()
    osc_layout: str = "compact"
    osc_prefix: str = "/face"
    osc_bundles: bool = True
    osc_regions: bool = False
    osc_frame_number: str = "int"
    record: str | None = None
    force: bool = False
    record_with_capture: bool = False
    note: str | None = None
    render: str | None = None
    render_size: int = 512
    lsl: bool = False
    lsl_name: str = "facestream"
    lsl_markers: str | None = None
    status_interval: float = 2.0
    queue_size: int = 256
    udp_receive_buffer_kib: int = 4096
    allow_remote: bool = False
    allow_sender: tuple[str, ...] = ()
    min_observed_fraction: float = 0.5
    mesh: bool = True
    mesh_every_frame: bool = False
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 5.0
    speed: float | None = None
    loop_replay: int = 1
    quiet: bool = False
    web: str | None = None
    web_token: str | None = None
    vmc: tuple[str, ...] = ()
    livelink: tuple[str, ...] = ()
    blend: bool = False
    rig: str | None = None
    vmc_head: bool = False
    rig_smoothing: float = 0.0
    head_filter: str = "none"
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
        if self.head_filter not in HEAD_FILTERS:
            raise ConfigError(
                f"head_filter {self.head_filter!r} is not one of {', '.join(HEAD_FILTERS)}"
            )
        if self.osc_frame_number not in OSC_FRAME_NUMBERS:
            raise ConfigError(
                f"osc_frame_number {self.osc_frame_number!r} is not one of "
                f"{', '.join(OSC_FRAME_NUMBERS)}"
            )
        for target in self.osc:
            parse_host_port(target, what="--osc", min_port=1)
        check_osc_prefix(self.osc_prefix)
        for target in self.vmc:
            parse_vmc_target(target)
        for target in self.livelink:
            parse_livelink_target(target)
        if self.vmc_head and not self.vmc:
            raise ConfigError("--vmc-head sends the head pose to --vmc receivers: give --vmc")
        if not self.lsl_name:
            raise ConfigError("lsl_name must not be empty")
        if self.lsl_markers is not None and not self.lsl_markers:
            raise ConfigError("lsl_markers must name an LSL stream")
        for name in OPTION_RANGES:
            value = getattr(self, name)
            if value is not None:  # speed None: the URL's
                check_option(name, value)
        if self.web is not None:
            host, _ = parse_web_address(self.web)
            if not self.web_token and host not in _LOOPBACK:
                raise ConfigError(
                    f"web {self.web!r}: binding {host} (not this machine only) needs --web-token"
                )
        if self.web_token is not None and not self.web_token:
            raise ConfigError("web_token must not be empty")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ConfigError(
                f"reconnect_max_s ({self.reconnect_max_s:g} s) must be at least "
                f"reconnect_min_s ({self.reconnect_min_s:g} s)"
            )
        return self


def check_osc_prefix(prefix: str) -> str:
    """Return ``prefix`` if it can start an OSC address (``/face``), else raise ConfigError."""
    try:
        OscOutputLayout(prefix=prefix)  # the protocol's own rule for addresses
    except ProtocolError as exc:
        raise ConfigError(f"osc_prefix: {exc}") from None
    return prefix


_FIELD_TYPES: dict[str, Any] = {f.name: f.type for f in fields(ServeConfig)}
_TUPLE_FIELDS = {"source", "osc", "allow_sender", "vmc", "livelink"}
_PATH_FIELDS = {"model", "record", "render", "rig"}
#: Keys named after a negative option (``--no-bundles``): key -> (field, value when true).
#: The field names (``osc_bundles = false``) are the former spelling, still accepted.
_NEGATED_KEYS = {"no_bundles": "osc_bundles", "no_mesh": "mesh"}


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


def _check_file_value(name: str, value: Any, origin: str) -> None:
    try:
        if name in OPTION_RANGES:
            check_option(name, value)
        elif name == "osc":
            for target in value:
                parse_host_port(target, what="osc", min_port=1)
        elif name == "osc_prefix":
            check_osc_prefix(value)
        elif name == "web":
            parse_web_address(value)
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from None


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
        The file is missing, is not TOML, or has an unknown key, a wrong
        type or a value outside its range (the message names the file and the key).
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
    given: dict[str, str] = {}  # field -> the key that set it
    for key, value in data.items():
        name = key.replace("-", "_")
        if name in _NEGATED_KEYS:
            if not isinstance(value, bool):
                raise ConfigError(f"{p}: {key} must be true or false, got {value!r}")
            name, value = _NEGATED_KEYS[name], not value
        if name not in _FIELD_TYPES or name == "config":
            known = ", ".join(sorted([*(n for n in _FIELD_TYPES if n != "config"), *_NEGATED_KEYS]))
            raise ConfigError(f"{p}: unknown option {key!r} (known: {known})")
        if name in given:
            raise ConfigError(f"{p}: {key} and {given[name]} set the same option; keep one")
        given[name] = key
        value = _coerce(name, value, str(p))
        _check_file_value(name, value, str(p))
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


def parse_host_port(text: str, *, what: str = "address", min_port: int = 0) -> tuple[str, int]:
    """Split ``HOST:PORT`` (``[v6addr]:PORT`` for IPv6) into host and port.

    Parameters
    ----------
    text : str
    what : str
        How the message names the value (``--osc``, ``source 'udp://...'``).
    min_port : int
        0 where the port is bound (0 = any free port), 1 for a destination:
        nothing can be sent to port 0.

    Raises
    ------
    ConfigError
        Malformed text or a port outside ``min_port..65535``.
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
    if not min_port <= port <= 65535:
        raise ConfigError(f"{what} {text!r}: port {port} is outside {min_port}..65535")
    return host or "127.0.0.1", port


def parse_vmc_target(text: str) -> tuple[str, int]:
    """``--vmc HOST[:PORT]`` or ``PORT`` (on 127.0.0.1); the port defaults to 39539."""
    return _host_default_port(text, VMC_MARIONETTE_PORT, "--vmc")


def parse_livelink_target(text: str) -> tuple[str, int]:
    """``--livelink HOST[:PORT]`` or ``PORT`` (on 127.0.0.1); the port defaults to 11111."""
    return _host_default_port(text, LIVELINK_FACE_PORT, "--livelink")


def _host_default_port(text: str, port: int, what: str) -> tuple[str, int]:
    text = text.strip()
    if text.isdigit():  # a bare port, as --web takes it: this machine
        text = f"127.0.0.1:{text}"
    if text.count(":") > 1 and not text.startswith("["):
        text = f"[{text}]"  # a bare IPv6 address
    if text.endswith("]") or ":" not in text:
        text = f"{text}:{port}"
    return parse_host_port(text, what=what, min_port=1)


_LOOPBACK = ("127.0.0.1", "::1", "localhost")


def parse_web_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` of ``--web`` as (host, port); the host defaults to 127.0.0.1.

    Port 0 binds any free port. Raises :class:`ConfigError` on malformed text
    or a port outside 0..65535.
    """
    text = text.strip()
    if text.isdigit():
        text = f"127.0.0.1:{text}"
    return parse_host_port(text, what="--web")
