"""OSC for bridges and patchers: the frame number modes for Pd/Max, and the
input's reasons for the usual wrong types (docs/protocol.md 3.2, 3.5, 3.6)."""

from __future__ import annotations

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
    osc_string,
)
from protocol_spec_vectors import load_vectors
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

OSCS = load_vectors("osc-vector")
NAMES = ["LIP_UC", "LIP_LCN"]


def _frame_params(datagram: bytes) -> list[object]:
    msg = list(OscBundle(datagram))[0]
    assert msg.address == "/face/frame"
    return list(msg.params)


@pytest.mark.parametrize("name", ["frame-number-split", "frame-number-string"])
def test_frame_number_mode_vectors(name: str) -> None:
    vec = OSCS[name]
    mode = vec["frame_number_mode"]
    enc = OscFrameEncoder(OscOutputLayout.features_only(frame_number=mode), NAMES)
    number, flags = int(vec["frame_number"]), int(vec["flags"], 16)
    (datagram,) = enc.encode(
        number, np.zeros((2, 3)), timetag=int(vec["timetag_ntp"], 16), flags=flags
    )
    assert datagram.hex() == vec["datagram"]
    params = _frame_params(datagram)
    if mode == "split":
        high, low, got_flags = params
        assert (high, low) == (0x0123, 0x4567)
        assert high * 65536 + low == number  # type: ignore[operator]
        # Both halves survive a Pd/Max 32-bit float exactly; the number does not.
        assert float(np.float32(high)) == high and float(np.float32(low)) == low
        assert int(np.float32(number)) != number
    else:
        digits, got_flags = params
        assert digits == "0019088743" and int(str(digits)) == number
    assert got_flags == flags


@pytest.mark.parametrize("mode", ["int", "split", "string"])
@pytest.mark.parametrize("bundle", [True, False])
def test_every_frame_number_mode_gives_the_same_bytes_in_a_batch(mode: str, bundle: bool) -> None:
    rng = np.random.default_rng(5)
    n = 20  # above the size where batches are packed as records
    numbers = np.array([0, 1, 0xFFFFFFFF, 1 << 24, (1 << 24) + 1, *range(7, 7 + n - 5)])
    pos = rng.normal(0, 30, size=(n, 2, 3))
    times = 1_700_000_000.0 + np.arange(n) / 120.0
    flags = rng.integers(0, 1 << 16, size=n)
    heads = rng.normal(size=(n, 7))
    valid = rng.random(n) > 0.3
    enc = OscFrameEncoder(OscOutputLayout(frame_number=mode, bundle=bundle), NAMES)  # type: ignore[arg-type]
    batch = enc.encode_batch(
        numbers, pos, timetags_s=times, flags=flags, head_poses=heads, head_valid=valid
    )
    for i in range(n):
        one = enc.encode(
            int(numbers[i]),
            pos[i],
            timetag=float(times[i]),
            flags=int(flags[i]),
            head_pose=heads[i] if valid[i] else None,
        )
        assert batch[i] == one, i
    first = batch[2][0]
    params = _frame_params(first) if bundle else list(OscMessage(first).params)
    expected = {
        "int": [-1, int(flags[2])],  # the u32's bits as int32
        "split": [0xFFFF, 0xFFFF, int(flags[2])],
        "string": ["4294967295", int(flags[2])],
    }[mode]
    assert params == expected


def test_an_unknown_frame_number_mode_is_the_callers_error() -> None:
    with pytest.raises(LocalProtocolError, match="frame_number must be one of int, split"):
        OscOutputLayout(frame_number="float")  # type: ignore[arg-type]


# ------------------------------------------------------------------ input


def _message(tags: str, *args: tuple[str, object]) -> bytes:
    """An OSC message to /face/in/markers with these exact type tags and arguments."""
    body = b"".join(struct.pack(">" + fmt, value) for fmt, value in args)
    return osc_string("/face/in/markers") + osc_string(tags) + body


FRAME = MarkerFrame(7, 0, (36, 40), ((0.5, -56.25, 103.125), (-0.25, -68.0, 101.5)))


def _markers(id_fmt: str = "i", xyz_fmt: str = "f") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for marker_id, xyz in zip(FRAME.marker_ids, FRAME.positions_mm, strict=True):
        out.append((id_fmt, float(marker_id) if id_fmt in "fd" else marker_id))
        out.extend((xyz_fmt, v) for v in xyz)
    return out


@pytest.mark.parametrize("number", [7, 1 << 31, 0xFFFFFFFF])
def test_an_int64_frame_number_that_fits_u32_is_accepted(number: int) -> None:
    datagram = _message(",hifffifff", ("q", number), *_markers())
    got = decode_osc_input(datagram, receive_time_us=5)
    assert frames_equal(got, MarkerFrame(number, 5, FRAME.marker_ids, FRAME.positions_mm))
    # The same in a bundle, as python-osc's bundle builder would send it.
    wrapped = decode_osc_input(encode_osc_bundle(1_700_000_000.0, [datagram]))
    assert wrapped.frame_number == number


@pytest.mark.parametrize(
    ("datagram", "reason", "match"),
    [
        (
            _message(",hifffifff", ("q", 1 << 32), *_markers()),
            CorruptReason.TYPE,
            r"frame number 4294967296 \(int64 'h'\) does not fit the u32",
        ),
        (
            _message(",hifffifff", ("q", -1), *_markers()),
            CorruptReason.TYPE,
            "does not fit the u32",
        ),
        (
            _message(",iidddiddd", ("i", 7), *_markers(xyz_fmt="d")),
            CorruptReason.TYPE,
            r"doubles \('d'\) are not accepted: send the coordinates as float32 \('f'\)",
        ),
        (
            _message(",diffdifff", ("d", 7.0), *_markers()),
            CorruptReason.TYPE,
            r"the frame number is a double \('d'\): send it as int32 \('i'\)",
        ),
        (
            _message(",idfffdfff", ("i", 7), *_markers(id_fmt="d")),
            CorruptReason.TYPE,
            r"the marker ids are doubles \('d'\): send each id as int32 \('i'\)",
        ),
        (
            _message(",iffffffff", ("i", 7), *_markers(id_fmt="f")),
            CorruptReason.TYPE,
            r"the marker ids are floats \('f', as Pd and Max send numbers\): send each id as int32",
        ),
        (
            _message(",fffffffff", ("f", 7.0), *_markers(id_fmt="f")),
            CorruptReason.TYPE,
            r"the frame number is a float \('f'\): send it as int32 \('i'\)",
        ),
        (
            osc_string("/face/in/marker") + osc_string(",iifff") + encode_osc_input(FRAME)[-20:],
            CorruptReason.TYPE,
            r"OSC address '/face/in/marker' is not '/face/in/markers': check the bridge's address",
        ),
        (
            _message(
                ",ihfffhfff",
                ("i", 7),
                ("q", 36),
                ("f", 0.0),
                ("f", 0.0),
                ("f", 0.0),
                ("q", 40),
                ("f", 0.0),
                ("f", 0.0),
                ("f", 0.0),
            ),
            CorruptReason.TYPE,
            r"marker ids must be int32 \('i'\), not int64 \('h'\)",
        ),
    ],
    ids=[
        "h-above-u32",
        "h-negative",
        "doubles",
        "double-frame",
        "double-ids",
        "float-ids",
        "float-frame",
        "address",
        "h-ids",
    ],
)
def test_each_wrong_type_gets_its_own_reason(
    datagram: bytes, reason: CorruptReason, match: str
) -> None:
    with pytest.raises(RemoteProtocolError, match=match) as info:
        decode_osc_input(datagram, receive_time_us=0)
    assert info.value.reason is reason


def test_the_double_frame_number_vector_names_the_frame_number() -> None:
    vec = OSCS["input-double-frame-number"]
    datagram = bytes.fromhex(vec["datagram"])
    # The vector is what python-osc sends for a float frame number and one marker.
    msg = OscMessage(datagram)
    assert msg.address == "/face/in/markers"
    assert msg.params == [7.0, 36, 0.5, -56.25, 103.125]
    with pytest.raises(RemoteProtocolError) as info:
        decode_osc_input(datagram, receive_time_us=0)
    assert str(info.value) == vec["error"]
    assert info.value.reason is CorruptReason[vec["reason"]]
