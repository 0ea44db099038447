"""NatNet's labelled markers: a face streamed as a Motive asset (no marker set) is read by id.

The emulator's ``asset`` mode describes the face as an asset (NatNet 4.1:
its markers named, each with an id) and streams it only as labelled markers
(``asset_id << 16 | marker_id``, the occluded bit in the params); the
marker sets hold Motive's ``all`` set only.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.protocol.natnet import (
    NAT_FRAMEOFDATA,
    NAT_MODELDEF,
    MarkerSetDescription,
    decode_model_def,
    encode_frame,
    encode_message,
    encode_model_def,
)
from facestream.service.emulators.player import Faults
from facestream.service.natnet_source import NatNetSource
from service_helpers import osc_messages, running_server
from test_service_natnet import motive
from test_service_qtm import check_osc, take_of_model

TIMEOUT_S = 30


@pytest.mark.asyncio
async def test_serve_reads_an_asset_by_its_labelled_markers(model):
    async with (
        asyncio.timeout(TIMEOUT_S),
        motive(take_of_model(model, 60), version=(4, 1), speed=2.0, asset=True) as (em, port),
        running_server(model, sources=(f"natnet://127.0.0.1:{port}",)) as srv,
    ):
        used = await srv.wait_for_line(lambda line: "4 matched to the layout" in line)
        first = (await srv.wait_for_frames(1))[0]
        # Every frame from the first one out to the take's last, 60.
        datagrams = list(await srv.wait_for_frames(61 - osc_messages(first)["/face/frame"][0]))
        await asyncio.wait_for(em.finished.wait(), TIMEOUT_S)
        await srv.stop()
    assert "(from its labelled markers)" in used[0]
    numbers = check_osc(model, datagrams)
    assert numbers and numbers == list(range(numbers[0], 61)) and numbers[0] <= 10


@pytest.mark.asyncio
async def test_occluded_and_renamed_labelled_markers(model):
    layout = default_layout()
    occluded = layout.names[layout.index_of_id(model.selected_ids[0])]
    async with (
        asyncio.timeout(TIMEOUT_S),
        motive(
            take_of_model(model, 1200),
            version=(4, 1),
            loop=True,
            asset=True,
            faults=Faults(occlude=occluded),
        ) as (em, port),
        running_server(model, sources=(f"natnet://127.0.0.1:{port}",)) as srv,
    ):
        await srv.wait_for_frames(10)
        old = layout.names[layout.index_of_id(model.selected_ids[1])]
        em.rename(old, "RENAMED")
        changed = await srv.wait_for_line(lambda line: "LABELS CHANGED" in line)
        await srv.wait_for_line(lambda line: "LACKS selected" in line)
        await srv.wait_for_frames(len(srv.datagrams) + 10)
        summary = await srv.stop()
    assert f"'Face:{old}' -> 'Face:RENAMED'" in changed[0]
    assert summary.filled > 0  # the occluded bit made the marker missing, and it was filled


def test_labelled_markers_win_only_when_they_name_more_needed_markers(model):
    """Marker sets and an asset both naming the face: the marker sets stay in use."""
    layout = model.layout
    labels = tuple(layout.names[layout.index_of_id(i)] for i in model.selected_ids)
    states: list[str] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            got.extend(runs)

        def on_source_state(self, source, state):
            states.append(state)

    got: list = []
    source = NatNetSource(
        "natnet://127.0.0.1", Handler(), layout, needed={"selected": model.selected_ids}
    )
    source.version = (4, 1)
    both = encode_model_def([MarkerSetDescription("Face", labels)], (4, 1), [("Face", 3, labels)])
    source._on_model_def(decode_model_def(both, (4, 1)))
    assert "(from its marker sets)" in states[-1]
    only_asset = encode_model_def([], (4, 1), [("Face", 3, labels)])
    source._on_model_def(decode_model_def(only_asset, (4, 1)))
    assert "(from its labelled markers)" in states[-1]
    # Ids in any order, one absent, one occluded: placed by id, the two missing are NaN.
    xyz = np.arange(12.0).reshape(4, 3) + 100
    labeled = [
        (3 << 16 | 4, xyz[3], False),
        (3 << 16 | 1, xyz[0], False),
        (3 << 16 | 2, xyz[1], True),
        (7 << 16 | 1, (1.0, 1.0, 1.0), False),
    ]
    frame = encode_frame(5, 0.1, [], labeled, (4, 1))
    source.on_datagram(encode_message(NAT_FRAMEOFDATA, frame), 0)
    (run,) = got
    positions = dict(zip(run.marker_ids, run.positions_mm[0], strict=True))
    ids = model.selected_ids
    np.testing.assert_allclose(positions[ids[0]], xyz[0], rtol=1e-6)
    np.testing.assert_allclose(positions[ids[3]], xyz[3], rtol=1e-6)
    assert np.all(np.isnan(positions[ids[1]])) and np.all(np.isnan(positions[ids[2]]))


def test_labelled_names_that_clash_leave_the_marker_sets_in_use(model):
    """Two assets naming the same markers (A:LIP_UC, B:LIP_UC) cannot be told apart
    without a label map: the marker sets are used, the definition is not refused."""
    layout = model.layout
    labels = tuple(layout.names[layout.index_of_id(i)] for i in model.selected_ids)
    states: list[str] = []

    class Handler:
        def on_runs(self, source, runs, receive_ns):
            pass

        def on_source_state(self, source, state):
            states.append(state)

    source = NatNetSource(
        "natnet://127.0.0.1", Handler(), layout, needed={"selected": model.selected_ids}
    )
    source.version = (4, 1)
    clash = encode_model_def(
        [MarkerSetDescription("Face", labels)], (4, 1), [("A", 3, labels), ("B", 4, labels)]
    )
    source.on_datagram(encode_message(NAT_MODELDEF, clash), 0)
    assert source.mapping is not None and "(from its marker sets)" in states[-1]
