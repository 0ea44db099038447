"""The avatar sink: held frames, an absent receiver, the --vmc target, the rig's layout."""

from __future__ import annotations

import asyncio
import socket
import struct

import numpy as np
import pytest
from facestream.calibration.rig_default import default_rig
from facestream.service.avatar_output import AvatarOutput, load_rig_for_model
from facestream.service.config import (
    ConfigError,
    ServeConfig,
    ServeError,
    parse_livelink_target,
    parse_vmc_target,
)
from facestream.service.osc_output import OscTargetSink
from facestream.service.pipeline import FramePipeline
from facestream.service.results import FLAG_HELD, BatchResult, ResultBuffers
from pythonosc.osc_bundle import OscBundle
from service_helpers import (
    build_model,
    make_frame,
)


def _batch_with_held_frame(model):
    pipeline = FramePipeline(model)
    batch = pipeline.process_frame(make_frame(model, 5))
    first = np.array(batch.positions_mm[0])
    batch = pipeline.process_frame(make_frame(model, 6))
    # The pipeline's batch is read-only (sinks must not write): the test edits a copy.
    copy = BatchResult(1, batch.positions_mm.shape[1], batch.disp_selected_mm.shape[1])
    for name in ResultBuffers.__slots__:
        getattr(copy, name)[...] = getattr(batch, name)[:1]
    copy.count = 1
    return first, copy


def test_held_frames_repeat_the_last_weights_and_report_tracking_lost() -> None:
    model = build_model(head=())
    rig = default_rig(model.layout)
    out = AvatarOutput(model, rig, vmc_targets=[], blend_targets=[])
    first, batch = _batch_with_held_frame(model)
    batch.positions_mm[0] = first
    w_first = out.weights_of(batch)
    batch.flags[0] |= FLAG_HELD
    batch.positions_mm[0] += 5.0  # a held frame's markers are not solved again
    w_held = out.weights_of(batch)
    np.testing.assert_array_equal(w_held, w_first)
    (bundles,) = out.vmc.encode_batch(w_held, times_s=[0.0], timetags_s=[1e9], tracking=[False])
    assert list(OscBundle(bundles[0]))[0].params == [1, 3, 0, 0]


def test_unreachable_vmc_receiver_counts_errors_and_the_stream_goes_on() -> None:
    async def go() -> int:
        model = build_model(head=())
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()  # nobody listens there now: ICMP port unreachable
        sink = OscTargetSink("127.0.0.1", port)
        out = AvatarOutput(model, default_rig(model.layout), vmc_targets=[sink], blend_targets=[])
        await out.start()
        pipeline = FramePipeline(model)
        for i in range(20):
            out.offer_batch(pipeline.process_frame(make_frame(model, i)), np.zeros(1, np.int64))
            await asyncio.sleep(0.005)
        out.close()
        (status,) = out.statuses()
        return status.errors

    assert asyncio.run(go()) > 0


def test_vmc_target_default_port_and_refusals() -> None:
    assert parse_vmc_target("127.0.0.1") == ("127.0.0.1", 39539)
    assert parse_vmc_target("localhost:39540") == ("localhost", 39540)
    assert parse_vmc_target("::1") == ("::1", 39539)
    assert parse_vmc_target("[::1]:9000") == ("::1", 9000)
    # A bare port is this machine's, as for --web (it was taken for a host name).
    assert parse_vmc_target("39540") == ("127.0.0.1", 39540)
    assert parse_livelink_target(" 11112 ") == ("127.0.0.1", 11112)
    with pytest.raises(ConfigError, match=r"--vmc '127.0.0.1:0': port 0 is outside 1..65535"):
        ServeConfig(model="m", source=("udp://127.0.0.1:0",), vmc=("127.0.0.1:0",)).validate()


def test_a_rig_on_another_layout_is_refused(tmp_path) -> None:
    model = build_model(head=())
    rig = default_rig()
    from facestream.calibration.rig import Rig

    other = Rig(rig.names, rig.displacements_mm[:, :50], rig.rest_positions_mm[:50],
                rig.marker_names[:50], "face50")
    other.save(tmp_path / "r.npz")
    with pytest.raises(ServeError, match="is on layout 'face50' \\(50 markers\\)"):
        load_rig_for_model(str(tmp_path / "r.npz"), model)


def test_livelink_packets_carry_the_solved_weights() -> None:
    async def go() -> tuple[bytes, np.ndarray]:
        model = build_model(head=())
        rig = default_rig(model.layout)
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(5.0)
        sink = OscTargetSink("127.0.0.1", rx.getsockname()[1])
        out = AvatarOutput(model, rig, vmc_targets=[], blend_targets=[], livelink_targets=[sink])
        await out.start()
        batch = FramePipeline(model).process_frame(make_frame(model, 9))
        expected = rig.solve(batch.positions_mm[:1], rest_mm=model.rest_positions_mm)[0]
        out.offer_batch(batch, np.zeros(1, np.int64))
        packet = await asyncio.get_running_loop().run_in_executor(None, rx.recv, 2048)
        out.close()
        rx.close()
        return packet, expected

    packet, expected = asyncio.run(go())
    # docs/protocol.md section 8: u8 version, two i32-prefixed strings, time, u8 count, floats.
    assert packet[0] == 6
    (n_dev,) = struct.unpack_from(">i", packet, 1)
    (n_subj,) = struct.unpack_from(">i", packet, 5 + n_dev)
    pos = 9 + n_dev + n_subj
    _, _, num, den, count = struct.unpack_from(">ifiiB", packet, pos)
    assert (num, den, count) == (120, 1, 61)
    values = struct.unpack_from(">61f", packet, pos + 17)
    np.testing.assert_allclose(values[:52], expected, atol=1e-6)
    assert parse_livelink_target("127.0.0.2") == ("127.0.0.2", 11111)


def test_rig_smoothing_chains_across_batches_and_is_a_ranged_option() -> None:
    model = build_model(head=())
    rig = default_rig(model.layout)
    out = AvatarOutput(model, rig, vmc_targets=[], blend_targets=[], smoothing_mm2=40.0)
    pipeline = FramePipeline(model)
    got, disp = [], []
    for i in range(12):  # one frame a batch, as a live stream delivers them
        batch = pipeline.process_frame(make_frame(model, i))
        disp.append(batch.positions_mm[0] - model.rest_positions_mm)
        got.append(out.weights_of(batch)[0])
    want = rig.solve_displacements(np.stack(disp), smoothing_mm2=40.0)
    np.testing.assert_allclose(np.stack(got), want, atol=1e-12)
    assert np.abs(want - rig.solve_displacements(np.stack(disp))).max() > 0.01  # it smooths
    config = ServeConfig(model="m", source=("udp://127.0.0.1:9",), vmc=("127.0.0.1",),
                         rig_smoothing=40.0).validate()
    assert AvatarOutput.from_config(config, model, latency=None).smoothing_mm2 == 40.0
    with pytest.raises(ConfigError, match="rig_smoothing must be in 0..1e\\+06 mm\\^2, got -1"):
        ServeConfig(model="m", source=("udp://127.0.0.1:9",), rig_smoothing=-1.0).validate()
