"""AvatarOutput.warm_batch: the replay's warm-up of the rig solve sends and changes nothing.

A replay warms the last frame's work just before each deadline
(``Ingest.warm``); the avatar output then solves and encodes that frame once
more. A stream warmed before every frame (and once before its first) must
send exactly the bytes of one never warmed: the weights carried to the next
frame (smoothing, held frames), the head reference, the Live Link angles
repeated over a lost head, the names repeat and the counters all stay.
"""

from __future__ import annotations

import unittest.mock

import numpy as np
from facestream.calibration.rig_default import default_rig
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import decode_packet, encode_packet
from facestream.service.avatar_output import AvatarOutput
from facestream.service.ingest import Ingest
from facestream.service.pipeline import FramePipeline
from facestream.service.results import FLAG_HEAD_LOST, FLAG_HELD
from facestream.service.sinks import BatchSink
from facestream.service.status import ServerStats, SinkStatus
from scipy.spatial.transform import Rotation
from service_helpers import HEAD_IDS, SELECTED_IDS, build_model, make_frame

N_FRAMES = 16
HEAD_LOST = (0, 9, 10)  # the first frame too: the head reference is set later
HELD = (5, 6)


class Recorder:
    """Stands in for an OscTargetSink: keeps every datagram offered."""

    def __init__(self) -> None:
        self.datagrams: list[bytes] = []

    def offer_batch(self, datagram_lists, receive_ns) -> None:
        self.datagrams.extend(d for frame in datagram_lists for d in frame)

    def status(self) -> SinkStatus:
        return SinkStatus("recorder", len(self.datagrams), 0, 0, "")


def _frame(model, i: int) -> MarkerFrame:
    frame = make_frame(model, i, extra_ids=HEAD_IDS, drop_ids=SELECTED_IDS if i in HELD else ())
    head = Rotation.from_euler("YXZ", [0.03 * i, -0.02 * i, 0.01 * i])
    pos = head.apply(np.array(frame.positions_mm)) + [2.0 * i, 0.0, -1.0 * i]
    if i in HEAD_LOST:
        pos[-3:-1] = np.nan  # two of the three reference markers: no pose
    return MarkerFrame(i, i * 8333, frame.marker_ids, tuple(map(tuple, pos)))


def _output(model, now_s: list[float]) -> tuple[AvatarOutput, list[Recorder]]:
    receivers = [Recorder(), Recorder(), Recorder()]
    out = AvatarOutput(
        model,
        default_rig(model.layout),
        vmc_targets=[receivers[0]],  # type: ignore[list-item]
        blend_targets=[receivers[1]],  # type: ignore[list-item]
        livelink_targets=[receivers[2]],  # type: ignore[list-item]
        vmc_head=True,
        smoothing_mm2=30.0,
        wall_clock_s=lambda: 1.7e9 + now_s[0],
        monotonic_s=lambda: now_s[0],
    )
    return out, receivers


def test_a_stream_warmed_before_every_frame_sends_the_bytes_of_one_never_warmed() -> None:
    model = build_model()
    pipeline = FramePipeline(model)
    now_s = [0.0]
    plain, plain_rx = _output(model, now_s)
    warmed, warmed_rx = _output(model, now_s)
    # Warmed before its first frame, on a frame with a pose (the contract: nothing
    # changes), it must not take that pose as the head reference.
    other = FramePipeline(model).process_frame(decode_packet(encode_packet(_frame(model, 3))))
    warmed.warm_batch(other)
    flags = []
    for i in range(N_FRAMES):
        now_s[0] = i * 1.0  # the names repeat is due every 3 s
        batch = pipeline.process_frame(decode_packet(encode_packet(_frame(model, i))))
        flags.append(int(batch.flags[0]))
        receive_ns = np.zeros(1, dtype=np.int64)
        plain.offer_batch(batch, receive_ns)
        warmed.offer_batch(batch, receive_ns)
        for _ in range(2):
            warmed.warm_batch(batch)
    assert all(flags[i] & FLAG_HEAD_LOST for i in HEAD_LOST)
    assert all(flags[i] & FLAG_HELD for i in HELD)
    for a, b in zip(plain_rx, warmed_rx, strict=True):
        assert len(a.datagrams) >= N_FRAMES
        assert a.datagrams == b.datagrams
    assert warmed.statuses() == plain.statuses()
    assert warmed.untracked_frames == plain.untracked_frames == len(HEAD_LOST + HELD)


def _attributes(obj: object) -> dict[str, object]:
    """Every attribute of ``obj``, of its clock and of its head reference (arrays copied)."""
    out: dict[str, object] = {}
    for prefix, o in (("", obj), ("clock.", obj.clock), ("head.", obj.head)):  # type: ignore[attr-defined]
        slots = [n for cls in type(o).__mro__ for n in getattr(cls, "__slots__", ())]
        names = [*getattr(o, "__dict__", {}), *slots]
        assert names, type(o)
        for name in names:
            value = getattr(o, name)
            out[prefix + name] = np.array(value) if isinstance(value, np.ndarray) else value
    return out


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)  # type: ignore[arg-type]
    return a is b or a == b


def test_warm_batch_puts_back_every_attribute_it_changes_even_on_an_error() -> None:
    # Not only what the bytes show: any attribute _encode changes (a field added
    # later too) must be restored, the error counters of a failed warm-up
    # included. Each warm-up runs on another frame's batch (the first before any
    # frame), so that what it would set differs from what is there.
    model = build_model()
    pipeline, others = FramePipeline(model), FramePipeline(model)
    now_s = [0.0]
    out, _rx = _output(model, now_s)

    def other_batch(i: int) -> object:  # made when used: a pipeline reuses its buffers
        return others.process_frame(decode_packet(encode_packet(_frame(model, i))))

    def failing_solve(_batch: object) -> None:
        raise RuntimeError("solver bug")

    def warm_changes(batch: object, *, failing: bool) -> list[str]:
        if failing:
            out.weights_of = failing_solve  # type: ignore[assignment,method-assign]
        before = _attributes(out)
        out.warm_batch(batch)  # type: ignore[arg-type]
        after = _attributes(out)
        if failing:
            del out.weights_of
        changed = [k for k in before if k in after and not _same(before[k], after[k])]
        return changed + sorted(set(after) ^ set(before))

    assert warm_changes(other_batch(3), failing=False) == []  # before the first frame
    for i in range(N_FRAMES):
        now_s[0] = i * 1.0
        batch = pipeline.process_frame(decode_packet(encode_packet(_frame(model, i))))
        out.offer_batch(batch, np.zeros(1, dtype=np.int64))
        now_s[0] += 5.0  # the names repeat would be due again
        other = other_batch((i + 7) % N_FRAMES)  # held or head lost where frame i is not
        assert warm_changes(other, failing=i % 4 == 3) == [], f"frame {i}"
    assert out.encode_errors == 0 and out.untracked_frames == len(HEAD_LOST + HELD)


class WarmedSink:
    def __init__(self) -> None:
        self.warmed: list[np.ndarray] = []

    def offer_batch(self, batch, receive_ns) -> None:
        pass

    def warm_batch(self, batch) -> None:
        self.warmed.append(np.array(batch.positions_mm[: batch.count]))


def test_ingest_warm_hands_the_last_batch_to_the_sinks_that_warm() -> None:
    model = build_model(head=())
    sink = WarmedSink()
    stats = ServerStats()
    ingest = Ingest(FramePipeline(model, stats=stats), stats, sinks=[sink], say=lambda _m: None)
    ingest.warm()
    assert sink.warmed == []  # nothing offered yet: nothing to warm
    for i in range(3):
        ingest.on_data("udp", encode_packet(make_frame(model, i)), 0, "test")
    last = FramePipeline(model).process_frame(decode_packet(encode_packet(make_frame(model, 2))))
    ingest.warm()
    assert len(sink.warmed) == 1
    np.testing.assert_array_equal(sink.warmed[0], last.positions_mm[:1])


class QuietSink(BatchSink):
    """A project sink with nothing to warm: it inherits the protocol's no-op."""

    def __init__(self) -> None:
        self.offered = 0

    def offer_batch(self, batch, receive_ns) -> None:
        self.offered += batch.count


def test_a_sink_added_later_is_warmed_beside_one_that_has_nothing_to_warm() -> None:
    # The server adds the avatar output after the Ingest is made (add_sink);
    # the warm list is resolved then, not looked up at every deadline.
    model = build_model(head=())
    first, later, quiet = WarmedSink(), WarmedSink(), QuietSink()
    stats = ServerStats()
    ingest = Ingest(
        FramePipeline(model, stats=stats), stats, sinks=[first, quiet], say=lambda _m: None
    )
    ingest.add_sink(later)
    assert ingest.sinks == (first, quiet, later)
    ingest.on_data("udp", encode_packet(make_frame(model, 0)), 0, "test")
    ingest.warm()
    assert quiet.offered == 1
    assert [len(s.warmed) for s in (first, later)] == [1, 1]


class InstanceWarmedSink:
    """A duck-typed sink whose warm_batch is set on the instance, as a mock's would be."""

    def __init__(self) -> None:
        self.warmed = 0
        self.warm_batch = self._count

    def _count(self, batch) -> None:
        self.warmed += 1

    def offer_batch(self, batch, receive_ns) -> None:
        pass


def test_a_warm_batch_set_on_the_instance_is_warmed_too() -> None:
    model = build_model(head=())
    probe, mock = InstanceWarmedSink(), unittest.mock.Mock(spec=["offer_batch", "warm_batch"])
    stats = ServerStats()
    ingest = Ingest(FramePipeline(model, stats=stats), stats, sinks=[probe], say=lambda _m: None)
    ingest.add_sink(mock)
    ingest.add_sink(QuietSink())  # the protocol's no-op: not in the warm list
    ingest.on_data("udp", encode_packet(make_frame(model, 0)), 0, "test")
    ingest.warm()
    assert probe.warmed == 1 and mock.warm_batch.call_count == 1
    assert len(ingest._warm_batches) == 2
