"""The batched fast path gives the same frames as the single-frame path.

``FramePipeline.process_batch`` (stacked Kabsch, one GEMM for all markers and
the mesh), the batch packet decoder and the batch OSC encoder are checked
frame by frame against ``FramePipeline.process``, ``protocol`` decoding and
``facestream.protocol.osc.OscFrameEncoder``: head motion, occluded and absent markers,
held frames, corrupt packets in the middle of a batch.
"""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.service.pipeline import FLAG_HEAD_POSE, FLAG_HELD, FramePipeline
from service_helpers import build_model, disp_at, make_frame, osc_messages


def _rot(angle_rad: float, axis: int) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    r = np.eye(3)
    i, j = [a for a in range(3) if a != axis]
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _moving_head_frames(model, count: int, *, occlude_every: int = 0, hold_at=()):
    """Frames with selected + head markers under a moving rigid head motion."""
    layout = model.layout
    ids = tuple(model.selected_ids) + tuple(model.head_marker_ids)
    frames = []
    for i in range(count):
        rot = _rot(0.05 * np.sin(i / 7.0), i % 3) @ _rot(0.02 * i / count, (i + 1) % 3)
        shift = np.array([3.0 * np.sin(i / 5.0), -2.0, 1.0 + 0.01 * i])
        disp = disp_at(i, model.k)
        pos = []
        for j, mid in enumerate(ids):
            p = model.rest_positions_mm[layout.index_of_id(mid)].copy()
            if j < model.k:
                p = p + disp[j]
            pos.append(rot @ p + shift)
        pos = np.array(pos)
        if occlude_every and i % occlude_every == 1:
            pos[i % model.k] = np.nan
        if occlude_every and i % occlude_every == 3:
            pos[model.k] = np.nan  # a head reference marker
        if i in hold_at:
            pos[: model.k - 1] = np.nan
        frames.append(MarkerFrame(i, i * 8333, ids, tuple(tuple(float(v) for v in r) for r in pos)))
    return frames


def _compare(model, frames, *, mesh_every_frame: bool) -> None:
    single = FramePipeline(model, mesh_every_frame=mesh_every_frame)
    batch = FramePipeline(model, mesh_every_frame=mesh_every_frame)
    want = []
    for f in frames:
        r = single.process(f)
        mesh = r.mesh_vertices_mm
        want.append(
            (
                r.flags,
                r.n_missing,
                r.positions_mm.copy(),
                r.disp_selected_mm.copy(),
                r.head_pose.copy(),
                None if mesh is None else mesh.copy(),
            )
        )
    pos_in = np.array([f.positions_mm for f in frames], dtype=np.float64)
    for start in range(0, len(frames), 16):
        chunk = frames[start : start + 16]
        b = batch.process_batch(
            [f.frame_number for f in chunk],
            [f.device_time_us for f in chunk],
            chunk[0].marker_ids,
            pos_in[start : start + 16],
        )
        for i in range(b.count):
            flags, n_missing, pos, disp, pose, mesh = want[start + i]
            assert b.flags[i] == flags, start + i
            assert b.n_missing[i] == n_missing
            np.testing.assert_allclose(b.positions_mm[i], pos, atol=1e-9)
            np.testing.assert_allclose(b.disp_selected_mm[i], disp, atol=1e-9)
            if flags & FLAG_HEAD_POSE:
                np.testing.assert_allclose(b.head_pose[i], pose, atol=1e-9)
            view = batch.frame_view(b, i)
            np.testing.assert_allclose(view.positions_mm, pos, atol=1e-9)
            if mesh is not None:
                np.testing.assert_allclose(view.mesh_vertices_mm, mesh, atol=1e-9)
    assert batch.frames == single.frames
    assert batch.filled_frames == single.filled_frames
    assert batch.held_frames == single.held_frames
    assert batch.head_frames == single.head_frames
    np.testing.assert_allclose(batch.result.positions_mm, single.result.positions_mm, atol=1e-9)


@pytest.mark.parametrize("mesh_every_frame", [False, True])
def test_batch_matches_single_with_head_motion_occlusion_and_holds(mesh_every_frame):
    model = build_model(mesh_vertices=60)
    frames = _moving_head_frames(model, 80, occlude_every=5, hold_at=(20, 21, 40))
    _compare(model, frames, mesh_every_frame=mesh_every_frame)
    single = FramePipeline(model)
    for f in frames:
        single.process(f)
    # Held frames and frames with an occluded head marker (2 of 3 left) carry no pose.
    assert single.held_frames == 3 and single.filled_frames > 0
    assert single.head_frames == 80 - 3 - 16


def test_batch_matches_single_without_head_markers_and_with_absent_marker():
    model = build_model(head=())
    frames = [make_frame(model, i, drop_ids=(model.selected_ids[1],)) for i in range(20)]
    _compare(model, frames, mesh_every_frame=False)
    frames = [make_frame(model, i, occlude=i % 4 if i % 3 else None) for i in range(40)]
    _compare(model, frames, mesh_every_frame=False)


def test_batch_held_first_frame_repeats_rest():
    model = build_model(head=())
    ids = tuple(model.selected_ids)
    nan = tuple((np.nan, np.nan, np.nan) for _ in ids)
    pipe = FramePipeline(model)
    b = pipe.process_batch([0, 1], [0, 8333], ids, np.array([nan, nan], dtype=np.float64))
    assert (b.flags[:2] & FLAG_HELD).all()
    np.testing.assert_allclose(b.positions_mm[0], model.rest_positions_mm)


def _packets(model, frames, *, serial: bool):
    from facestream.protocol.marker_packet import encode_packet, encode_serial

    return [encode_serial(f) if serial else encode_packet(f) for f in frames]


@pytest.mark.parametrize("serial", [True, False])
def test_batch_decoder_matches_protocol_decoder_with_corruption(serial):
    from facestream.protocol.stream import CorruptFrame, StreamDecoder, decode_datagram
    from facestream.service.fastpath import PacketBatchDecoder, RawPacket, stack_run

    model = build_model()
    frames = _moving_head_frames(model, 30, occlude_every=4)
    frames.append(make_frame(model, 30, extra_ids=(7,)))  # a new marker set mid-stream
    payloads = _packets(model, frames, serial=serial)
    bad = bytearray(payloads[5])
    bad[12] ^= 0xFF  # CRC error
    payloads[5] = bytes(bad)
    payloads.insert(9, payloads[9][:-1] + b"\x01" if not serial else b"\x05\x01\x02")
    if serial:  # a packet split over two payloads, and idle fill
        payloads[14:15] = [payloads[14][:50], payloads[14][50:] + b"\x00\x00"]
    else:
        import struct
        import zlib

        from facestream.protocol.marker_packet import encode_packet

        # A well-formed packet whose two records carry the same id (40).
        ok = encode_packet(MarkerFrame(99, 1, (40, 41), ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))))
        body = bytearray(ok[:-4])
        body[16 + 14 : 16 + 16] = (40).to_bytes(2, "little")
        payloads.insert(3, bytes(body) + struct.pack("<I", zlib.crc32(body)))

    if serial:
        ref = StreamDecoder()
        want = []
        for p in payloads:
            ref.feed(p)
            want.extend(ref.decode_all())
    else:
        want = [decode_datagram(p) for p in payloads]

    items = PacketBatchDecoder("serial" if serial else "udp").decode(payloads, 123)
    got = []
    pending = []
    for item in [*items, None]:
        if type(item) is RawPacket:
            pending.append(item)
            continue
        for run in stack_run(pending):
            if type(run) is tuple:
                ids, pkts, xyz = run
                for p, pos in zip(pkts, xyz, strict=True):
                    got.append(("frame", p.frame_number, p.device_time_us, ids, pos))
            else:
                got.append(("corrupt", run.reason, run.skipped_bytes))
        pending = []
        if item is not None:
            assert type(item) is CorruptFrame
            got.append(("corrupt", item.reason, item.skipped_bytes))
    expect = []
    for ev in want:
        if type(ev) is CorruptFrame:
            expect.append(("corrupt", ev.reason, ev.skipped_bytes))
        else:
            expect.append(("frame", ev.frame_number, ev.device_time_us, ev.marker_ids,
                           np.array(ev.positions_mm, dtype=np.float64)))
    assert len(got) == len(expect)
    assert sum(g[0] == "corrupt" for g in got) >= 2
    for g, e in zip(got, expect, strict=True):
        assert g[:-1] == e[:-1] if g[0] == "frame" else g == e
        if g[0] == "frame":
            np.testing.assert_array_equal(g[4], e[4])


@pytest.mark.parametrize("layout", ["compact", "per-marker", "features"])
def test_batch_osc_encoding_matches_frame_encoder(layout):
    from facestream.service.protocol_adapters import make_frame_encoder

    model = build_model()
    frames = _moving_head_frames(model, 24, occlude_every=5)
    pipe = FramePipeline(model)
    pos = np.array([f.positions_mm for f in frames], dtype=np.float64)
    batch = pipe.process_batch([f.frame_number for f in frames],
                               [f.device_time_us for f in frames], frames[0].marker_ids, pos)
    batch_enc = make_frame_encoder(model, layout=layout)
    single_enc = make_frame_encoder(model, layout=layout)
    assert batch_enc.batch_capable == (layout == "compact")
    # Both encoders see the same clock, so the timetags match too.
    batch_enc._time = single_enc._time = lambda: 1_800_000_000.0
    if batch_enc.batch_capable:
        got = batch_enc.encode_batch(batch)
    else:
        got = [batch_enc(pipe.frame_view(batch, i)) for i in range(batch.count)]
    assert len(got) == batch.count
    for i in range(batch.count):
        want = single_enc(pipe.frame_view(batch, i))
        assert len(got[i]) == len(want)
        for g, w in zip(got[i], want, strict=True):
            mg, mw = osc_messages(g), osc_messages(w)
            assert mg.keys() == mw.keys()
            for address in mw:
                np.testing.assert_allclose(mg[address], mw[address], rtol=1e-6, atol=1e-5)
            if "/face/features" not in mw:
                assert g == w
            else:  # features: stacked and scalar maths may differ in the last f32 bit
                assert len(g) == len(w) and g[:20] == w[:20]
    assert any(b"/face/head" in d for frame in got for d in frame)


def test_latency_recorder_batch_add_equals_one_by_one():
    from facestream.service.status import LatencyRecorder

    rng = np.random.default_rng(3)
    receive = [int(v) for v in rng.integers(0, 3_000_000, size=150)]
    now = 5_000_000
    one, many = LatencyRecorder(window=64), LatencyRecorder(window=64)
    for r in receive:
        one.add_ns(now - r)
    for start in range(0, 150, 37):  # batches that wrap the ring
        many.add_many_ns(now, receive[start : start + 37])
    assert one.count == many.count == 150
    np.testing.assert_array_equal(one.hist, many.hist)
    assert one.max_us == pytest.approx(many.max_us)
    np.testing.assert_allclose(one.recent_percentiles()[:2], many.recent_percentiles()[:2])
    assert one.session_percentiles() == many.session_percentiles()
