"""The hex test vectors of docs/protocol.md, checked against the code.

Each marker-packet vector is checked four ways: encode (packet and serial,
byte for byte), decode_packet, and the stream decoder fed the serial bytes
whole, one byte at a time, and with garbage before and after.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from facestream.protocol.frames import FrameRun, MarkerFrame, frames_equal
from facestream.protocol.marker_packet import (
    decode_packet,
    decode_serial,
    encode_packet,
    encode_serial,
)
from facestream.protocol.osc import (
    OscFrameEncoder,
    OscOutputLayout,
    decode_osc_input,
    encode_osc_bundle,
    encode_osc_input,
)
from facestream.protocol.replay_log import (
    LogDecoder,
    LogHeader,
    LogRecord,
    decode_header,
    encode_header,
    encode_record,
)
from facestream.protocol.stream import CorruptFrame, StreamDecoder
from protocol_spec_vectors import floats, load_vectors, stream_bytes
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

PACKETS = load_vectors("vector")
LOGS = load_vectors("log-vector")
OSCS = load_vectors("osc-vector")
STREAMS = load_vectors("stream-vector")


def _f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


def frame_of(vec: dict, *, rounded: bool = False) -> MarkerFrame:
    markers = vec["markers"]
    pos = tuple(tuple(_f32(c) if rounded else c for c in p) for _, p in markers)
    return MarkerFrame(
        int(vec["frame_number"]),
        int(vec.get("device_time_us", "0")),
        tuple(m for m, _ in markers),
        pos,
    )


def test_spec_has_the_required_vectors() -> None:
    assert {"two-markers", "occluded", "zero-bytes"} <= set(PACKETS)
    assert {"header", "record"} <= set(LOGS)
    assert {"compact-two-markers", "input-bare", "input-bundle"} <= set(OSCS)
    assert {"overflow-after-packet", "overflow-drops"} <= set(STREAMS)


@pytest.mark.parametrize("name", sorted(PACKETS))
def test_encode_matches_spec(name: str) -> None:
    vec = PACKETS[name]
    frame = frame_of(vec)
    assert encode_packet(frame).hex() == vec["packet"]
    assert encode_serial(frame).hex() == vec["serial"]


@pytest.mark.parametrize("name", sorted(PACKETS))
def test_decode_matches_spec(name: str) -> None:
    vec = PACKETS[name]
    expected = frame_of(vec, rounded=True)
    assert frames_equal(decode_packet(bytes.fromhex(vec["packet"])), expected)
    assert frames_equal(decode_serial(bytes.fromhex(vec["serial"])), expected)


def _feed_whole(data: bytes) -> list:
    dec = StreamDecoder()
    dec.feed(data)
    return list(dec.events())


def _feed_bytewise(data: bytes) -> list:
    dec = StreamDecoder()
    out = []
    for i in range(len(data)):
        dec.feed(data[i : i + 1])
        out.extend(dec.events())
    return out


@pytest.mark.parametrize("feed", [_feed_whole, _feed_bytewise], ids=["whole", "bytewise"])
@pytest.mark.parametrize("name", sorted(PACKETS))
def test_stream_decoder_on_spec_vector(name: str, feed) -> None:
    vec = PACKETS[name]
    events = feed(bytes.fromhex(vec["serial"]))
    assert len(events) == 1
    assert frames_equal(events[0], frame_of(vec, rounded=True))


@pytest.mark.parametrize("name", sorted(PACKETS))
def test_stream_decoder_with_garbage_around(name: str) -> None:
    vec = PACKETS[name]
    serial = bytes.fromhex(vec["serial"])
    garbage = b"\x13\x37\xfe\x01\x02"  # junk that is not a valid frame
    for feed in (_feed_whole, _feed_bytewise):
        # Junk before: one corrupt report, then the frame. Junk after without a
        # delimiter stays buffered (no event); with a delimiter it is reported.
        events = feed(garbage + b"\x00" + serial + garbage)
        assert [type(e) for e in events] == [CorruptFrame, MarkerFrame]
        assert events[0].skipped_bytes == len(garbage)
        assert frames_equal(events[1], frame_of(vec, rounded=True))
        events = feed(serial + garbage + b"\x00" + serial)
        assert [type(e) for e in events] == [MarkerFrame, CorruptFrame, MarkerFrame]


def test_occluded_vector_uses_canonical_nan() -> None:
    packet = bytes.fromhex(PACKETS["occluded"]["packet"])
    assert packet.count(b"\x00\x00\xc0\x7f") == 3


def test_zero_bytes_vector_really_has_zeros() -> None:
    packet = bytes.fromhex(PACKETS["zero-bytes"]["packet"])
    serial = bytes.fromhex(PACKETS["zero-bytes"]["serial"])
    assert packet.count(0) > 20
    assert serial.count(0) == 1 and serial.endswith(b"\x00")


def test_long_run_vector_has_a_full_cobs_block() -> None:
    serial = bytes.fromhex(PACKETS["long-run"]["serial"])
    assert b"\xff" in serial[:5]


def _report(event: MarkerFrame | CorruptFrame) -> str:
    if isinstance(event, CorruptFrame):
        return f"{event.reason.value} {event.skipped_bytes}"
    return f"frame {event.frame_number}"


def _reports_by_events(chunks: list[bytes]) -> list[str]:
    dec = StreamDecoder()
    out = []
    for chunk in chunks:
        dec.feed(chunk)
        out.extend(_report(e) for e in dec.events())
    return out


def _reports_by_batches(chunks: list[bytes]) -> list[str]:
    out = []
    for e in StreamDecoder().decode_chunks(chunks):
        out.extend(map(_report, e.to_frames()) if isinstance(e, FrameRun) else [_report(e)])
    return out


@pytest.mark.parametrize("name", sorted(STREAMS))
def test_stream_vector(name: str) -> None:
    vec = STREAMS[name]
    chunks = [stream_bytes(c) for c in vec["chunk"]]
    assert _reports_by_events(chunks) == vec["event"]
    assert _reports_by_batches(chunks) == vec["event"]
    whole = [t.strip() for t in vec["whole"].split(",")]
    assert _reports_by_events([b"".join(chunks)]) == whole
    assert _reports_by_batches([b"".join(chunks)]) == whole


def test_stream_vectors_use_the_packet_vectors() -> None:
    serial = {bytes.fromhex(v["serial"]) for v in PACKETS.values()}
    data = stream_bytes(" ".join(STREAMS["overflow-after-packet"]["chunk"]))
    assert sum(s in data for s in serial) == 2


# ----------------------------------------------------------------- replay log


def test_log_header_vector() -> None:
    vec = LOGS["header"]
    header = LogHeader(
        layout_name=vec["layout_name"],
        rate_hz=float(vec["rate_hz"]),
        source=vec["source"],
        framing=vec["framing"],
        start_unix_ns=int(vec["start_unix_ns"]),
        model_id=vec["model_id"],
    )
    data = bytes.fromhex(vec["bytes"])
    assert encode_header(header) == data
    decoded, size = decode_header(data)
    assert size == len(data)
    assert decoded == header
    assert decoded.start_time_utc == "2023-11-14T22:13:20.000000Z"


def test_log_record_vector() -> None:
    vec = LOGS["record"]
    payload = bytes.fromhex(vec["payload"])
    assert payload.hex() == PACKETS["two-markers"]["packet"]
    data = bytes.fromhex(vec["bytes"])
    assert encode_record(int(vec["receive_time_us"]), payload) == data
    dec = LogDecoder()
    dec.feed(bytes.fromhex(LOGS["header"]["bytes"]) + data)
    events = list(dec.events())
    assert events[1] == LogRecord(int(vec["receive_time_us"]), payload)
    assert not dec.close().truncated


# ------------------------------------------------------------------------ OSC


def test_osc_output_vector_byte_for_byte() -> None:
    vec = OSCS["compact-two-markers"]
    enc = OscFrameEncoder(OscOutputLayout(), vec["marker_names"].split())
    datagrams = enc.encode(
        int(vec["frame_number"]),
        np.array(floats(vec["positions"])).reshape(-1, 3),
        timetag=int(vec["timetag_ntp"], 16),
        flags=int(vec["flags"]),
        features_mm=floats(vec["features"]),
        head_pose=floats(vec["head"]),
    )
    assert [d.hex() for d in datagrams] == [vec["datagram"]]


def test_osc_output_vector_parses_with_python_osc() -> None:
    vec = OSCS["compact-two-markers"]
    bundle = OscBundle(bytes.fromhex(vec["datagram"]))
    assert bundle.timestamp == pytest.approx(1_700_000_000.5)
    messages = list(bundle)
    assert [m.address for m in messages] == [
        "/face/frame",
        "/face/markers",
        "/face/features",
        "/face/head",
    ]
    assert messages[0].params == [1, 0]
    assert messages[1].params == pytest.approx(floats(vec["positions"]))
    assert messages[2].params == pytest.approx(floats(vec["features"]))
    assert messages[3].params == pytest.approx(floats(vec["head"]))


def test_osc_input_vectors() -> None:
    bare = OSCS["input-bare"]
    frame = frame_of(bare)
    assert encode_osc_input(frame).hex() == bare["datagram"]
    got = decode_osc_input(bytes.fromhex(bare["datagram"]), receive_time_us=123)
    assert frames_equal(got, MarkerFrame(7, 123, frame.marker_ids, frame.positions_mm))
    assert OscMessage(bytes.fromhex(bare["datagram"])).params[:2] == [7, 36]

    wrapped = OSCS["input-bundle"]
    datagram = encode_osc_bundle(int(wrapped["timetag_ntp"], 16), [encode_osc_input(frame)])
    assert datagram.hex() == wrapped["datagram"]
    got = decode_osc_input(datagram)
    assert got.device_time_us == int(wrapped["device_time_us"])
    assert got.marker_ids == frame.marker_ids
