"""NatNet (docs/protocol.md section 6): byte vectors built from the layout, and fuzzing."""

from __future__ import annotations

import contextlib
import re

import numpy as np
import pytest
from facestream.protocol.errors import LocalProtocolError, RemoteProtocolError
from facestream.protocol.natnet import (
    NAT_FRAMEOFDATA,
    NAT_MODELDEF,
    NAT_SERVERINFO,
    MarkerSetDescription,
    decode_frame,
    decode_message,
    decode_model_def,
    decode_server_info,
    encode_frame,
    encode_message,
    encode_model_def,
    encode_server_info,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from protocol_spec_vectors import SPEC, stream_bytes

_BLOCK = re.compile(r"^```natnet-vector\n(.*?)^```", re.S | re.M)


def _vectors() -> dict[str, dict[str, str]]:
    out = {}
    for body in _BLOCK.findall(SPEC.read_text(encoding="utf-8")):
        vec = {}
        for line in body.strip().splitlines():
            key, _, value = line.partition(":")
            vec[key.strip()] = value.strip()
        out[vec["name"]] = vec
    return out


VECTORS = _vectors()


def _version(vec: dict[str, str]) -> tuple[int, int]:
    major, minor = vec["version"].split()
    return int(major), int(minor)


@pytest.mark.parametrize("name", ["frame_3_1", "frame_4_1"])
def test_frame_vectors(name: str) -> None:
    vec = VECTORS[name]
    message_id, payload = decode_message(stream_bytes(vec["message"]))
    assert message_id == NAT_FRAMEOFDATA
    frame = decode_frame(payload, _version(vec))
    assert frame.frame_number == int(vec["frame_number"])
    assert frame.timestamp_s == float(vec["timestamp_s"])
    (set_name, xyz), = frame.marker_sets
    assert set_name == "Face"
    np.testing.assert_allclose(xyz, [[100, 200, 300], [-50, 0, 1500]], rtol=1e-6)
    assert frame.labeled_ids.tolist() == [0x10001, 0x10002]
    assert frame.occluded.tolist() == [False, True]
    np.testing.assert_allclose(frame.labeled_mm[0], [100, 200, 300], rtol=1e-6)
    assert np.all(np.isnan(frame.labeled_mm[1]))


def test_server_info_and_model_def_vectors() -> None:
    vec = VECTORS["server_info"]
    message_id, payload = decode_message(stream_bytes(vec["message"]))
    info = decode_server_info(payload)
    assert message_id == NAT_SERVERINFO and info.app_name == "Motive"
    assert info.natnet_version == tuple(int(v) for v in vec["natnet_version"].split())
    assert encode_message(NAT_SERVERINFO, encode_server_info(
        "Motive", info.app_version, info.natnet_version)) == stream_bytes(vec["message"])
    for name in ("modeldef_4_1", "modeldef_3_1"):
        vec = VECTORS[name]
        message_id, payload = decode_message(stream_bytes(vec["message"]))
        model = decode_model_def(payload, _version(vec))
        assert message_id == NAT_MODELDEF
        assert model.marker_sets == (MarkerSetDescription("Face", tuple(vec["labels"].split())),)
        assert model.complete == bool(int(vec["complete"]))


@pytest.mark.parametrize("name", ["modeldef_4_1_named", "modeldef_3_1_rigid_body"])
def test_model_def_names_labelled_markers(name: str) -> None:
    vec = VECTORS[name]
    message_id, payload = decode_message(stream_bytes(vec["message"]))
    model = decode_model_def(payload, _version(vec))
    assert message_id == NAT_MODELDEF and model.complete == bool(int(vec["complete"]))
    labels = tuple(vec["labels"].split())
    assert model.marker_sets == ((MarkerSetDescription("Face", labels),) if labels else ())
    named = [item.split("=") for item in vec["named"].split()]
    assert model.labeled_names == tuple((int(i, 16), n) for i, n in named)


def test_encoded_assets_are_named_by_their_marker_ids() -> None:
    payload = encode_model_def([MarkerSetDescription("all", ("A", "B"))], (4, 1),
                               [("Face", 3, ("A", "B"))])
    model = decode_model_def(payload, (4, 1))
    assert model.labeled_names == ((0x30001, "Face:A"), (0x30002, "Face:B"))
    with pytest.raises(LocalProtocolError):
        encode_model_def([], (3, 1), [("Face", 3, ("A",))])


@pytest.mark.parametrize("version", [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)])
def test_encoder_round_trip(version: tuple[int, int]) -> None:
    xyz = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    payload = encode_frame(9, 0.25, [("Face", xyz)],
                           [(0x10001, (1.0, 2.0, 3.0), False), (0x10002, (0, 0, 0), True)],
                           version)
    frame = decode_frame(payload, version)
    assert (frame.frame_number, frame.timestamp_s) == (9, 0.25)
    np.testing.assert_allclose(frame.marker_sets[0][1], xyz, rtol=1e-6)
    assert frame.occluded.tolist() == [False, True]
    sets = [MarkerSetDescription("Face", ("A", "B")), MarkerSetDescription("all", ("A", "B"))]
    assert decode_model_def(encode_model_def(sets, version), version).marker_sets == tuple(sets)


@pytest.mark.parametrize("name", ["frame_3_1", "frame_4_1"])
def test_suffix_params_recording_and_models_changed(name: str) -> None:
    """The vectors' last two bytes are the params (0); bit 0 recording, bit 1 models changed."""
    vec = VECTORS[name]
    payload = decode_message(stream_bytes(vec["message"]))[1]
    assert payload[-2:] == b"\x00\x00"
    got = {}
    for params in (0, 1, 2, 3):
        frame = decode_frame(payload[:-2] + bytes([params, 0]), _version(vec))
        got[params] = (frame.recording, frame.tracked_models_changed)
    assert got == {0: (False, False), 1: (True, False), 2: (False, True), 3: (True, True)}
    again = decode_frame(encode_frame(1, 0.0, [], [], _version(vec), recording=True,
                                      models_changed=True), _version(vec))
    assert (again.recording, again.tracked_models_changed) == (True, True)


def test_truncation_is_a_remote_error() -> None:
    payload = decode_message(stream_bytes(VECTORS["frame_4_1"]["message"]))[1]
    for cut in range(len(payload)):
        with pytest.raises(RemoteProtocolError):
            decode_frame(payload[:cut], (4, 1))
    with pytest.raises(RemoteProtocolError):
        decode_frame(payload, (2, 9))


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300), st.sampled_from([(3, 0), (3, 1), (4, 0), (4, 1)]))
def test_fuzz_never_raises_anything_else(data: bytes, version: tuple[int, int]) -> None:
    for decode in (
        lambda: decode_message(data),
        lambda: decode_frame(data, version),
        lambda: decode_model_def(data, version),
        lambda: decode_server_info(data),
    ):
        with contextlib.suppress(RemoteProtocolError):
            decode()


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_fuzz_mutated_frames(data: st.DataObject) -> None:
    name = data.draw(st.sampled_from(["frame_3_1", "frame_4_1"]))
    vec = VECTORS[name]
    payload = bytearray(decode_message(stream_bytes(vec["message"]))[1])
    for _ in range(data.draw(st.integers(1, 4))):
        payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    with contextlib.suppress(RemoteProtocolError):
        decode_frame(bytes(payload), _version(vec))
