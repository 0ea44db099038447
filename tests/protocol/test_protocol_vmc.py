"""VMC and /face/blend bytes: the spec's vectors, python-osc's reading, the 1500-byte limit."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.rig import ARKIT_NAMES
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.vmc import BlendOscEncoder, VmcBlendEncoder
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

SPEC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
_BLOCK = re.compile(r"^```vmc-vector\n(.*?)^```", re.S | re.M)


def _vectors() -> dict[str, dict[str, str]]:
    out = {}
    for body in _BLOCK.findall(SPEC.read_text(encoding="utf-8")):
        vec = {}
        for line in body.strip().splitlines():
            key, _, value = line.partition(":")
            vec[key.strip()] = value.strip()
        out[vec["name"]] = vec
    return out


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def test_vmc_vector_of_the_spec() -> None:
    vec = _vectors()["two_shapes_held"]
    enc = VmcBlendEncoder(vec["names"].split())
    weights = [[float(x) for x in vec["weights"].split()]]
    ((bundle,),) = enc.encode_batch(
        weights, times_s=[float(vec["time_s"])], timetags_s=[float(vec["timetag_unix_s"])],
        tracking=[vec["tracking"] == "1"],
    )
    assert bundle == _hex(vec["bundle"])
    msgs = [(m.address, m.params) for m in OscBundle(bundle)]
    assert msgs == [
        ("/VMC/Ext/OK", [1, 3, 0, 0]),
        ("/VMC/Ext/T", [1.5]),
        ("/VMC/Ext/Blend/Val", ["jawOpen", 0.5]),
        ("/VMC/Ext/Blend/Val", ["eyeBlinkLeft", 0.25]),
        ("/VMC/Ext/Blend/Apply", []),
    ]


def test_blend_vector_of_the_spec() -> None:
    vec = _vectors()["blend_two_shapes"]
    enc = BlendOscEncoder(vec["names"].split())
    weights = [[float(x) for x in vec["weights"].split()]]
    (bundle,) = enc.encode_batch(weights, timetags_s=[float(vec["timetag_unix_s"])])
    assert bundle == _hex(vec["bundle"])
    assert enc.names_message == _hex(vec["names_message"])
    assert OscMessage(enc.names_message).params == ["jawOpen", "eyeBlinkLeft"]
    msg = OscBundle(bundle).content(0)
    assert (msg.address, msg.params) == ("/face/blend", [0.5, 0.25])


def test_52_shapes_split_into_bundles_within_1500_bytes_with_apply_last() -> None:
    enc = VmcBlendEncoder(ARKIT_NAMES)
    rng = np.random.default_rng(3)
    weights = rng.random((3, 52))
    frames = enc.encode_batch(weights, times_s=[0.0, 0.1, 0.2], timetags_s=[1e9] * 3)
    for i, bundles in enumerate(frames):
        assert len(bundles) == 2 and all(len(b) <= 1500 for b in bundles)
        msgs = [m for b in bundles for m in OscBundle(b)]
        assert [m.address for m in msgs[:2]] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
        assert msgs[-1].address == "/VMC/Ext/Blend/Apply"
        vals = msgs[2:-1]
        assert [m.params[0] for m in vals] == list(ARKIT_NAMES)
        np.testing.assert_allclose([m.params[1] for m in vals], weights[i], atol=1e-7)


def test_encoders_refuse_bad_input() -> None:
    with pytest.raises(LocalProtocolError, match="distinct"):
        VmcBlendEncoder(["a", "a"])
    with pytest.raises(LocalProtocolError, match="printable ASCII"):
        BlendOscEncoder(["mouth\u00e9"])
    with pytest.raises(LocalProtocolError, match="too small"):
        VmcBlendEncoder(ARKIT_NAMES, max_datagram_bytes=64)
    enc = VmcBlendEncoder(["a", "b"])
    with pytest.raises(LocalProtocolError, match=r"shape \(1, 2\)"):
        enc.encode_batch([[0.1]], times_s=[0.0], timetags_s=[0.0])
    with pytest.raises(LocalProtocolError, match="NaN or infinity"):
        enc.encode_batch([[0.1, np.nan]], times_s=[0.0], timetags_s=[0.0])


def _rotate(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q (w, x, y, z): the usual formula, any handedness."""
    w, u = q_wxyz[0], q_wxyz[1:]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def test_head_bone_vector_of_the_spec_in_unitys_axes() -> None:
    vec = _vectors()["head_bone"]
    enc = VmcBlendEncoder(vec["names"].split())
    pose = np.array([[float(x) for x in vec["head_pose"].split()]])
    ((bundle,),) = enc.encode_batch(
        [[float(vec["weights"])]], times_s=[float(vec["time_s"])],
        timetags_s=[float(vec["timetag_unix_s"])], head_poses=pose,
    )
    assert bundle == _hex(vec["bundle"])
    msgs = [(m.address, m.params) for m in OscBundle(bundle)]
    assert [a for a, _ in msgs] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Bone/Pos",
                                    "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Apply"]
    name, *floats = msgs[2][1]
    assert name == "Head"
    np.testing.assert_allclose(floats, [-0.01, 0.02, 0.03, 0.0, -0.6, 0.0, 0.8], atol=1e-7)


def test_head_bone_is_the_same_motion_mirrored_into_unity() -> None:
    # Head coordinates: +x subject's left. Unity: +x the avatar's right. A point of the
    # head, rotated and moved by the pose, must land where the Unity pose puts its mirror.
    rng = np.random.default_rng(5)
    enc = VmcBlendEncoder(["jawOpen"])
    mirror = np.array([-1.0, 1.0, 1.0])
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        pose = np.concatenate([rng.normal(0, 50, 3), q])
        ((bundle,),) = enc.encode_batch([[0.0]], times_s=[0.0], timetags_s=[0.0],
                                        head_poses=[pose])
        floats = np.array(OscBundle(bundle).content(2).params[1:])
        p_unity, (qx, qy, qz, qw) = floats[:3], floats[3:]
        point_mm = rng.normal(0, 80, 3)
        head_world_mm = _rotate(q, point_mm) + pose[:3]
        unity_world_m = _rotate(np.array([qw, qx, qy, qz]), mirror * point_mm * 1e-3) + p_unity
        np.testing.assert_allclose(unity_world_m, mirror * head_world_mm * 1e-3, atol=1e-6)


def test_frames_without_a_head_pose_send_no_bone() -> None:
    enc = VmcBlendEncoder(["jawOpen"])
    poses = np.array([[0, 0, 0, 1, 0, 0, 0], [np.nan] * 7], dtype=float)
    frames = enc.encode_batch([[0.1], [0.2]], times_s=[0.0, 0.1], timetags_s=[0.0, 0.1],
                              head_poses=poses, head_valid=[True, False])
    addresses = [[m.address for b in f for m in OscBundle(b)] for f in frames]
    assert "/VMC/Ext/Bone/Pos" in addresses[0] and "/VMC/Ext/Bone/Pos" not in addresses[1]
    with pytest.raises(LocalProtocolError, match="head_poses contain NaN"):
        enc.encode_batch([[0.1], [0.2]], times_s=[0.0, 0.1], timetags_s=[0.0, 0.1],
                         head_poses=poses)
    with pytest.raises(LocalProtocolError, match=r"head_poses must have shape \(2, 7\)"):
        enc.encode_batch([[0.1], [0.2]], times_s=[0.0, 0.1], timetags_s=[0.0, 0.1],
                         head_poses=poses[:, :3])


def _python_osc_frame(names, weights, time_s, tracking, bone, max_bytes=1472) -> list[bytes]:
    """One frame's bundles built by python-osc's own builders, split by the spec's rule.

    The timetag is left at python-osc's "immediately"; the caller compares the rest.
    """
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    def message(address: str, *args: tuple[str, object]) -> bytes:
        builder = OscMessageBuilder(address)
        for kind, value in args:
            builder.add_arg(value, kind)
        return builder.build().dgram

    msgs = [message("/VMC/Ext/OK", ("i", 1), ("i", 3), ("i", 0), ("i", int(tracking))),
            message("/VMC/Ext/T", ("f", time_s))]
    if bone is not None:
        msgs.append(message("/VMC/Ext/Bone/Pos", ("s", "Head"), *(("f", v) for v in bone)))
    msgs += [message("/VMC/Ext/Blend/Val", ("s", n), ("f", w))
             for n, w in zip(names, weights, strict=True)]
    msgs.append(message("/VMC/Ext/Blend/Apply"))
    groups: list[list[bytes]] = [[]]
    used = 16
    for m in msgs:  # filled in order up to max_bytes (docs/protocol.md section 7)
        if used + 4 + len(m) > max_bytes:
            groups.append([])
            used = 16
        groups[-1].append(m)
        used += 4 + len(m)
    out = []
    for group in groups:
        builder = OscBundleBuilder(IMMEDIATELY)
        for m in group:
            builder.add_content(OscMessage(m))
        out.append(builder.build().dgram)
    return out


@pytest.mark.parametrize("max_bytes", [1472, 700, 400])
def test_bundles_are_what_python_oscs_builders_make(max_bytes: int) -> None:
    enc = VmcBlendEncoder(ARKIT_NAMES, max_datagram_bytes=max_bytes)
    rng = np.random.default_rng(max_bytes)
    n = 6
    weights = rng.random((n, 52)).astype(np.float32).astype(np.float64)
    times = np.arange(n) / 120.0 + 3.0
    tracking = [True, False, True, True, False, True]
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    poses = np.concatenate([rng.normal(0, 40, (n, 3)), q], axis=1)
    valid = np.array([True, True, False, True, False, True])
    frames = enc.encode_batch(weights, times_s=times, timetags_s=1.7e9 + times,
                              tracking=tracking, head_poses=poses, head_valid=valid)
    for i, bundles in enumerate(frames):
        p = poses[i]
        bone = ([-p[0] * 1e-3, p[1] * 1e-3, p[2] * 1e-3, p[4], -p[5], -p[6], p[3]]
                if valid[i] else None)
        want = _python_osc_frame(ARKIT_NAMES, weights[i], times[i], tracking[i], bone, max_bytes)
        assert len(bundles) == len(want) and all(len(b) <= max_bytes for b in bundles)
        for got, expected in zip(bundles, want, strict=True):
            assert got[:8] + got[16:] == expected[:8] + expected[16:], i
            assert got[8:16] == _pack_ntp(1.7e9 + times[i])


def _pack_ntp(unix_s: float) -> bytes:
    from facestream.protocol.osc_wire import unix_to_ntp

    return unix_to_ntp(unix_s).to_bytes(8, "big")
