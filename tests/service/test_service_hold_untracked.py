"""hold_untracked: the one rule by which a held or head-lost frame shows the last tracked face.

The avatar outputs hold their weights by it and ``render`` (from a log) its
displacements; here the rule itself, and ``render`` on a take where a held
frame follows a head-lost one: the pipeline's held frame repeats its last
good frame, which is the head-lost frame's, still in the lab's coordinates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from facestream.calibration.kabsch import RigidTransform
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.commands.render import clips_from_log
from facestream.service.logfile import LogWriter
from facestream.service.results import (
    FLAG_FILLED,
    FLAG_HEAD_LOST,
    FLAG_HEAD_POSE,
    FLAG_HELD,
    hold_untracked,
)
from service_helpers import HEAD_IDS, SELECTED_IDS, make_frame


def test_held_and_head_lost_rows_take_the_last_tracked_row() -> None:
    values = np.arange(7.0)[:, None] * np.ones((1, 2))
    flags = np.array(
        [
            FLAG_HELD,  # before any tracked frame: the given last row
            FLAG_HEAD_POSE,
            FLAG_FILLED | FLAG_HEAD_POSE,  # filled frames are tracked
            FLAG_HEAD_LOST,
            FLAG_HELD | FLAG_HEAD_POSE,  # held after head lost: still row 2
            0,
            FLAG_HELD | FLAG_HEAD_LOST,
        ]
    )
    last = np.array([-1.0, -2.0])
    out = hold_untracked(values, flags, last)
    expected = np.array([[-1, -2], [1, 1], [2, 2], [2, 2], [2, 2], [5, 5], [5, 5]], dtype=float)
    np.testing.assert_array_equal(out, expected)
    assert not np.shares_memory(out, values)
    # Split in two calls, the second given the first's last row: the same.
    first = hold_untracked(values[:4], flags[:4], last)
    second = hold_untracked(values[4:], flags[4:], first[-1])
    np.testing.assert_array_equal(np.vstack([first, second]), expected)


HEADER = LogHeader(
    layout_name="face57",
    rate_hz=120.0,
    source="test",
    framing="udp",
    start_unix_ns=1_700_000_000_000_000_000,
)
LAB = RigidTransform(np.eye(3), np.array([10.0, -20.0, 400.0]))  # 400 mm away
LOST, HELD = 5, 6  # a head-lost frame, then a held one (every selected marker gone)


def test_render_shows_the_last_tracked_face_in_a_held_frame_after_a_lost_head(
    model, tmp_path: Path
) -> None:
    path = tmp_path / "take.log"
    with LogWriter(path, HEADER) as log:
        for i in range(10):
            clean = make_frame(
                model, i, extra_ids=HEAD_IDS, drop_ids=SELECTED_IDS if i == HELD else ()
            )
            pos = LAB.apply(np.array(clean.positions_mm))
            if i == LOST:
                pos[-len(HEAD_IDS) + 1 :] = np.nan  # one head marker left: no pose
            frame = MarkerFrame(i, i * 8333, clean.marker_ids, tuple(map(tuple, pos)))
            log.append(i * 8333, encode_packet(frame))
    (clip,), _rate = clips_from_log(path, model, False)
    disp = clip[0]
    np.testing.assert_array_equal(disp[LOST], disp[LOST - 1])
    np.testing.assert_array_equal(disp[HELD], disp[LOST - 1])
    assert np.abs(disp).max() < 50.0  # never the lab's 400 mm
