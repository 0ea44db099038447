"""NatNetSource on what a lab network does: reordered datagrams; Motive's occluded zeros."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.natnet import (
    NAT_FRAMEOFDATA,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    MarkerSetDescription,
    decode_message,
    encode_frame,
    encode_message,
    encode_model_def,
    encode_server_info,
)
from facestream.service.config import ConfigError
from facestream.service.natnet_source import NatNetSource, parse_natnet_url

VERSION = (4, 1)


class _Handler:
    def __init__(self) -> None:
        self.keys: list[str] = []
        self.states: list[str] = []
        self.runs: list[object] = []

    def on_runs(self, key, runs, receive_ns) -> None:
        self.keys.append(key)
        self.runs.extend(runs)

    def on_source_state(self, source, text) -> None:
        self.states.append(text)


def _source(layout) -> tuple[NatNetSource, _Handler]:
    handler = _Handler()
    src = NatNetSource("natnet://127.0.0.1", handler, layout, needed={})
    info = encode_server_info("Motive", (3, 1, 0, 0), (4, 1, 0, 0))
    src.on_datagram(encode_message(NAT_SERVERINFO, info), 0)
    definition = encode_model_def([MarkerSetDescription("Face", tuple(layout.names))], VERSION)
    src.on_datagram(encode_message(NAT_MODELDEF, definition), 0)
    return src, handler


def _frame(number: int, xyz: np.ndarray) -> bytes:
    return encode_message(
        NAT_FRAMEOFDATA, encode_frame(number, number / 120, [("Face", xyz)], [], VERSION)
    )


def test_a_reordered_datagram_is_a_late_frame_not_a_restart(model) -> None:
    src, handler = _source(model.layout)
    rest = np.asarray(model.layout.rest_positions_mm)
    for number in (100, 101, 103, 102, 104, 105):  # 102 came after 103
        src.on_datagram(_frame(number, rest), 0)
    assert set(handler.keys) == {"natnet 127.0.0.1:1510"}
    assert not [s for s in handler.states if "restarted" in s]
    # A real restart (the counter back to the start) is still one.
    src.on_datagram(_frame(1, rest), 0)
    assert handler.keys[-1] == "natnet 127.0.0.1:1510 #1"
    assert [s for s in handler.states if "restarted at 1 (was 105)" in s]


def test_an_all_zero_marker_set_position_is_occluded(model) -> None:
    src, handler = _source(model.layout)
    xyz = np.array(model.layout.rest_positions_mm, dtype=np.float64)
    xyz[0] = 0.0  # Motive's occluded marker in the marker-set section
    src.on_datagram(_frame(1, xyz), 0)
    (run,) = handler.runs
    positions = run.positions_mm[0]
    column = list(run.marker_ids).index(model.layout.ids[0])
    assert np.isnan(positions[column]).all()
    assert np.isfinite(np.delete(positions, column, axis=0)).all()


@pytest.mark.parametrize(
    ("query", "message"),
    [
        ("mode=multicast&group=lab-mocap", "group='lab-mocap' is not an IPv4 multicast"),
        ("mode=multicast&group=127.0.0.2", "group='127.0.0.2' is not an IPv4 multicast"),
        ("local=mocap-pc", "local='mocap-pc' is not an IPv4 address"),
    ],
)
def test_a_group_or_local_that_is_no_address_is_a_config_error(query, message) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_natnet_url(f"natnet://127.0.0.1?{query}")


class _CommandSocket:
    """The source's command socket: notes each request (the answers are 'lost')."""

    def __init__(self) -> None:
        self.sent: list[int] = []

    def sendto(self, data: bytes, addr) -> None:
        self.sent.append(decode_message(data)[0])

    def close(self) -> None: ...


def test_a_lost_model_definition_answer_is_asked_for_again(model) -> None:
    src, handler = _source(model.layout)
    command = _CommandSocket()
    src._command = command  # type: ignore[assignment]
    rest = np.asarray(model.layout.rest_positions_mm)
    changed = encode_frame(2, 2 / 120, [("Face", rest)], [], VERSION, models_changed=True)
    src.on_datagram(encode_message(NAT_FRAMEOFDATA, changed), 0)  # Motive: models changed
    for number in range(3, 3 + 120 * 5):  # 5 s of frames; every answer lost
        src.on_datagram(_frame(number, rest), 0)
    assert command.sent.count(NAT_REQUEST_MODELDEF) >= 10  # twice a second, not once


def test_datagrams_from_another_host_are_not_read(model) -> None:
    from facestream.service.natnet_source import _Endpoint

    src, handler = _source(model.layout)
    src.server_ips = frozenset({"127.0.0.1"})  # what run() resolves the server to
    endpoint = _Endpoint(src)
    rest = np.asarray(model.layout.rest_positions_mm)
    endpoint.datagram_received(_frame(100, rest), ("127.0.0.1", 1511))
    # A second Motive on the same multicast group: its take and its server info.
    endpoint.datagram_received(_frame(5000, rest + 300.0), ("127.0.0.2", 1511))
    info = encode_server_info("Motive", (2, 3, 0, 0), (3, 0, 0, 0))
    endpoint.datagram_received(encode_message(NAT_SERVERINFO, info), ("127.0.0.2", 1511))
    assert len(handler.runs) == 1
    assert src.version == VERSION or src.version[:2] == (4, 1)
    assert src.foreign_datagrams == 2
    assert [s for s in handler.states if "ignored, not from Motive" in s]
