"""The avatar outputs honour each frame's state flags (docs/protocol.md sections 3.1, 7, 8).

A take in lab coordinates (the head turned and moved in a room whose origin
is 1.6 m away) is replayed through ``serve --vmc --vmc-head --livelink
--blend`` with, in turn, measured frames, filled frames (one lip marker
hidden), held frames (every selected marker gone) and head-lost frames (two
of the three forehead markers hidden: the frame keeps the lab's coordinates).
The receivers must see:

* a filled frame solved like a measured one, tracking status 1;
* a held or head-lost frame repeating the last tracked weights, with VMC
  tracking status 0; a head-lost frame's own markers, solved, would read the
  room as an expression;
* the head bone in every frame with a pose (held frames too), none in a
  head-lost frame, whose Live Link yaw, pitch and roll repeat the last pose's;
* the summary saying how many frames the avatar was held in, and why.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from avatar_helpers import LAB, LAB_ORIGIN_MM, serve_to_avatars, vmc_frames
from facestream.calibration.rig_default import default_rig
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import decode_packet, encode_packet
from facestream.service.pipeline import FramePipeline
from facestream.service.results import FLAG_FILLED, FLAG_HEAD_LOST, FLAG_HEAD_POSE, FLAG_HELD
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation
from service_helpers import HEAD_IDS, SELECTED_IDS, build_model, make_frame, write_log

N_FRAMES = 20
FILLED = (6, 7)
HELD = (10, 11)
HEAD_LOST = (14, 15)


def _lab_frame(model, i: int) -> MarkerFrame:
    drop = SELECTED_IDS if i in HELD else ()
    frame = make_frame(
        model, i, extra_ids=HEAD_IDS, drop_ids=drop, occlude=0 if i in FILLED else None
    )
    s = i / N_FRAMES
    head = Rotation.from_euler("YXZ", [0.4 * s, -0.2 * s, 0.1 * s])
    pos = (LAB * head).apply(np.array(frame.positions_mm)) + LAB_ORIGIN_MM
    if i in HEAD_LOST:
        pos[-3:-1] = np.nan  # FH_R and FH_C hidden: two reference markers give no pose
    return MarkerFrame(
        frame.frame_number,
        frame.device_time_us,
        frame.marker_ids,
        tuple(tuple(float(v) for v in p) for p in pos),
    )


@pytest.mark.asyncio
async def test_held_and_head_lost_frames_repeat_the_last_tracked_weights(tmp_path) -> None:
    model = build_model()
    take = [_lab_frame(model, i) for i in range(N_FRAMES)]
    log = tmp_path / "take.log"
    write_log(log, model, take)

    # What the server's pipeline makes of the frames, and the rig's solve of each.
    pipeline = FramePipeline(model)
    flags, positions = [], []
    for p in take:
        batch = pipeline.process_frame(decode_packet(encode_packet(p)))
        flags.append(int(batch.flags[0]))
        positions.append(np.array(batch.positions_mm[0]))
    flags_arr = np.array(flags)
    for rows, bit in ((FILLED, FLAG_FILLED), (HELD, FLAG_HELD), (HEAD_LOST, FLAG_HEAD_LOST)):
        assert (flags_arr[list(rows)] & bit).all(), (rows, flags)
    assert not (flags_arr[list(HEAD_LOST)] & FLAG_HEAD_POSE).any()
    assert (flags_arr[list(HELD)] & FLAG_HEAD_POSE).all()
    solved = default_rig(model.layout).solve(np.stack(positions), rest_mm=model.rest_positions_mm)
    untracked = list(HELD + HEAD_LOST)
    expected = solved.copy()
    for i in untracked:
        expected[i] = expected[i - 1]
    # Solved in the room's coordinates, a head-lost frame would be a different face.
    assert np.abs(solved[list(HEAD_LOST)] - expected[list(HEAD_LOST)]).max() > 0.2

    srv, vmc, livelink = await serve_to_avatars(model, log, N_FRAMES, vmc_head=True, blend=True)
    # The operator learns why the avatar held still (the summary's first avatar sink).
    held_note = f"weights held in {len(untracked)} frames untracked (head lost in {len(HEAD_LOST)})"
    assert held_note in srv.out.getvalue(), srv.out.getvalue()

    frames = vmc_frames(vmc)
    assert len(frames) == N_FRAMES
    for i, msgs in enumerate(frames):
        assert msgs[0].address == "/VMC/Ext/OK"
        assert msgs[0].params[3] == (0 if i in untracked else 1), i
        bones = [m for m in msgs if m.address == "/VMC/Ext/Bone/Pos"]
        assert len(bones) == (0 if i in HEAD_LOST else 1), i
        vals = [m.params[1] for m in msgs if m.address == "/VMC/Ext/Blend/Val"]
        np.testing.assert_allclose(vals, expected[i], atol=1e-4, err_msg=f"frame {i}")

    blend = [
        m.params
        for d in srv.datagrams
        for m in OscBundle(d)
        if d.startswith(b"#bundle") and m.address == "/face/blend"
    ]
    np.testing.assert_allclose(blend, expected, atol=1e-4)

    angles = np.array([struct.unpack_from(">61f", p, len(p) - 244)[52:55] for p in livelink])
    weights = np.array([struct.unpack_from(">52f", p, len(p) - 244) for p in livelink])
    np.testing.assert_allclose(weights, expected, atol=1e-4)
    first, last = HEAD_LOST[0], HEAD_LOST[-1]
    np.testing.assert_array_equal(angles[first : last + 1], angles[[first - 1] * len(HEAD_LOST)])
    assert np.abs(angles[last + 1] - angles[first - 1]).max() > 1e-3  # the pose moves again
