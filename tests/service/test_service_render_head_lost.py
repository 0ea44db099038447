"""render and export-gltf hold a log's frames without a head pose (not lab coordinates)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from facestream.calibration.kabsch import RigidTransform
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.commands.render import clips_from_log
from facestream.service.logfile import LogWriter
from service_helpers import HEAD_IDS, make_frame

HEADER = LogHeader(layout_name="face57", rate_hz=120.0, source="test", framing="udp",
                   start_unix_ns=1_700_000_000_000_000_000)
# The take in a lab frame: 400 mm away and turned, as a camera system reports it.
LAB = RigidTransform(
    np.array([[np.cos(0.2), 0, np.sin(0.2)], [0, 1, 0], [-np.sin(0.2), 0, np.cos(0.2)]]),
    np.array([10.0, -20.0, 400.0]),
)
LOST = range(5, 8)  # frames whose head markers are all but one occluded


def test_frames_without_a_head_pose_hold_the_last_displacements(model, tmp_path: Path) -> None:
    path = tmp_path / "take.log"
    with LogWriter(path, HEADER) as log:
        for i in range(12):
            clean = make_frame(model, i, extra_ids=HEAD_IDS)
            pos = LAB.apply(np.array(clean.positions_mm))
            if i in LOST:
                pos[-len(HEAD_IDS) + 1:] = np.nan  # one head marker left: no pose
            frame = MarkerFrame(i, i * 8333, clean.marker_ids, tuple(map(tuple, pos)))
            log.append(i * 8333, encode_packet(frame))
    (clip,), _rate = clips_from_log(path, model, False)
    disp = clip[0]
    assert disp.shape[0] == 12
    for i in LOST:
        np.testing.assert_array_equal(disp[i], disp[LOST.start - 1])
    # Elsewhere the displacements are head coordinates: small, not the lab's 400 mm.
    assert np.abs(disp).max() < 50.0
