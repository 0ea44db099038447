"""Protocol speed: µs per frame for the hot paths, each beside a baseline.

The service must sustain 20,000 frames/s end to end in Python (50 µs per
frame for everything), so decoding a k = 10 packet should cost a few µs.
Run: ``.venv/bin/python benchmarks/protocol_bench.py``. Prints measured
figures only; nothing here asserts a speed.

Baselines: python-osc's builders for OSC output, and for the batch decoders
the service's former ``service/fastpath.py`` (``PacketBatchDecoder.decode``
then ``stack_run``), imported if it exists, else loaded from git history at
:data:`BASELINE_COMMIT`, as is the OSC encoder of that commit for
``OscFrameEncoder.encode``; a comparison is skipped when git cannot give it.
"""

from __future__ import annotations

import importlib.util
import random
import timeit
from types import ModuleType
from typing import Any

import numpy as np
from facestream.protocol.batch import decode_datagrams
from facestream.protocol.clock import CaptureClock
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
from git_baseline import load_module
from pythonosc.osc_bundle_builder import OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

BASELINE_COMMIT = "0ea9d41e1cc24d5ad123732024b85a2bd13e3f9d"
"""The last commit with ``service/fastpath.py`` (the batch decoders' baseline)
and the single-module ``protocol/osc.py`` (the OSC encoder's)."""


def per_call_us(fn, number: int) -> float:
    best = min(timeit.repeat(fn, number=number, repeat=5))
    return best / number * 1e6


def load_from_git(path: str, name: str, package: str | None = None) -> ModuleType | None:
    """The module at ``path`` as of :data:`BASELINE_COMMIT`, or None if git cannot give it."""
    return load_module(BASELINE_COMMIT, path, name, package)


def load_fastpath() -> ModuleType | None:
    """The former ``facestream.service.fastpath``, or None if it cannot be had."""
    try:
        return importlib.import_module("facestream.service.fastpath")
    except ImportError:
        return load_from_git("service/fastpath.py", "fastpath_baseline")


def bench_batches() -> None:
    """decode_datagrams / decode_chunks against the fastpath baseline, k = 14."""
    rng = random.Random(1)
    k, total = 14, 10_000
    ids = tuple(range(30, 30 + k))
    frames = [
        MarkerFrame(
            i,
            i * 8333,
            ids,
            tuple((rng.uniform(-50, 50), rng.uniform(-100, 50), rng.uniform(60, 110))
                  for _ in range(k)),
        )
        for i in range(total)
    ]
    datagrams = [encode_packet(f) for f in frames]
    chunks = [encode_serial(f) for f in frames]  # one packet per serial read
    fastpath = load_fastpath()
    print(f"batch decoding, {total} packets, k = {k}, µs/frame (best of 5)")
    if fastpath is None:
        print("  (baseline service/fastpath.py unavailable: no comparison)")

    def ours_udp(batch: int) -> None:
        for i in range(0, total, batch):
            decode_datagrams(datagrams[i : i + batch])

    def ours_serial(batch: int) -> None:
        dec = StreamDecoder()
        for i in range(0, total, batch):
            dec.decode_chunks(chunks[i : i + batch])

    def base(kind: str, payloads: list[bytes], batch: int) -> None:
        assert fastpath is not None
        dec = fastpath.PacketBatchDecoder(kind)
        stack_run = fastpath.stack_run
        for i in range(0, total, batch):
            items: list[Any] = dec.decode(payloads[i : i + batch], 0)
            stack_run(items)

    for batch in (1, 1000):
        for kind, payloads, ours in (
            ("udp", datagrams, ours_udp),
            ("serial", chunks, ours_serial),
        ):
            name = "decode_datagrams" if kind == "udp" else "decode_chunks"
            a = per_call_us(lambda ours=ours, batch=batch: ours(batch), 1) / total
            line = f"  {name:17s} batch {batch:4d}  {a:6.2f}"
            if fastpath is not None:
                b = per_call_us(lambda k=kind, p=payloads, n=batch: base(k, p, n), 1) / total
                line += f"   fastpath {b:6.2f}   (fastpath / ours = {b / a:.2f}x)"
            print(line)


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
    old_osc = load_from_git("protocol/osc.py", "facestream.protocol._osc_baseline",
                            "facestream.protocol")
    if old_osc is not None:
        old_enc = old_osc.OscFrameEncoder(old_osc.OscOutputLayout(), names)

        def before() -> list[bytes]:
            return old_enc.encode(1, pos, timetag=ntp, flags=0, features_mm=features,
                                  head_pose=head)

        assert before() == ours()
        c = min(per_call_us(before, 5000), per_call_us(before, 5000))
        a = min(a, per_call_us(ours, 5000))
        ratio = f"(before / now = {c / a:.2f}x)"
        print(f"  osc.py at {BASELINE_COMMIT[:7]}      {c:7.2f} µs/frame   {ratio}")
    n = 1000
    rng = np.random.default_rng(1)
    batch = {
        "positions_mm": rng.normal(0, 40, size=(n, 57, 3)),
        "timetags_s": t + np.arange(n) * 0.0083,
        "flags": np.zeros(n, dtype=np.int64),
        "features_mm": rng.normal(size=(n, 4)),
        "head_poses": rng.normal(size=(n, 7)),
        "head_valid": np.ones(n, dtype=bool),
    }
    numbers = np.arange(n)

    def batch_encode() -> None:
        enc.encode_batch(numbers, **batch)

    def one_by_one() -> None:
        for i in range(n):
            enc.encode(i, batch["positions_mm"][i], timetag=float(batch["timetags_s"][i]),
                       flags=0, features_mm=batch["features_mm"][i],
                       head_pose=batch["head_poses"][i])

    d = per_call_us(batch_encode, 3) / n
    e = per_call_us(one_by_one, 3) / n
    ratio = f"(encode per frame / batch = {e / d:.1f}x)"
    print(f"  encode_batch, {n} frames  {d:7.2f} µs/frame   {ratio}")
    clock = CaptureClock()
    times = (np.arange(n, dtype=np.uint64) * 8333).astype(np.uint64)
    ck = per_call_us(lambda: clock.capture_times_s(times, t), 20) / n
    print(f"capture clock, {n} frames    {ck:7.2f} µs/frame")

    ex = FeatureExtractor(
        ["LIP_UC", "LIP_LC", "NBR", "LIP_LCN", "LIP_RC", "CHIN_C"] + names[6:], pos
    )
    out = np.empty(4)
    fe = per_call_us(lambda: ex.compute(pos, out), 20000)
    print(f"features (4 values)        {fe:7.2f} µs/frame")
    bench_batches()


if __name__ == "__main__":
    main()
