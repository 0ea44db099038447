"""The web console's WebSocket messages (docs/protocol.md section 5)."""

from __future__ import annotations

import contextlib
import math
import re
import struct

import numpy as np
import pytest
from facestream.protocol.console_frames import (
    CONSOLE_HEADER_SIZE,
    CONSOLE_VERSION,
    FILLED,
    HELD,
    MEASURED,
    ConsoleFrame,
    ConsoleFrameEncoder,
    ConsoleHealth,
    ConsoleInfo,
    ConsoleMesh,
    decode_console_message,
    encode_console_frame,
    encode_console_health,
    encode_console_info,
    encode_console_mesh,
)
from facestream.protocol.errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from hypothesis import given, settings
from hypothesis import strategies as st
from protocol_spec_vectors import SPEC, floats

_BLOCK = re.compile(r"^```console-vector\n(.*?)^```", re.S | re.M)


_HEADER = "<4sBBHqqIIHHf"  # docs/protocol.md section 5, written out here independently


def _vectors() -> list[dict[str, list[str]]]:
    out = []
    for body in _BLOCK.findall(SPEC.read_text(encoding="utf-8")):
        vec: dict[str, list[str]] = {}
        for line in body.strip().splitlines():
            key, _, value = line.partition(":")
            vec.setdefault(key.strip(), []).append(value.strip())
        out.append(vec)
    return out


def _vector(name: str) -> dict[str, list[str]]:
    (vec,) = [v for v in _vectors() if v["name"][0] == name]
    return vec


def test_the_spec_has_the_console_vectors() -> None:
    assert [v["name"][0] for v in _vectors()] == [
        "frame_two_markers",
        "mesh_two_triangles",
        "health_two_values",
    ]


def test_spec_frame_vector_is_the_documented_layout() -> None:
    # Assembled field by field from the table, not by the encoder under test.
    vec = _vector("frame_two_markers")
    header = struct.pack(_HEADER, b"FSWC", 3, 1, 2, 7, 1000, 257, 0, 2, 2, 0.25)
    body = (
        struct.pack("<2d", 10, 0.5)
        + struct.pack("<6f", 1, 2, 3, 4, 5, 6)
        + struct.pack("<6f", 0.5, -1, 2, 0, 0, 0.25)
        + bytes([0, 1])
    )
    assert (header + body).hex() == vec["message"][0]
    assert CONSOLE_VERSION == 3


def test_spec_health_vector() -> None:
    vec = _vector("health_two_values")
    health = floats(vec["health"][0])
    data = bytes.fromhex(vec["message"][0])
    assert (
        struct.pack(_HEADER, b"FSWC", 3, 4, 2, 0, 0, 0, 0, 0, 0, 0.0) + struct.pack("<2d", *health)
        == data
    )
    assert encode_console_health(health) == data
    decoded = decode_console_message(data)
    assert isinstance(decoded, ConsoleHealth)
    assert decoded.health.tolist() == health
    with pytest.raises(RemoteProtocolError, match="HEALTH of 55 bytes") as info:
        decode_console_message(data[:-1])
    assert info.value.reason is CorruptReason.LENGTH


@pytest.mark.parametrize("version", [1, 2])
def test_an_older_version_is_refused(version: int) -> None:
    data = bytearray(bytes.fromhex(_vector("frame_two_markers")["message"][0]))
    data[4] = version
    with pytest.raises(RemoteProtocolError, match=f"version {version} is not 3") as info:
        decode_console_message(bytes(data))
    assert info.value.reason is CorruptReason.VERSION


def test_spec_mesh_vector() -> None:
    vec = _vector("mesh_two_triangles")
    faces = np.array([int(t) for t in vec["faces"][0].split()]).reshape(-1, 3)
    rest = np.array([floats(r) for r in vec["rest"]])
    weights = np.array([floats(w) for w in vec["weights"]])
    data = bytes.fromhex(vec["message"][0])
    # Assembled field by field from the table: v at 24, f at 28, k at 34.
    header = struct.pack(_HEADER, b"FSWC", 3, 3, 0, 0, 0, 4, 2, 0, 2, 0.0)
    body = (
        struct.pack("<6I", *faces.ravel())
        + struct.pack("<12f", *rest.ravel())
        + struct.pack("<8f", *weights.ravel())
    )
    assert header + body == data
    assert encode_console_mesh(faces, rest, weights) == data
    mesh = decode_console_message(data)
    assert isinstance(mesh, ConsoleMesh)
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_array_equal(mesh.rest_mm, rest)
    np.testing.assert_array_equal(mesh.weights, weights)
    # A frame's vertices: rest + weights @ regions.
    regions = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]
    np.testing.assert_allclose(mesh.vertices_mm(regions), rest + weights @ np.array(regions))
    with pytest.raises(RemoteProtocolError) as info:
        decode_console_message(data[:-1])
    assert info.value.reason is CorruptReason.LENGTH
    bad = bytearray(data)
    bad[40 + 4 * 5] = 4  # the last triangle's last index: beyond the 4 vertices
    with pytest.raises(RemoteProtocolError, match="vertex index 4 beyond its 4") as info:
        decode_console_message(bytes(bad))
    assert info.value.reason is CorruptReason.FORMAT


def test_the_mesh_encoder_rejects_what_a_page_could_not_blend() -> None:
    rest = np.zeros((3, 3))
    with pytest.raises(LocalProtocolError, match=r"weights have shape \(2, 1\)"):
        encode_console_mesh([[0, 1, 2]], rest, np.zeros((2, 1)))
    with pytest.raises(LocalProtocolError, match="indices must be in 0..2"):
        encode_console_mesh([[0, 1, 3]], rest, np.zeros((3, 1)))


def test_spec_frame_vector_encodes_and_decodes() -> None:
    vec = _vector("frame_two_markers")
    markers = [floats(m) for m in vec["marker"]]
    regions = [floats(r) for r in vec["region"]]
    states = [int(s) for s in vec["states"][0].split()]
    health = floats(vec["health"][0])
    data = encode_console_frame(
        int(vec["frame_number"][0]),
        int(vec["device_time_us"][0]),
        int(vec["flags"][0]),
        markers,
        states,
        health,
        head_rms_mm=float(vec["head_rms_mm"][0]),
        regions_mm=regions,
    )
    assert data.hex() == vec["message"][0]
    frame = decode_console_message(bytes.fromhex(vec["message"][0]))
    assert isinstance(frame, ConsoleFrame)
    assert frame.frame_number == 7 and frame.device_time_us == 1000 and frame.flags == 257
    assert frame.head_rms_mm == 0.25
    np.testing.assert_array_equal(frame.markers_mm, markers)
    np.testing.assert_array_equal(frame.health, health)
    np.testing.assert_array_equal(frame.regions_mm, regions)
    assert frame.states.tolist() == states


def test_round_trip_with_nan_rms() -> None:
    rng = np.random.default_rng(0)
    markers = rng.normal(size=(57, 3)) * 50
    data = encode_console_frame(
        2**40, -5, 0xFFFFFFFF, markers, [MEASURED, FILLED, HELD], np.arange(12.0)
    )
    assert len(data) == CONSOLE_HEADER_SIZE + 8 * 12 + 12 * 57 + 13 * 3
    frame = decode_console_message(data)
    assert isinstance(frame, ConsoleFrame)
    assert frame.frame_number == 2**40 and frame.flags == 0xFFFFFFFF
    assert math.isnan(frame.head_rms_mm)
    assert frame.regions_mm.shape == (3, 3) and np.isnan(frame.regions_mm).all()
    np.testing.assert_allclose(frame.markers_mm, markers, rtol=1e-6)
    assert frame.states.tolist() == [0, 1, 2]


def test_info_round_trip() -> None:
    info = ConsoleInfo(("frames_in", "dropped:osc"), {"model_id": "m1", "has_mesh": False})
    assert decode_console_message(encode_console_info(info)) == info


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"FSWC", CorruptReason.LENGTH),
        (b"XXXX" + bytes(36), CorruptReason.SYNC),
        (b"FSWC\x04\x01" + bytes(34), CorruptReason.VERSION),
        (b"FSWC\x03\x07" + bytes(34), CorruptReason.TYPE),
        (b"FSWC\x03\x01" + bytes(34) + b"x", CorruptReason.LENGTH),
        (b"FSWC\x03\x04\x01\x00" + bytes(32) + bytes(7), CorruptReason.LENGTH),
        (b"FSWC\x03\x03" + bytes(18) + b"\x01" + bytes(15), CorruptReason.LENGTH),
        (
            struct.pack(_HEADER, b"FSWC", 3, 2, 0, 0, 0, 2, 0, 0, 0, 0.0) + b"[]",
            CorruptReason.FORMAT,
        ),
        (
            struct.pack(_HEADER, b"FSWC", 3, 1, 0, 0, 0, 0, 0, 0, 1, 0.0) + bytes(12) + b"\x03",
            CorruptReason.TYPE,
        ),
    ],
)
def test_corrupt_messages_are_remote_errors(data: bytes, reason: CorruptReason) -> None:
    with pytest.raises(RemoteProtocolError) as info:
        decode_console_message(data)
    assert info.value.reason is reason


def test_encoder_rejects_bad_fields() -> None:
    with pytest.raises(LocalProtocolError):
        encode_console_frame(0, 0, 0, [[0, 0, 0]], [3])
    with pytest.raises(LocalProtocolError):
        encode_console_frame(0, 0, -1, [[0, 0, 0]], [0])
    with pytest.raises(LocalProtocolError, match=r"regions_mm has shape \(1, 3\); the 2 states"):
        encode_console_frame(0, 0, 0, [[0, 0, 0]], [0, 0], regions_mm=[[1, 2, 3]])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_decoder_raises_only_remote_errors_on_any_bytes(data: bytes) -> None:
    with contextlib.suppress(RemoteProtocolError):
        decode_console_message(data)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=120))
def test_decoder_raises_only_remote_errors_after_a_valid_header(tail: bytes) -> None:
    header = encode_console_frame(1, 2, 3, [[1, 2, 3]], [0], [1.0])[:CONSOLE_HEADER_SIZE]
    for kind in (b"\x01", b"\x02", b"\x03", b"\x04"):
        with contextlib.suppress(RemoteProtocolError):
            decode_console_message(header[:5] + kind + header[6:] + tail)


def test_an_encoder_reused_for_many_frames_gives_each_frame_its_own_bytes() -> None:
    # The server encodes every frame into one buffer: each message must be the
    # one-off encoder's bytes of that frame, unchanged by the frames after it.
    rng = np.random.default_rng(1)
    encoder = ConsoleFrameEncoder(57, 4, 3)
    sent = []
    for i in range(5):
        health = rng.normal(size=3)
        if i % 2 == 0:  # the health values change less often than the frames
            encoder.set_health(health)
            last_health = health
        markers = rng.normal(size=(57, 3)) * 40
        regions = rng.normal(size=(4, 3))
        states = np.array([MEASURED, FILLED, HELD, MEASURED]) if i != 3 else [HELD] * 4
        rms = float(rng.uniform()) if i != 1 else math.nan
        args = (1000 + i, 8333 * i, 256 * i + 1, markers, states)
        message = encoder.encode(*args, rms, regions)
        sent.append((message, args, rms, regions, last_health))
    for message, args, rms, regions, health in sent:
        assert message == encode_console_frame(*args, health, rms, regions)


def test_a_boolean_mask_encodes_as_filled_where_true() -> None:
    encoder = ConsoleFrameEncoder(1, 3, 0)
    data = encoder.encode(1, 2, 3, [[1.0, 2.0, 3.0]], np.array([False, True, True]))
    frame = decode_console_message(data)
    assert isinstance(frame, ConsoleFrame)
    assert frame.states.tolist() == [MEASURED, FILLED, FILLED]
    assert np.isnan(frame.regions_mm).all()  # no regions given: NaN, as the one-off encoder


def test_the_encoder_refuses_another_shape_than_its_own() -> None:
    encoder = ConsoleFrameEncoder(2, 1, 2)
    with pytest.raises(LocalProtocolError, match=r"markers_mm has shape \(3,\); this encoder"):
        encoder.encode(0, 0, 0, [1.0, 2.0, 3.0], [0])  # would broadcast into (2, 3)
    with pytest.raises(LocalProtocolError, match="2 states; this encoder sends 1"):
        encoder.encode(0, 0, 0, np.zeros((2, 3)), [0, 0])
    with pytest.raises(LocalProtocolError, match="3 health values; this encoder sends 2"):
        encoder.set_health([1.0, 2.0, 3.0])
    with pytest.raises(LocalProtocolError, match="frame number or device time out of range"):
        encoder.encode(2**63, 0, 0, np.zeros((2, 3)), [0])
    with pytest.raises(LocalProtocolError, match="at most 65535"):
        ConsoleFrameEncoder(65536, 1, 0)
