"""The wire flags of a batch are computed once and shared by every output.

``BatchResult.wire_flags`` composes the state bits and the unobserved count
(:mod:`facestream.protocol.frame_flags`) for the whole batch the first time a
sink asks; OSC, LSL and the web console read the same array. The cache must
follow the reused buffers: the next ``process_batch``, even of as many
frames, gives the next batch's flags.
"""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.frame_flags import FLAG_HELD, wire_flag, wire_flags
from facestream.protocol.frames import MarkerFrame
from facestream.service import results
from facestream.service.osc_output import ModelOscEncoder
from facestream.service.pipeline import ArrayRun, FramePipeline
from facestream.service.results import BatchResult
from service_helpers import build_model, make_frame, osc_messages


def _run(frames: list[MarkerFrame]) -> ArrayRun:
    return ArrayRun(
        frames[0].marker_ids,
        np.array([f.frame_number for f in frames], dtype=np.int64),
        np.array([f.device_time_us for f in frames], dtype=np.int64),
        np.array([f.positions_mm for f in frames], dtype=np.float64),
    )


def _held(model, i: int) -> MarkerFrame:
    """Frame ``i`` with every selected marker hidden: nothing to fill from, so held."""
    frame = make_frame(model, i)
    nan = (float("nan"),) * 3
    return MarkerFrame(i, frame.device_time_us, frame.marker_ids, (nan,) * len(frame.marker_ids))


@pytest.mark.parametrize("count", [1, 5])
def test_the_next_batch_of_as_many_frames_gets_its_own_wire_flags(count: int) -> None:
    model = build_model(head=())
    pipe = FramePipeline(model)
    first = pipe.process_batch(_run([make_frame(model, i) for i in range(count)]))
    assert first.wire_flags().tolist() == [0] * count
    again = pipe.process_batch(_run([_held(model, count + i) for i in range(count)]))
    assert again is first  # the same buffers, the same count: only count's setter clears it
    want = wire_flags(again.flags[:count], again.n_missing[:count]).tolist()
    assert again.wire_flags().tolist() == want
    assert [again.wire_flag(i) for i in range(count)] == want
    assert all(f & FLAG_HELD and f >> 8 == model.k for f in want)


def test_a_batch_of_one_gives_what_the_scalar_rule_gives() -> None:
    batch = BatchResult(4, 2, 1)
    for flags, n_missing in [(0, 0), (1 | 4, 3), (2 | 8 | 16, 300), (4, -1)]:
        batch.count = 1
        batch.flags[0], batch.n_missing[0] = flags, n_missing
        assert batch.wire_flag(0) == wire_flag(flags, n_missing)
        assert batch.wire_flags().tolist() == [wire_flag(flags, n_missing)]
    batch.count = 3
    batch.flags[:3] = [1, 2, 4]
    batch.n_missing[:3] = [1, 256, 0]
    want = wire_flags([1, 2, 4], [1, 256, 0]).tolist()
    assert [batch.wire_flag(i) for i in range(3)] == want
    assert batch.wire_flags().tolist() == want


class _Client:
    """A web console client that keeps the messages it is sent."""

    def __init__(self) -> None:
        self.messages: list[bytes] = []

    def put(self, message: bytes) -> None:
        self.messages.append(message)


@pytest.mark.parametrize("count", [1, 12])
def test_osc_lsl_and_the_web_console_send_the_batchs_one_computation(
    monkeypatch: pytest.MonkeyPatch, count: int
) -> None:
    pytest.importorskip("pylsl")
    pytest.importorskip("aiohttp")
    from facestream.protocol.console_frames import decode_console_message
    from facestream.service.lsl_output import LslSink
    from facestream.service.status import LatencyRecorder
    from facestream.service.web_console import WebConsoleSink

    # The batch's rule, counted and marked with a reserved bit (16): a sink
    # that composed the flags itself would send them without it.
    calls: list[int] = []

    def batch_rule(flags, n_missing):
        calls.append(len(flags))
        return wire_flags(flags, n_missing) | 16

    def frame_rule(flags: int, n_missing: int) -> int:
        calls.append(1)
        return wire_flag(flags, n_missing) | 16

    monkeypatch.setattr(results, "wire_flags", batch_rule)
    monkeypatch.setattr(results, "wire_flag", frame_rule)
    model = build_model(head=())
    frames = [make_frame(model, i, occlude=i % 3 if i % 2 else None) for i in range(12)]
    frames[0], frames[4] = _held(model, 0), _held(model, 4)
    pipe = FramePipeline(model)
    batch = pipe.process_batch(_run(frames[:count]))
    want = (wire_flags(batch.flags[:count], batch.n_missing[:count]) | 16).tolist()
    assert want[0] & FLAG_HELD and (count == 1 or not want[1] & FLAG_HELD)

    encoder = ModelOscEncoder(model, wall_clock_s=lambda: 1_800_000_000.0)
    sent = [osc_messages(d[0])["/face/frame"][1] for d in encoder.encode_batch(batch)]
    labels = [f"{name}_{axis}" for name in model.layout.names for axis in "xyz"]
    lsl = LslSink(
        labels,
        120.0,
        name="facestream-wire-flags-test",
        model_id="t",
        frame_info=False,
        settle_s=0.0,
    )
    lsl.offer_batch(batch, np.zeros(count, dtype=np.int64))  # not started: samples are queued
    queued = [lsl.queue.popleft()[1][-1] for _ in range(len(lsl.queue))]
    stats = pipe.stats
    web = WebConsoleSink(
        "127.0.0.1", 0, model=model, pipeline=pipe, stats=stats, latency=LatencyRecorder()
    )
    client = _Client()
    web.clients.add(client)  # type: ignore[arg-type]
    web.offer_batch(batch, np.zeros(count, dtype=np.int64))
    web._flush()  # not started: no loop timer, so the flush is driven here
    shown = decode_console_message(client.messages[-1])

    assert calls == [count]
    assert sent == want
    assert queued == np.array(want, dtype=np.float32).tolist()
    assert shown.flags == want[-1]
