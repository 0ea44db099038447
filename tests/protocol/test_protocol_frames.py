"""MarkerFrame validation, conversions and NaN-aware equality."""

from __future__ import annotations

import math

import numpy as np
import pytest
from facestream.protocol.errors import LocalProtocolError, ProtocolError
from facestream.protocol.frames import MarkerFrame, frames_equal

P = (1.0, 2.0, 3.0)


def test_fields_are_normalised_to_tuples_of_float() -> None:
    f = MarkerFrame(np.uint32(3), 10, [np.int64(5), 6], [[1, 2, 3], np.array([4.0, 5, 6])])
    assert f.marker_ids == (5, 6) and type(f.marker_ids[0]) is int
    assert f.positions_mm == ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    assert type(f.positions_mm[0][0]) is float
    assert f.n_markers == 2


def test_frame_is_frozen_and_slotted() -> None:
    f = MarkerFrame(1, 2, (3,), (P,))
    with pytest.raises(AttributeError):
        f.frame_number = 5  # type: ignore[misc]
    assert not hasattr(f, "__dict__")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"frame_number": -1}, "frame_number -1 is outside u32"),
        ({"frame_number": 2**32}, "outside u32"),
        (
            {"device_time_us": 2**63},
            r"frame 1: device_time_us 9223372036854775808 is outside 0\.\.2\*\*63 - 1",
        ),
        ({"device_time_us": 2**64}, r"device_time_us .* outside 0\.\.2\*\*63 - 1"),
        ({"device_time_us": -5}, r"outside 0\.\.2\*\*63 - 1"),
        ({"marker_ids": (1, 2)}, "2 marker ids but 1 positions"),
        ({"marker_ids": (70000,)}, r"marker id\(s\) \[70000\] outside u16"),
        ({"marker_ids": (-1,)}, "outside u16"),
        ({"marker_ids": (1.5,)}, "must be integers"),
        ({"positions_mm": ((1.0, 2.0),)}, "position 0 of frame 1 is not three numbers"),
        ({"positions_mm": (("a", 2, 3),)}, "not three numbers"),
    ],
)
def test_invalid_frames_are_local_errors(kwargs: dict, match: str) -> None:
    fields = {"frame_number": 1, "device_time_us": 0, "marker_ids": (7,), "positions_mm": (P,)}
    fields.update(kwargs)
    with pytest.raises(LocalProtocolError, match=match):
        MarkerFrame(**fields)


def test_duplicate_ids_are_refused() -> None:
    with pytest.raises(LocalProtocolError, match=r"duplicate marker id\(s\) \[4\]"):
        MarkerFrame(1, 0, (4, 5, 4), (P, P, P))


def test_at_most_255_markers() -> None:
    MarkerFrame(1, 0, tuple(range(255)), (P,) * 255)
    with pytest.raises(LocalProtocolError, match="256 markers; a packet carries at most 255"):
        MarkerFrame(1, 0, tuple(range(256)), (P,) * 256)


def test_local_error_is_a_protocol_error_and_value_error() -> None:
    assert issubclass(LocalProtocolError, ProtocolError)
    assert issubclass(LocalProtocolError, ValueError)


def test_from_arrays_and_back() -> None:
    pos = np.arange(9, dtype=float).reshape(3, 3)
    pos[1] = np.nan
    f = MarkerFrame.from_arrays(9, 100, np.array([3, 1, 2]), pos)
    assert f.marker_ids == (3, 1, 2)
    out = f.positions_array()
    assert out.shape == (3, 3) and out.dtype == np.float64
    np.testing.assert_array_equal(out, pos)
    np.testing.assert_array_equal(f.ids_array(), [3, 1, 2])
    assert MarkerFrame(0, 0, (), ()).positions_array().shape == (0, 3)


def test_from_arrays_checks_shapes() -> None:
    with pytest.raises(LocalProtocolError, match=r"expected \(k,\) and \(k, 3\)"):
        MarkerFrame.from_arrays(1, 0, [1, 2], np.zeros((3, 3)))
    with pytest.raises(LocalProtocolError, match="marker_ids must be integers"):
        MarkerFrame.from_arrays(1, 0, [1.5], np.zeros((1, 3)))


def test_frames_equal_treats_nan_as_equal() -> None:
    a = MarkerFrame(1, 2, (3,), ((math.nan, 1.0, 2.0),))
    b = MarkerFrame(1, 2, (3,), ((-math.nan, 1.0, 2.0),))
    assert a != b  # plain equality cannot see through NaN (distinct NaN objects)
    assert frames_equal(a, b)
    assert not frames_equal(a, MarkerFrame(1, 2, (3,), ((0.0, 1.0, 2.0),)))
    assert not frames_equal(a, MarkerFrame(1, 3, (3,), ((math.nan, 1.0, 2.0),)))


def test_frames_equal_is_exact_otherwise() -> None:
    a = MarkerFrame(1, 2, (3,), ((0.0, 1.0, 2.0),))
    assert frames_equal(a, MarkerFrame(1, 2, (3,), ((0.0, 1.0, 2.0),)))
    assert not frames_equal(a, MarkerFrame(1, 2, (3,), ((-0.0, 1.0, 2.0),)))
    assert not frames_equal(a, MarkerFrame(1, 2, (3,), ((0.0, 1.0, 2.0000001),)))
    assert not frames_equal(a, MarkerFrame(1, 2, (4,), ((0.0, 1.0, 2.0),)))
