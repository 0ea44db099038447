"""OptiTrack Motive as a source: ``--source natnet://SERVER[:PORT]?...``.

Options: ``local=ADDR`` (the interface to use, default 127.0.0.1),
``mode=unicast|multicast`` (default unicast), ``data_port=`` (1511; the
multicast data port), ``group=`` (239.255.42.99), ``up=z|y`` (Motive's up
axis; ``y`` turns Y-up into the Z-up frame the layouts use) and
``label_map=PATH``. ``PORT`` is Motive's command port, 1510 by default.

Two asyncio datagram endpoints, no threads: the command endpoint sends
``NAT_CONNECT`` and reads ``NAT_SERVERINFO`` (the NatNet version decides the
frame layout), then asks for the model definition (``NAT_REQUEST_MODELDEF``)
and matches the marker sets' labels (``Set:Label``) to the model's layout
like the C3D loader. Frames (``NAT_FRAMEOFDATA``, parsed by
:mod:`facestream.protocol.natnet`, metres to mm) arrive on the command
endpoint in unicast and on the data endpoint (joined to the group) in
multicast; in unicast a ``NAT_KEEPALIVE`` goes to the command port every
0.5 s to keep the stream coming. A frame whose marker sets no longer fit the
model definition is held back and the definition asked for again; the change is reported. When
Motive stops answering, the source says so and connects again with capped
backoff.
"""

from __future__ import annotations

import asyncio
import ipaddress
import math
import socket
import struct
import time
import urllib.parse
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from facestream.calibration.c3d_io import RecordingError
from facestream.calibration.layout import Layout
from facestream.calibration.marker_units import unit_warning
from facestream.calibration.recording_labels import load_label_map
from facestream.protocol.errors import CorruptReason, RemoteProtocolError
from facestream.protocol.natnet import (
    COMMAND_PORT,
    DATA_PORT,
    MULTICAST_GROUP,
    NAT_CONNECT,
    NAT_FRAMEOFDATA,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    ModelDef,
    NatNetFrame,
    decode_frame,
    decode_message,
    decode_model_def,
    decode_server_info,
    encode_message,
)
from facestream.service.config import ConfigError, ServeError, parse_host_port
from facestream.service.labelled_sources import (
    LabelMapping,
    RunHandler,
    SourceCounts,
    describe_label_change,
)
from facestream.service.pipeline import ArrayRun
from facestream.service.status import ServerStats
from numpy.typing import NDArray

__all__ = ["NatNetOptions", "NatNetSource", "parse_natnet_url"]

_MAX_HELD = 600  # frames kept until the first model definition (5 s at 120 Hz)
_SILENCE_S = 2.0  # no frame for this long: Motive is gone (or not streaming)
# A frame number more than this below the last one, or back at the start of
# the count, is Motive restarting; less is a datagram reordered on the way
# (on a LAN by a few datagrams at most).
REORDER_WINDOW_FRAMES = 16
_MODELDEF_RETRY_FRAMES = 60  # frames without a model definition between two requests
NAT_KEEPALIVE = 10


@dataclass(frozen=True)
class NatNetOptions:
    """A parsed ``natnet://`` URL (see the module docstring)."""

    server: str
    command_port: int = COMMAND_PORT
    local: str = "127.0.0.1"
    mode: str = "unicast"
    data_port: int = DATA_PORT
    group: str = MULTICAST_GROUP
    up: str = "z"
    label_map: str = ""


def parse_natnet_url(text: str) -> NatNetOptions:
    """Parse ``natnet://SERVER[:PORT]?local=&mode=&data_port=&group=&up=&label_map=``.

    Raises
    ------
    ConfigError
        A bad port, mode, axis or unknown option.
    """
    body, _, query_text = text.partition("://")[2].partition("?")
    query = dict(urllib.parse.parse_qsl(query_text, keep_blank_values=True))
    body = body or "127.0.0.1"
    if ":" not in body.rsplit("]", 1)[-1]:
        body = f"{body}:{COMMAND_PORT}"
    server, port = parse_host_port(body, what=f"source {text!r}")
    unknown = sorted(set(query) - {"local", "mode", "data_port", "group", "up", "label_map"})
    if unknown:
        raise ConfigError(f"source {text!r}: unknown option(s) {', '.join(unknown)}")
    mode = query.get("mode", "unicast")
    if mode not in ("unicast", "multicast"):
        raise ConfigError(f"source {text!r}: mode={mode!r} (unicast or multicast)")
    up = query.get("up", "z").lower()
    if up not in ("y", "z"):
        raise ConfigError(f"source {text!r}: up={up!r} (y or z)")
    try:
        data_port = int(query.get("data_port", DATA_PORT))
    except ValueError:
        data_port = -1
    if not 0 <= data_port <= 65535:
        raise ConfigError(f"source {text!r}: data_port={query['data_port']!r}")
    local = query.get("local", "127.0.0.1")
    group = query.get("group", MULTICAST_GROUP)
    try:
        ipaddress.IPv4Address(local)
    except ValueError:
        raise ConfigError(
            f"source {text!r}: local={local!r} is not an IPv4 address (this machine's "
            "address on the network Motive streams to, e.g. 127.0.0.1)"
        ) from None
    try:
        multicast = ipaddress.IPv4Address(group).is_multicast
    except ValueError:
        multicast = False
    if not multicast:
        raise ConfigError(
            f"source {text!r}: group={group!r} is not an IPv4 multicast address "
            f"(Motive's default is {MULTICAST_GROUP})"
        )
    return NatNetOptions(server, port, local, mode, data_port, group, up,
                         query.get("label_map", ""))


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, source: NatNetSource) -> None:
        self.source = source

    def datagram_received(self, data: bytes, addr: Any) -> None:
        source = self.source
        allowed = source.server_ips
        if allowed is not None and addr[0] not in allowed:
            source.on_foreign_datagram(addr)
            return
        source.on_datagram(data, time.perf_counter_ns())


class NatNetSource(SourceCounts):
    """Stream Motive's marker sets into the ingest (parameters as :class:`QtmSource`).

    ``on_capture`` is told when the *recording* bit of Motive's frames changes.
    """

    kind = "natnet"

    def __init__(self, text: str, handler: RunHandler, layout: Layout, *,
                 needed: Mapping[str, Sequence[int]],
                 reconnect_min_s: float = 0.1, reconnect_max_s: float = 5.0,
                 on_capture: Callable[[bool], None] | None = None,
                 stats: ServerStats | None = None) -> None:
        self.text = text
        self.stats = stats if stats is not None else ServerStats()
        self.on_capture = on_capture
        self.recording: bool | None = None  # Motive's recording bit, once a frame said
        self.options = parse_natnet_url(text)
        self.name = f"natnet {self.options.server}:{self.options.command_port}"
        self.handler = handler
        self.layout = layout
        self.needed = needed
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.label_map = load_label_map(self.options.label_map) if self.options.label_map else {}
        self.version: tuple[int, int] | None = None
        self.mapping: LabelMapping | None = None
        self.set_sizes: tuple[int, ...] = ()
        self._set_names: tuple[str, ...] = ()
        # Labelled-marker mode: the model definition's ids, sorted, and their order.
        self._labeled_sorted: NDArray[np.int64] | None = None
        self._labeled_order: NDArray[np.intp] | None = None
        self._before_model: list[tuple[bytes, int]] = []
        self._stale = False
        self._check_units = True
        self._epoch = 0
        self._frames_waiting_models = 0  # frames since the last model-definition request
        # The Motive host's addresses (set by run()); datagrams from others on
        # the port or the multicast group (another Motive in the lab) are not read.
        self.server_ips: frozenset[str] | None = None
        self.connects = 0
        self.relabels = 0
        self._last_rx = 0.0
        self._last_frame = 0
        self._command: asyncio.DatagramTransport | None = None

    def _state(self, text: str) -> None:
        self.handler.on_source_state(self.name, f"{self.name}: {text}")

    def _send(self, message_id: int, payload: bytes = b"") -> None:
        if self._command is not None:
            self._command.sendto(encode_message(message_id, payload),
                                 (self.options.server, self.options.command_port))

    def on_foreign_datagram(self, addr: Any) -> None:
        """A datagram from a host that is not the Motive server: counted, said now and then."""
        n = self.count_foreign()
        if n == 1 or n % 1000 == 0:
            self._state(f"datagram from {addr[0]}:{addr[1]} ignored, not from Motive at "
                        f"{self.options.server} ({n} so far)")

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        opts = self.options
        try:
            found = await loop.getaddrinfo(opts.server, None, family=socket.AF_INET)
            self.server_ips = frozenset(str(info[4][0]) for info in found)
        except OSError as exc:
            raise ServeError(f"{self.name}: cannot resolve {opts.server} "
                             f"({exc.strerror or exc})") from None
        try:
            self._command, _ = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self), local_addr=(opts.local, 0)
            )
        except OSError as exc:
            raise ServeError(f"{self.name}: cannot open the command socket on {opts.local} "
                             f"({exc.strerror or exc})") from None
        data: asyncio.DatagramTransport | None = None
        if opts.mode == "multicast":
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(("", opts.data_port))
                mreq = struct.pack(
                    "4s4s", socket.inet_aton(opts.group), socket.inet_aton(opts.local)
                )
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
                data, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self), sock=sock)
            except OSError as exc:
                sock.close()
                self._command.close()
                raise ServeError(
                    f"{self.name}: cannot join {opts.group} port {opts.data_port} on "
                    f"{opts.local} ({exc.strerror or exc})"
                ) from None
        try:
            delay = self.reconnect_min_s
            while True:
                if time.monotonic() - self._last_rx > _SILENCE_S:
                    if self.version is not None:
                        self._state(f"no answer from Motive; connecting again in {delay:g} s")
                        self.version = None
                    self.connects += 1
                    self._send(NAT_CONNECT)
                    await asyncio.sleep(delay)
                    delay = min(delay * 2, self.reconnect_max_s)
                else:
                    delay = self.reconnect_min_s
                    if opts.mode == "unicast":  # Motive streams unicast to clients that keep alive
                        self._send(NAT_KEEPALIVE)
                    await asyncio.sleep(0.5)
        finally:
            self._command.close()
            if data is not None:
                data.close()
            # Stopped: frames still waiting for a model definition never go out.
            self.count_held_back(len(self._before_model))
            self._before_model = []

    def _ask_again_for_models(self) -> None:
        # The request and its answer are UDP datagrams: one lost answer must
        # not hold the face back for the session. Ask again twice a second.
        self._frames_waiting_models += 1
        if self._frames_waiting_models % _MODELDEF_RETRY_FRAMES == 0:
            self._send(NAT_REQUEST_MODELDEF)

    def on_datagram(self, datagram: bytes, receive_ns: int) -> None:
        try:
            message_id, payload = decode_message(datagram)
            if message_id == NAT_FRAMEOFDATA:
                self._on_frame(payload, receive_ns)
            elif message_id == NAT_SERVERINFO:
                info = decode_server_info(payload)
                self.version = (info.natnet_version[0], info.natnet_version[1])
                self._last_rx = time.monotonic()
                self._state(f"connected to {info.app_name} "
                            f"{'.'.join(map(str, info.app_version))}, NatNet "
                            f"{'.'.join(map(str, info.natnet_version))}")
                self._send(NAT_REQUEST_MODELDEF)
            elif message_id == NAT_MODELDEF and self.version is not None:
                self._on_model_def(decode_model_def(payload, self.version))
        except RemoteProtocolError as exc:
            n = self.count_corrupt(exc.reason, str(exc))
            if n == 1 or n % 1000 == 0:
                self._state(f"corrupt NatNet message ({n} so far): {exc}")
        except RecordingError as exc:  # a label map that does not fit
            self._state(f"cannot match Motive's labels: {exc}")
        except Exception as exc:  # a bug here must cost this datagram, never the endpoint
            what = f"NatNet message not read: {type(exc).__name__}: {exc}"
            n = self.count_corrupt(CorruptReason.FORMAT, what)
            if n == 1 or n % 1000 == 0:
                self._state(f"NatNet message not read ({n} so far): "
                            f"{type(exc).__name__}: {exc}")

    def _on_model_def(self, model: ModelDef) -> None:
        sets = [ms for ms in model.marker_sets if ms.name.lower() != "all"]
        mapping = LabelMapping([f"{ms.name}:{lab}" for ms in sets for lab in ms.labels],
                               self.layout, self.label_map, source=self.name)
        what = "marker sets"
        self._labeled_order = self._labeled_sorted = None
        if model.labeled_names:
            # The labelled markers of Motive's rigid bodies and assets, by id: used
            # when they name more of the model's markers than the marker sets do.
            ids = np.array([i for i, _ in model.labeled_names], dtype=np.int64)
            try:
                labeled: LabelMapping | None = LabelMapping(
                    [n for _, n in model.labeled_names], self.layout, self.label_map,
                    source=self.name)
            except RecordingError:  # a label map written for the marker sets: use those
                labeled = None
            if labeled is not None and (
                    self._needed_matched(labeled) > self._needed_matched(mapping)):
                mapping, what = labeled, "labelled markers"
                self._labeled_order = np.argsort(ids, kind="stable")
                self._labeled_sorted = ids[self._labeled_order]
        old = self.mapping
        if old is not None and old.labels != mapping.labels:
            self.relabels += 1
            self._state(f"LABELS CHANGED after frame {self._last_frame}: "
                        f"{describe_label_change(old.labels, mapping.labels)}")
        self.mapping = mapping
        self._stale = False
        self._frames_waiting_models = 0
        self._check_units = True
        self.set_sizes = tuple(len(ms.labels) for ms in sets)
        self._set_names = tuple(ms.name for ms in sets)
        text = f"{mapping.report('Motive', self.needed)} (from its {what})"
        if not model.complete:
            text += "; some descriptions were not read (NatNet < 4.1 cannot skip them)"
        self._state(text)
        # Frames that came before the first definition go out now if they fit it.
        held, self._before_model = self._before_model, []
        for payload, receive_ns in held:
            self._on_frame(payload, receive_ns)

    def _needed_matched(self, mapping: LabelMapping) -> tuple[int, int]:
        """How many needed markers, then how many markers, a mapping matches."""
        needed = {i for ids in self.needed.values() for i in ids}
        return len(needed.intersection(mapping.ids)), len(mapping.ids)

    def _labeled_positions(self, frame: NatNetFrame) -> NDArray[np.float64]:
        """The frame's labelled markers in model-definition order (NaN: absent or occluded)."""
        assert self._labeled_sorted is not None and self._labeled_order is not None
        known = self._labeled_sorted
        out = np.full((known.size, 3), np.nan)
        at = np.searchsorted(known, frame.labeled_ids)
        ok = at < known.size
        ok[ok] = known[at[ok]] == frame.labeled_ids[ok]
        out[self._labeled_order[at[ok]]] = frame.labeled_mm[ok]
        return out

    def _on_frame(self, payload: bytes, receive_ns: int) -> None:
        if self.version is None:
            return
        frame = decode_frame(payload, self.version)
        self._last_rx = time.monotonic()
        if frame.recording != self.recording:
            if self.recording is not None or frame.recording:
                self._state(f"Motive {'started' if frame.recording else 'stopped'} "
                            f"recording at frame {frame.frame_number}")
            self.recording = frame.recording
            if self.on_capture is not None:
                self.on_capture(frame.recording)
        mapping = self.mapping
        if frame.tracked_models_changed and not self._stale:
            self._stale = True
            self._state(f"Motive's models changed at frame {frame.frame_number}; frames held "
                        "back until the model definition is read again")
            self._send(NAT_REQUEST_MODELDEF)
        if self._stale:
            self.count_held_back()
            self._ask_again_for_models()
            return
        if mapping is None:  # before the first model definition: kept for it
            if len(self._before_model) < _MAX_HELD:
                self._before_model.append((payload, receive_ns))
            else:
                self.count_held_back()
            self._ask_again_for_models()
            return
        sets = [(n, xyz) for n, xyz in frame.marker_sets if n.lower() != "all"]
        if mapping is not None and self._labeled_sorted is not None:
            xyz = self._labeled_positions(frame)
        elif mapping is None or tuple(len(x) for _, x in sets) != self.set_sizes or tuple(
            n for n, _ in sets
        ) != self._set_names:
            n = self.count_held_back()
            if mapping is not None and n % 60 == 1:
                self._state(f"marker sets differ from the model definition; frames held back "
                            f"({n}); asking Motive again")
                self._send(NAT_REQUEST_MODELDEF)
            return
        else:
            xyz = np.concatenate([x for _, x in sets]) if sets else np.zeros((0, 3))
            # The marker-set section has no occluded flag: Motive writes an
            # occluded marker as (0, 0, 0), which is no face marker's place.
            zero: NDArray[np.bool_] = np.asarray(~xyz.any(axis=1), dtype=bool)
            if zero.any():
                xyz = np.where(zero[:, None], np.nan, xyz)
        if self.options.up == "y":
            xyz = np.stack([xyz[:, 0], -xyz[:, 2], xyz[:, 1]], axis=1)
        number = frame.frame_number
        if number < self._last_frame and (
            number < self._last_frame - REORDER_WINDOW_FRAMES or number <= REORDER_WINDOW_FRAMES
        ):
            # A restarted Motive: a new frame sequence, not thousands of late frames.
            self._epoch += 1
            self._state(f"Motive's frame counter restarted at {frame.frame_number} "
                        f"(was {self._last_frame})")
            self._last_frame = frame.frame_number
        elif frame.frame_number > self._last_frame:
            # A datagram a few frames late (reordered on the way) is passed on
            # as it is: the ingest's sequence tracker counts it late.
            self._last_frame = frame.frame_number
        if self._check_units:  # the first frame of each model definition
            self._check_units = False
            warning = unit_warning(xyz[mapping.columns])
            if warning:
                self._state(f"UNITS? {warning}")
        run = ArrayRun(
            mapping.ids,
            np.array([frame.frame_number], dtype=np.int64),
            np.array([_device_time_us(frame.timestamp_s)], dtype=np.int64),
            xyz[mapping.columns][None],
        )
        key = self.name if not self._epoch else f"{self.name} #{self._epoch}"
        self.handler.on_runs(key, (run,), receive_ns)


def _device_time_us(timestamp_s: float) -> int:
    """Motive's timestamp in µs (0 for a value no clock gives: NaN, negative, centuries)."""
    if not (math.isfinite(timestamp_s) and 0 <= timestamp_s < 1e10):
        return 0
    return round(timestamp_s * 1e6)
