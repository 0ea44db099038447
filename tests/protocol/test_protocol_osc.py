"""OSC output layouts (parsed back with python-osc), splitting, and OSC input."""

from __future__ import annotations

import contextlib
import math
import struct

import numpy as np
import pytest
from facestream.protocol.errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from facestream.protocol.frames import MarkerFrame, frames_equal
from facestream.protocol.osc import (
    OscFrameEncoder,
    OscOutputLayout,
    decode_osc_input,
    encode_osc_bundle,
    encode_osc_input,
    encode_osc_message,
    ntp_to_unix,
    osc_string,
    unix_to_ntp,
)
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

NAMES57 = [f"M{i:02d}" for i in range(57)]
RNG = np.random.default_rng(3)
POS57 = np.round(RNG.normal(0, 40, size=(57, 3)), 2)
FEATURES = [10.5, 48.25, 2.0, -0.5]
HEAD = [1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0]
T = 1_700_000_123.25


def f32(values) -> list[float]:
    arr = np.asarray(values, dtype=np.float64).ravel()
    return arr.astype(np.float32).astype(np.float64).tolist()


def messages(datagrams: list[bytes]) -> list[OscMessage]:
    out: list[OscMessage] = []
    for d in datagrams:
        if OscBundle.dgram_is_bundle(d):
            out.extend(OscBundle(d))
        else:
            out.append(OscMessage(d))
    return out


def test_osc_strings() -> None:
    assert osc_string("") == b"\x00\x00\x00\x00"
    assert osc_string("abc") == b"abc\x00"
    assert osc_string("abcd") == b"abcd\x00\x00\x00\x00"
    with pytest.raises(LocalProtocolError, match="ASCII"):
        osc_string("é")


def test_ntp_conversion() -> None:
    assert unix_to_ntp(0.0) == 2_208_988_800 << 32
    assert unix_to_ntp(1.5) == ((2_208_988_801) << 32) | 0x80000000
    assert ntp_to_unix(unix_to_ntp(T)) == pytest.approx(T, abs=1e-9)
    with pytest.raises(LocalProtocolError, match="no NTP timetag"):
        unix_to_ntp(math.nan)


def test_compact_default_layout_is_one_bundle_under_1472() -> None:
    enc = OscFrameEncoder(OscOutputLayout(regions=True), NAMES57, n_regions=10)
    regions = RNG.normal(size=(10, 3))
    datagrams = enc.encode(
        2**32 - 1,
        POS57,
        timetag=T,
        flags=1,
        features_mm=FEATURES,
        head_pose=HEAD,
        regions_mm=regions,
    )
    assert len(datagrams) == 1 and len(datagrams[0]) <= 1472
    bundle = OscBundle(datagrams[0])
    assert bundle.timestamp == pytest.approx(T)
    msgs = list(bundle)
    assert [m.address for m in msgs] == [
        "/face/frame",
        "/face/markers",
        "/face/features",
        "/face/head",
        "/face/regions",
    ]
    assert msgs[0].params == [-1, 1]  # u32 0xFFFFFFFF travels as int32 -1
    assert msgs[1].params == f32(POS57)
    assert msgs[2].params == f32(FEATURES)
    assert msgs[3].params == f32(HEAD)
    assert msgs[4].params == f32(regions)


def test_head_and_features_are_optional() -> None:
    enc = OscFrameEncoder(OscOutputLayout(), NAMES57)
    msgs = messages(enc.encode(3, POS57, timetag=T))
    assert [m.address for m in msgs] == ["/face/frame", "/face/markers"]


def test_ntp_int_timetag_is_used_verbatim() -> None:
    enc = OscFrameEncoder(OscOutputLayout(), NAMES57)
    (d,) = enc.encode(3, POS57, timetag=0x0123456789ABCDEF)
    assert d[8:16] == bytes.fromhex("0123456789abcdef")
    with pytest.raises(LocalProtocolError, match="not bool"):
        enc.encode(3, POS57, timetag=True)


def test_per_marker_layout_splits_into_bundles_with_one_timetag() -> None:
    names = ["LIP_UC", "LIP_LCN"] + NAMES57[2:]
    enc = OscFrameEncoder(OscOutputLayout.per_marker(), names)
    datagrams = enc.encode(9, POS57, timetag=T, features_mm=FEATURES)
    assert len(datagrams) > 1 and all(len(d) <= 1472 for d in datagrams)
    assert {d[8:16] for d in datagrams} == {unix_to_ntp(T).to_bytes(8, "big")}
    msgs = messages(datagrams)
    assert msgs[0].address == "/face/frame"
    marker_msgs = [m for m in msgs if m.address.startswith("/face/marker/")]
    assert [m.address for m in marker_msgs] == [f"/face/marker/{n}" for n in names]
    assert [p for m in marker_msgs for p in m.params] == f32(POS57)


def test_features_only_no_bundle_with_prefix() -> None:
    enc = OscFrameEncoder(OscOutputLayout.features_only(bundle=False, prefix="/s2"), NAMES57)
    datagrams = enc.encode(4, POS57, timetag=T, features_mm=FEATURES, head_pose=HEAD)
    msgs = [OscMessage(d) for d in datagrams]
    assert [m.address for m in msgs] == ["/s2/frame", "/s2/features", "/s2/head"]
    assert msgs[1].params == f32(FEATURES)


@pytest.mark.parametrize("bundle", [True, False])
def test_big_layout_is_chunked_and_reassembles(bundle: bool) -> None:
    n = 300
    names = [f"X{i}" for i in range(n)]
    pos = np.round(RNG.normal(0, 50, size=(n, 3)), 3)
    enc = OscFrameEncoder(OscOutputLayout(bundle=bundle), names)
    datagrams = enc.encode(77, pos, timetag=T, features_mm=FEATURES)
    assert len(datagrams) > 1 and all(len(d) <= 1472 for d in datagrams)
    msgs = messages(datagrams)
    assert msgs[0].address == "/face/frame"
    assert "/face/markers" not in [m.address for m in msgs]
    chunks = [m for m in msgs if m.address == "/face/markers/chunk"]
    values: list[float] = []
    for m in chunks:
        frame_number, start, total = m.params[:3]
        assert (frame_number, total, start) == (77, n, len(values) // 3)
        values.extend(m.params[3:])
    assert values == f32(pos)


def test_encoder_checks_its_inputs() -> None:
    with pytest.raises(LocalProtocolError, match="cannot be an OSC address part"):
        OscFrameEncoder(OscOutputLayout.per_marker(), ["A/B"])
    with pytest.raises(LocalProtocolError, match="reserves"):
        OscFrameEncoder(OscOutputLayout.per_marker(), ["A B"])
    with pytest.raises(LocalProtocolError, match="must start with '/'"):
        OscOutputLayout(prefix="face")
    with pytest.raises(LocalProtocolError, match="n_regions is 0"):
        OscFrameEncoder(OscOutputLayout(regions=True), NAMES57)
    enc = OscFrameEncoder(OscOutputLayout(), NAMES57)
    with pytest.raises(LocalProtocolError, match=r"shape \(56, 3\), expected \(57, 3\)"):
        enc.encode(1, POS57[:56], timetag=T)
    with pytest.raises(LocalProtocolError, match="features_mm has shape"):
        enc.encode(1, POS57, timetag=T, features_mm=[1.0])
    with pytest.raises(LocalProtocolError, match="outside u32"):
        enc.encode(-1, POS57, timetag=T)


def test_generic_message_types() -> None:
    d = encode_osc_message("/x/y", 1, 2.5, "hi", b"\x01\x02\x03")
    m = OscMessage(d)
    assert m.params == [1, 2.5, "hi", b"\x01\x02\x03"]
    with pytest.raises(LocalProtocolError, match="no boolean type"):
        encode_osc_message("/x", True)
    with pytest.raises(LocalProtocolError, match="not i, f, s or b"):
        encode_osc_message("/x", None)  # type: ignore[arg-type]


FRAME = MarkerFrame(2**32 - 2, 0, (36, 40, 1), ((0.5, -1.0, 2.0), (math.nan,) * 3, (1, 2, 3)))


def test_input_round_trip_bare_and_bundled() -> None:
    bare = encode_osc_input(FRAME)
    got = decode_osc_input(bare, receive_time_us=555)
    assert frames_equal(
        got, MarkerFrame(FRAME.frame_number, 555, FRAME.marker_ids, FRAME.positions_mm)
    )
    bundled = encode_osc_bundle(T, [bare])
    assert decode_osc_input(bundled).device_time_us == round(T * 1e6)
    immediate = encode_osc_bundle(1, [bare])
    assert decode_osc_input(immediate, receive_time_us=9).device_time_us == 9
    prefixed = encode_osc_input(FRAME, prefix="/s2")
    assert decode_osc_input(prefixed, receive_time_us=0, prefix="/s2").marker_ids == (36, 40, 1)


def test_bare_input_needs_a_receive_time() -> None:
    with pytest.raises(LocalProtocolError, match="pass receive_time_us"):
        decode_osc_input(encode_osc_input(FRAME))


@pytest.mark.parametrize(
    ("datagram", "reason", "match"),
    [
        (encode_osc_message("/face/other", 1), CorruptReason.TYPE, "is not '/face/in/markers'"),
        (encode_osc_message("/face/in/markers", 1, 2, 1.0, 2.0), CorruptReason.TYPE, "type tags"),
        (
            encode_osc_message("/face/in/markers", 1, 70000, 1.0, 2.0, 3.0),
            CorruptReason.TYPE,
            "outside 0..65535",
        ),
        (
            encode_osc_message("/face/in/markers", 1, 5, 1.0, 2.0, 3.0, 5, 1.0, 2.0, 3.0),
            CorruptReason.TYPE,
            "repeats a marker id",
        ),
        (encode_osc_input(FRAME)[:-4], CorruptReason.LENGTH, "argument bytes"),
        (b"/face", CorruptReason.FORMAT, "not terminated"),
        (b"#bundle\x00" + b"\x00" * 4, CorruptReason.LENGTH, "too short"),
        (
            encode_osc_bundle(T, [encode_osc_input(FRAME)] * 2),
            CorruptReason.LENGTH,
            "exactly one message",
        ),
        (
            encode_osc_bundle(T, [encode_osc_bundle(T, [encode_osc_input(FRAME)])]),
            CorruptReason.FORMAT,
            "nested bundles",
        ),
        (
            encode_osc_bundle(5 << 32, [encode_osc_input(FRAME)]),
            CorruptReason.FORMAT,
            "before 1970",
        ),
    ],
)
def test_bad_input(datagram: bytes, reason: CorruptReason, match: str) -> None:
    with pytest.raises(RemoteProtocolError, match=match) as info:
        decode_osc_input(datagram, receive_time_us=0)
    assert info.value.reason is reason


def test_random_input_raises_only_protocol_errors() -> None:
    rng = np.random.default_rng(0)
    good = encode_osc_input(FRAME)
    for _ in range(2000):
        data = bytearray(good)
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
        cut = int(rng.integers(0, len(data) + 1))
        with contextlib.suppress(RemoteProtocolError):
            decode_osc_input(bytes(data[:cut]), receive_time_us=0)
    assert struct.calcsize(">f") == 4


def test_frame_flags_carry_the_whole_state() -> None:
    from facestream.protocol.frame_flags import (
        FLAG_FILLED,
        FLAG_HEAD_LOST,
        FLAG_HEAD_POSE,
        FLAG_HELD,
        describe_flags,
        wire_flags,
    )

    flags = np.array([0, FLAG_FILLED | FLAG_HEAD_POSE, FLAG_HELD | FLAG_HEAD_LOST, 64])
    got = wire_flags(flags, [0, 2, 300, 1])
    assert got.tolist() == [0, 0x0205, 0xFF0A, 0x0100]  # reserved bit 6 dropped, count clipped
    assert describe_flags(int(got[0])) == "measured"
    assert describe_flags(int(got[1])) == "filled 2, head pose valid"
    assert describe_flags(int(got[2])) == "held (255 unobserved), head pose lost"
    # The encoder sends every state bit (a held frame never looks live).
    from facestream.protocol.osc import OscFrameEncoder, OscOutputLayout

    enc = OscFrameEncoder(OscOutputLayout(features=False, head=False), ["A", "B"])
    (dgram,) = enc.encode(3, np.zeros((2, 3)), timetag=1.0, flags=int(got[2]))
    i = dgram.index(b",ii\x00") + 4
    assert struct.unpack(">ii", dgram[i : i + 8]) == (3, 0xFF0A)
