"""Clear bridge errors: every wrong OSC input gets its reason printed, per source,
on the status line and in the summary; and the stream's measured rate."""

from __future__ import annotations

import asyncio
import struct

import numpy as np
import pytest
from facestream.protocol.osc import osc_string
from facestream.service.rate_check import StreamRateMonitor
from facestream.service.results import BatchResult
from facestream.service.status import ServerStats, StatusSnapshot, format_status
from service_helpers import build_model, running_server, status_fields

TIMEOUT_S = 30.0


def _message(tags: str, *args: tuple[str, object]) -> bytes:
    body = b"".join(struct.pack(">" + fmt, value) for fmt, value in args)
    return osc_string("/face/in/markers") + osc_string(tags) + body


def _one_marker(id_fmt: str = "i", xyz_fmt: str = "f") -> list[tuple[str, object]]:
    return [(id_fmt, 36.0 if id_fmt == "f" else 36), (xyz_fmt, 1.0), (xyz_fmt, 2.0),
            (xyz_fmt, 3.0)]


#: Each wrong input a bridge sends, and the words the operator must read for it.
WRONG_INPUTS = {
    "address": (
        osc_string("/face/markers") + osc_string(",i") + struct.pack(">i", 1),
        "OSC address '/face/markers' is not '/face/in/markers'",
    ),
    "doubles": (
        _message(",iiddd", ("i", 1), *_one_marker(xyz_fmt="d")),
        "send the coordinates as float32 ('f')",
    ),
    "float-ids": (
        _message(",iffff", ("i", 1), *_one_marker(id_fmt="f")),
        "the marker ids are floats ('f', as Pd and Max send numbers)",
    ),
    "float-frame": (
        _message(",fifff", ("f", 1.0), *_one_marker()),
        "the frame number is a float ('f'): send it as int32 ('i')",
    ),
    "int64-frame": (
        _message(",hifff", ("q", 1 << 33), *_one_marker()),
        "frame number 8589934592 (int64 'h') does not fit the u32 counter",
    ),
}


def test_the_reasons_are_counted_per_source_and_the_last_is_kept() -> None:
    stats = ServerStats()
    stats.count_corrupt("type", "type tags ',iiddd': doubles ('d') are not accepted", "osc :9101")
    stats.count_corrupt("length", "12 argument bytes, type tags need 20", "osc :9101")
    stats.count_corrupt("crc", "CRC mismatch", "udp :9100")
    note = stats.corrupt_note()
    assert note == (
        "osc :9101: length 1, type 1; last: length: 12 argument bytes, type tags need 20"
        " / udp :9100: crc 1; last: crc: CRC mismatch"
    )
    snap = StatusSnapshot(1.0, 0, 0, 0.0, 3, {}, 0, 0, 0.0, 0.0, (), "ok", corrupt_note=note)
    fields = status_fields(format_status(snap))
    assert "corrupt 3" in fields  # the count stays a field of its own
    assert f"corrupt by reason: {note}" in fields


@pytest.mark.asyncio
async def test_each_wrong_type_osc_input_gets_its_reason_printed() -> None:
    model = build_model()
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=["osc://127.0.0.1:0"]) as srv,
    ):
        tx = await srv.udp_sender()
        for n, (datagram, words) in enumerate(WRONG_INPUTS.values(), start=1):
            tx.sendto(datagram)
            await srv.wait_for_status(
                lambda fields, n=n, words=words: f"corrupt {n}" in fields
                and any(f.startswith("corrupt by reason:") and words in f for f in fields)
            )
        summary = await srv.stop()
    assert summary.corrupt == len(WRONG_INPUTS)
    last_words = list(WRONG_INPUTS.values())[-1][1]
    assert f"type {len(WRONG_INPUTS)}; last: type: " in summary.text
    assert last_words in summary.text


def _batch(times_us: np.ndarray) -> BatchResult:
    n = times_us.shape[0]
    batch = BatchResult(n, n, 1)
    batch.count = n
    batch.device_times_us[:n] = times_us
    return batch


@pytest.mark.parametrize("rate_hz", [100.0, 200.0])
def test_a_stream_at_another_rate_than_the_model_is_said_once(rate_hz: float) -> None:
    said: list[str] = []
    monitor = StreamRateMonitor(120.0, say=said.append)
    times = np.round(np.arange(600) * 1e6 / rate_hz).astype(np.int64)
    monitor.offer_batch(_batch(times[:300]), np.zeros(300, dtype=np.int64))
    for t in times[300:]:  # then live, a frame at a time
        monitor.offer_batch(_batch(np.array([t])), np.zeros(1, dtype=np.int64))
    assert monitor.rate_hz == pytest.approx(rate_hz, rel=1e-3)
    assert len(said) == 1
    assert said[0].startswith(f"STREAM RATE {rate_hz:.1f} Hz (from the device times) differs "
                              "from the model's 120 Hz")
    assert monitor.note() == f"STREAM RATE {rate_hz:.1f} Hz, model 120 Hz"
    assert monitor.summary_line() == (
        f"stream rate (device times) {rate_hz:.1f} Hz; DIFFERS from the model's 120 Hz"
    )


def test_gaps_and_a_reset_do_not_move_the_measured_rate() -> None:
    said: list[str] = []
    monitor = StreamRateMonitor(200.0, say=said.append)
    times = np.round(np.arange(400) * 5000.0).astype(np.int64)
    times = np.delete(times, [50, 51, 52, 200])  # lost frames
    times[300:] -= times[300] - 10  # a device reset: the clock starts again
    monitor.offer_batch(_batch(times), np.zeros(times.shape[0], dtype=np.int64))
    assert monitor.summary_line() == (
        "stream rate (device times) 200.0 Hz; matches the model's 200 Hz"
    )
    assert said == [] and monitor.note() == ""


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("mode", "expected"),
    [("int", [(1 << 24) + 1]), ("split", [256, 1]), ("string", ["0016777217"])],
)
async def test_serve_sends_the_frame_number_as_osc_frame_number_says(
    mode: str, expected: list[object]
) -> None:
    from facestream.protocol.frames import MarkerFrame
    from facestream.protocol.marker_packet import encode_packet
    from service_helpers import make_frame, osc_messages

    model = build_model()
    number = (1 << 24) + 1  # the first frame number a Pd float cannot hold
    frame = make_frame(model, 3)
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, osc_frame_number=mode) as srv,
    ):
        tx = await srv.udp_sender()
        tx.sendto(encode_packet(MarkerFrame(number, 25_000, frame.marker_ids, frame.positions_mm)))
        await srv.wait_for_frames(1)
    args = osc_messages(srv.datagrams[0])["/face/frame"]
    assert args[:-1] == expected  # then the flags


def test_lsl_announces_a_replays_own_rate_only_where_every_source_is_a_replay_at_it(
    tmp_path,
) -> None:
    from facestream.protocol.marker_packet import encode_packet
    from facestream.protocol.replay_log import LogHeader
    from facestream.service.logfile import LogWriter
    from facestream.service.rate_check import announced_rate_hz
    from service_helpers import make_frame

    model = build_model()

    def log(name: str, period_us: int) -> str:
        # The header says 120 Hz, as a recording made with a 120 Hz model does;
        # the device times are what count.
        header = LogHeader(layout_name="face57", rate_hz=120.0, source="t", framing="udp",
                           start_unix_ns=0)
        with LogWriter(tmp_path / name, header) as w:
            for i in range(50):
                f = make_frame(model, i)
                w.append(i * period_us, encode_packet(type(f)(i, i * period_us, f.marker_ids,
                                                              f.positions_mm)))
        return f"replay://{tmp_path / name}?speed=0"

    at_100, at_120, at_200 = log("a.log", 10_000), log("b.log", 8333), log("c.log", 5000)
    rate, note = announced_rate_hz(120.0, [at_100])
    assert rate == 100.0
    assert note == "LSL announces 100 Hz, the replayed log's device rate, not the model's 120 Hz"
    assert announced_rate_hz(120.0, [at_100, at_100]) == (100.0, note)
    assert announced_rate_hz(120.0, [at_120]) == (120.0, None)  # within 2 %: the model's
    assert announced_rate_hz(120.0, [at_100, at_200]) == (120.0, None)  # they disagree
    # A live source: its rate is measured by the LSL sink once it streams.
    assert announced_rate_hz(120.0, [at_100, "udp://127.0.0.1:0"]) == (None, None)
    assert announced_rate_hz(120.0, [f"replay://{tmp_path / 'none.log'}"]) == (120.0, None)
    assert announced_rate_hz(120.0, []) == (120.0, None)
