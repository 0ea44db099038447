"""serve --vmc and --blend end to end: ARKit-52 weights from a replay, read by python-osc.

Needs the AvatarOutput registration in service/server.py and the --vmc/--blend/--rig
flags in service/commands/serve.py.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from avatar_helpers import serve_to_avatars, vmc_frames
from facestream.calibration.rig import ARKIT_NAMES
from facestream.calibration.rig_default import default_rig
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from service_helpers import build_model, expected_positions, make_frame, write_log

N_FRAMES = 30


def _expected_weights(model) -> np.ndarray:
    # The packets carry float32 positions, so the served weights agree to ~1e-6, not exactly.
    rig = default_rig(model.layout)
    markers = np.stack([expected_positions(model, i) for i in range(N_FRAMES)])
    return rig.solve(markers, rest_mm=model.rest_positions_mm)


@pytest.mark.asyncio
async def test_serve_vmc_from_a_replay(tmp_path) -> None:
    model = build_model(head=())
    log = tmp_path / "take.log"
    write_log(log, model, [make_frame(model, i) for i in range(N_FRAMES)])
    srv, vmc, livelink = await serve_to_avatars(model, log, N_FRAMES, blend=True)
    frames = vmc_frames(vmc)
    assert len(frames) == N_FRAMES
    expected = _expected_weights(model)
    for i, msgs in enumerate(frames):
        assert msgs[0].address == "/VMC/Ext/OK" and msgs[0].params == [1, 3, 0, 1]
        assert msgs[1].address == "/VMC/Ext/T"
        assert msgs[1].params[0] == pytest.approx(i * 8333e-6, abs=1e-5)
        assert msgs[-1].address == "/VMC/Ext/Blend/Apply" and msgs[-1].params == []
        vals = msgs[2:-1]
        assert all(m.address == "/VMC/Ext/Blend/Val" for m in vals)
        assert [m.params[0] for m in vals] == list(ARKIT_NAMES)
        np.testing.assert_allclose([m.params[1] for m in vals], expected[i], atol=1e-4)
    # --blend: the names first, then one /face/blend of 52 floats a frame, beside the OSC frames.
    blend = []
    names_at = []
    for d in srv.datagrams:
        msgs = list(OscBundle(d)) if d.startswith(b"#bundle") else [OscMessage(d)]
        for m in msgs:
            if m.address == "/face/blend":
                blend.append(m.params)
            elif m.address == "/face/blend/names":
                names_at.append(len(blend))
                assert m.params == list(ARKIT_NAMES)
    assert names_at[:1] == [0]
    assert len(blend) == N_FRAMES
    np.testing.assert_allclose(blend, expected, atol=1e-4)

    # --livelink: one Live Link Face packet a frame (device id and subject "facestream":
    # 1 + 14 + 14 + 16 + 1 + 61 * 4 bytes); the 52 weights come before the 9 rotations.
    assert [len(p) for p in livelink] == [290] * N_FRAMES
    np.testing.assert_allclose(
        [struct.unpack_from(">52f", p, 290 - 244) for p in livelink], expected, atol=1e-4
    )
