"""The head on the avatar outputs, relative to the first tracked frame: VMC bone, Live Link angles.

A take is moved rigidly in a lab frame that is not the head's (z up, as many
mocap labs): R_t = L · H_t. The outputs must send H_t, the head's own
rotation since the first frame, as VMC's Head bone (mirrored into Unity's
axes) and as Live Link Face's yaw, pitch and roll.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from avatar_helpers import LAB, LAB_ORIGIN_MM, serve_to_avatars
from facestream.protocol.frames import MarkerFrame
from facestream.service.avatar_output import HeadReference
from facestream.service.config import ConfigError, ServeConfig
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation
from service_helpers import HEAD_IDS, build_model, make_frame, write_log

N_FRAMES = 24


def _head_motion(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Yaw, pitch, roll (rad) and the head's movement (mm, head axes) of frame i; 0 at i = 0."""
    s = i / N_FRAMES
    angles = np.array([0.5 * s, -0.3 * s, 0.2 * np.sin(3 * s)])
    return angles, np.array([10.0 * s, -4.0 * s, 6.0 * s])


def _lab_frame(model, i: int) -> MarkerFrame:
    frame = make_frame(model, i, extra_ids=HEAD_IDS)
    angles, move_mm = _head_motion(i)
    head = Rotation.from_euler("YXZ", angles)
    pos = np.array(frame.positions_mm)
    lab = (LAB * head).apply(pos) + LAB.apply(move_mm) + LAB_ORIGIN_MM
    return MarkerFrame(
        frame.frame_number,
        frame.device_time_us,
        frame.marker_ids,
        tuple(tuple(float(v) for v in p) for p in lab),
    )


def test_head_reference_gives_the_heads_own_rotation_since_the_first_pose() -> None:
    ref = HeadReference()
    poses = np.zeros((N_FRAMES, 7))
    for i in range(N_FRAMES):
        angles, move_mm = _head_motion(i)
        rot = LAB * Rotation.from_euler("YXZ", angles)
        poses[i, :3] = LAB.apply(move_mm) + LAB_ORIGIN_MM
        poses[i, 3:] = rot.as_quat()[[3, 0, 1, 2]]
    valid = np.ones(N_FRAMES, dtype=bool)
    valid[[0, 5]] = False  # no pose yet, then a lost one: the reference is frame 1
    rel, angles = ref.relative(poses, valid)
    assert not angles[[0, 5]].any() and np.array_equal(rel[0], [0, 0, 0, 1, 0, 0, 0])
    first = Rotation.from_euler("YXZ", _head_motion(1)[0])
    for i in np.flatnonzero(valid):
        want = first.inv() * Rotation.from_euler("YXZ", _head_motion(i)[0])
        np.testing.assert_allclose(angles[i], want.as_euler("YXZ"), atol=1e-9)
        want_mm = first.inv().apply(_head_motion(i)[1] - _head_motion(1)[1])
        np.testing.assert_allclose(rel[i, :3], want_mm, atol=1e-9)
        got = Rotation.from_quat(rel[i, [4, 5, 6, 3]])
        assert (got.inv() * want).magnitude() < 1e-9
    # The reference stays: a later batch is measured from the same first pose.
    rel2, angles2 = ref.relative(poses[7:9], np.ones(2, dtype=bool))
    np.testing.assert_allclose(angles2, angles[7:9], atol=1e-12)


def test_vmc_head_needs_vmc() -> None:
    with pytest.raises(ConfigError, match="--vmc-head sends the head pose to --vmc receivers"):
        ServeConfig(model="m", source=("udp://127.0.0.1:9",), vmc_head=True).validate()


@pytest.mark.asyncio
async def test_serve_sends_the_head_on_vmc_and_livelink(tmp_path) -> None:
    model = build_model()
    log = tmp_path / "take.log"
    write_log(log, model, [_lab_frame(model, i) for i in range(N_FRAMES)])
    _srv, vmc, livelink = await serve_to_avatars(model, log, N_FRAMES, vmc_head=True)
    bones = [m.params for d in vmc for m in OscBundle(d) if m.address == "/VMC/Ext/Bone/Pos"]
    assert len(bones) == N_FRAMES
    mirror = np.array([-1.0, 1.0, 1.0])
    for i, (name, *floats) in enumerate(bones):
        assert name == "Head"
        angles, move_mm = _head_motion(i)
        np.testing.assert_allclose(floats[:3], mirror * move_mm * 1e-3, atol=1e-5)
        qx, qy, qz, qw = floats[3:]
        # Unity (x, y, z, w) back to head axes (w, x, -y, -z): the rotation of frame i.
        got = Rotation.from_quat([qx, -qy, -qz, qw])
        assert (got.inv() * Rotation.from_euler("YXZ", angles)).magnitude() < 1e-4
    # Live Link: head yaw, pitch, roll after the 52 weights; the eyes stay 0.
    for i, packet in enumerate(livelink):
        values = struct.unpack_from(">61f", packet, len(packet) - 244)
        np.testing.assert_allclose(values[52:55], _head_motion(i)[0], atol=1e-4)
        assert not any(values[55:])
