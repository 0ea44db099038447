"""Live Link Face packets, decoded with a struct layout written here from the spec."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.livelink import LiveLinkFaceEncoder
from protocol_spec_vectors import stream_bytes

SPEC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def _vector(name: str) -> dict[str, str]:
    for body in re.findall(r"^```livelink-vector\n(.*?)^```", SPEC.read_text(), re.S | re.M):
        vec = dict(
            (k.strip(), v.strip()) for k, _, v in (ln.partition(":") for ln in body.splitlines())
        )
        if vec.get("name") == name:
            return vec
    raise KeyError(name)


def _decode(packet: bytes) -> dict[str, object]:
    """The layout of docs/protocol.md section 8, independently of the encoder."""
    (version,) = struct.unpack_from(">B", packet, 0)
    (n_dev,) = struct.unpack_from(">i", packet, 1)
    device = packet[5 : 5 + n_dev].decode("ascii")
    pos = 5 + n_dev
    (n_subj,) = struct.unpack_from(">i", packet, pos)
    subject = packet[pos + 4 : pos + 4 + n_subj].decode("ascii")
    pos += 4 + n_subj
    frame, sub, num, den, count = struct.unpack_from(">ifiiB", packet, pos)
    pos += 17
    values = struct.unpack_from(f">{count}f", packet, pos)
    assert pos + 4 * count == len(packet)
    return dict(version=version, device=device, subject=subject, frame=frame, sub=sub,
                rate=(num, den), values=values)


def test_vector_of_the_spec_and_its_decoding() -> None:
    vec = _vector("two_weights")
    num, den = (int(x) for x in vec["rate"].split())
    enc = LiveLinkFaceEncoder(vec["device_id"], vec["subject_name"], num, den)
    weights = np.zeros((1, 52))
    pairs = vec["weights"].split()
    for index, value in zip(pairs[::2], pairs[1::2], strict=True):
        weights[0, int(index)] = float(value)
    (packet,) = enc.encode_batch(weights, times_s=[float(vec["time_s"])])
    assert packet == stream_bytes(vec["packet"])
    got = _decode(packet)
    assert got["version"] == 6 and got["device"] == "dev" and got["subject"] == "face"
    assert got["frame"] == 3600 * 120 + 60 and got["sub"] == pytest.approx(0.25, abs=1e-3)
    assert got["rate"] == (120, 1)
    values = np.array(got["values"])
    assert len(values) == 61
    np.testing.assert_allclose(values[:52], weights[0], atol=1e-7)
    assert not values[52:].any()


def test_frame_numbers_count_at_the_rate_and_wrap_at_midnight() -> None:
    enc = LiveLinkFaceEncoder("facestream", "facestream", 60000, 1001)
    rng = np.random.default_rng(2)
    w = rng.random((3, 52))
    day = 86400.0 * 20000
    packets = enc.encode_batch(w, times_s=[day + 10.0, day + 10.0 + 1001 / 60000, day + 86399.99])
    frames = [_decode(p)["frame"] for p in packets]
    assert frames[1] - frames[0] == 1  # 1001/60000 s is one frame at 59.94 Hz
    assert frames[2] < 86400 * 60
    np.testing.assert_allclose(np.array(_decode(packets[1])["values"][:52]), w[1], atol=1e-6)


def test_bad_input_is_the_callers_fault() -> None:
    with pytest.raises(LocalProtocolError, match="printable ASCII"):
        LiveLinkFaceEncoder("", "face", 120)
    with pytest.raises(LocalProtocolError, match="positive int32s"):
        LiveLinkFaceEncoder("dev", "face", 0)
    enc = LiveLinkFaceEncoder("dev", "face", 120)
    with pytest.raises(LocalProtocolError, match=r"shape \(1, 52\)"):
        enc.encode_batch([[0.0] * 51], times_s=[0.0])
    with pytest.raises(LocalProtocolError, match="NaN or infinity"):
        enc.encode_batch([[np.inf] * 52], times_s=[0.0])


def test_head_rotation_vector_of_the_spec() -> None:
    vec = _vector("head_rotation")
    num, den = (int(x) for x in vec["rate"].split())
    enc = LiveLinkFaceEncoder(vec["device_id"], vec["subject_name"], num, den)
    weights = np.zeros((1, 52))
    pairs = vec["weights"].split()
    for index, value in zip(pairs[::2], pairs[1::2], strict=True):
        weights[0, int(index)] = float(value)
    head = [[float(x) for x in vec["head"].split()]]
    (packet,) = enc.encode_batch(weights, times_s=[float(vec["time_s"])],
                                 head_rotations_rad=head)
    assert packet == stream_bytes(vec["packet"])
    values = np.array(_decode(packet)["values"])
    np.testing.assert_allclose(values[:52], weights[0], atol=1e-7)
    assert list(values[52:55]) == [0.25, -0.5, 0.125]  # head yaw, pitch, roll
    assert not values[55:].any()  # the eyes: markers cannot see them
    with pytest.raises(LocalProtocolError, match=r"head_rotations_rad must be finite with shape"):
        enc.encode_batch(weights, times_s=[0.0], head_rotations_rad=[[0.0, np.nan, 0.0]])
    with pytest.raises(LocalProtocolError, match=r"shape \(1, 3\)"):
        enc.encode_batch(weights, times_s=[0.0], head_rotations_rad=[[0.0, 0.0]])
