"""Protocol speed: µs per frame for the hot paths, with python-osc as the OSC baseline.

The service must sustain 20,000 frames/s end to end in Python (50 µs per
frame for everything), so decoding a k = 10 packet should cost a few µs.
Run: ``.venv/bin/python benchmarks/protocol_bench.py``. Prints measured
figures only; nothing here asserts a speed.
"""

from __future__ import annotations

import random
import timeit

import numpy as np
from facestream.protocol.features import FeatureExtractor
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import (
    decode_packet,
    decode_serial,
    encode_packet,
    encode_serial,
)
from facestream.protocol.osc import OscFrameEncoder, OscOutputLayout, unix_to_ntp
from facestream.protocol.replay_log import LogDecoder, LogHeader, encode_header, encode_record
from facestream.protocol.stream import StreamDecoder
from pythonosc.osc_bundle_builder import OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder


def per_call_us(fn, number: int) -> float:
    best = min(timeit.repeat(fn, number=number, repeat=5))
    return best / number * 1e6


def main() -> None:
    rng = random.Random(0)
    k = 10
    frames = [
        MarkerFrame(
            i,
            i * 8333,
            tuple(range(30, 30 + k)),
            tuple(
                (rng.uniform(-50, 50), rng.uniform(-100, 50), rng.uniform(60, 110))
                for _ in range(k)
            ),
        )
        for i in range(2000)
    ]
    f = frames[0]
    packet = encode_packet(f)
    serial = encode_serial(f)
    stream = b"".join(encode_serial(x) for x in frames)

    def stream_decode() -> None:
        dec = StreamDecoder()
        for i in range(0, len(stream), 4096):
            dec.feed(stream[i : i + 4096])
            dec.decode_all()

    header = LogHeader(
        layout_name="face57", rate_hz=120.0, source="bench", framing="udp", start_unix_ns=0
    )
    log = encode_header(header) + b"".join(
        encode_record(x.device_time_us, encode_packet(x)) for x in frames
    )

    def log_decode() -> None:
        dec = LogDecoder()
        dec.feed(log)
        for _ in dec.events():
            pass
        dec.close()

    print(f"marker packet, k = {k} ({len(packet)} bytes, serial {len(serial)} bytes)")
    print(
        f"  encode_packet            {per_call_us(lambda: encode_packet(f), 20000):7.2f} µs/frame"
    )
    print(
        f"  encode_serial            {per_call_us(lambda: encode_serial(f), 20000):7.2f} µs/frame"
    )
    dp = per_call_us(lambda: decode_packet(packet), 20000)
    ds = per_call_us(lambda: decode_serial(serial), 20000)
    print(f"  decode_packet            {dp:7.2f} µs/frame")
    print(f"  decode_serial            {ds:7.2f} µs/frame")
    sd = per_call_us(stream_decode, 5) / len(frames)
    print(f"  StreamDecoder (4 KiB chunks) {sd:7.2f} µs/frame  ({1e6 / sd:,.0f} frames/s)")
    ld = per_call_us(log_decode, 5) / len(frames)
    print(f"  LogDecoder (udp records)     {ld:7.2f} µs/frame")

    names = [f"M{i:02d}" for i in range(57)]
    pos = np.random.default_rng(0).normal(0, 40, size=(57, 3))
    features = [10.0, 48.0, 2.0, 0.5]
    head = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    enc = OscFrameEncoder(OscOutputLayout(), names)
    t = 1_700_000_000.25
    ntp = unix_to_ntp(t)

    def ours() -> list[bytes]:
        return enc.encode(1, pos, timetag=ntp, flags=0, features_mm=features, head_pose=head)

    def python_osc() -> bytes:
        bundle = OscBundleBuilder(t)
        m = OscMessageBuilder("/face/frame")
        m.add_arg(1, "i")
        m.add_arg(0, "i")
        bundle.add_content(m.build())
        m = OscMessageBuilder("/face/markers")
        for v in pos.ravel().tolist():
            m.add_arg(v, "f")
        bundle.add_content(m.build())
        m = OscMessageBuilder("/face/features")
        for v in features:
            m.add_arg(v, "f")
        bundle.add_content(m.build())
        m = OscMessageBuilder("/face/head")
        for v in head:
            m.add_arg(v, "f")
        bundle.add_content(m.build())
        return bundle.build().dgram

    assert len(ours()[0]) == len(python_osc())
    a = per_call_us(ours, 5000)
    b = per_call_us(python_osc, 500)
    print(f"OSC compact bundle, 57 markers + features + head ({len(ours()[0])} bytes)")
    print(f"  protocol.osc             {a:7.2f} µs/frame")
    print(f"  python-osc builders      {b:7.2f} µs/frame   (python-osc / ours = {b / a:.1f}x)")

    ex = FeatureExtractor(
        ["LIP_UC", "LIP_LC", "NBR", "LIP_LCN", "LIP_RC", "CHIN_C"] + names[6:], pos
    )
    out = np.empty(4)
    fe = per_call_us(lambda: ex.compute(pos, out), 20000)
    print(f"features (4 values)        {fe:7.2f} µs/frame")


if __name__ == "__main__":
    main()
